# The front door: `make demo` runs the system, `make test` runs every test.
VENV ?= .venv
PY := $(VENV)/bin/python
# The robot side alone (camera, fusion, base, the CLI): no torch. `make test` checks that it runs.
ROBOT_VENV ?= .venv-robot

.PHONY: setup setup-robot setup-detic demo test bench clean

$(VENV)/.installed: pyproject.toml constraints.txt scripts/setup.sh
	bash scripts/setup.sh
	touch $@

setup: $(VENV)/.installed

$(ROBOT_VENV)/.installed: pyproject.toml constraints.txt scripts/setup.sh
	VENV=$(ROBOT_VENV) EXTRAS=ros,test bash scripts/setup.sh
	touch $@

setup-robot: $(ROBOT_VENV)/.installed

# The `--detector detic` backend (detectron2 built from source, Detic, CenterNet2): opt-in, `test` does not
# need it (its tests skip without it). REFLEXNAV_DETIC_SOURCES=DIR takes the sources from a folder of archives.
setup-detic: setup
	VENV=$(VENV) bash scripts/setup-detic.sh

demo: setup
	$(VENV)/bin/reflexnav demo

test: setup setup-robot
	$(PY) -m pytest

bench: setup
	$(PY) -m benchmarks

clean:
	rm -rf $(VENV) $(ROBOT_VENV) .pytest_cache .hypothesis benchmarks/results
