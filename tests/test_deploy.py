"""compose.yaml and the Dockerfile, checked by a real Compose implementation and by the services themselves.

Debian's ``docker-compose`` (1.29, which understands profiles in its
``config`` mode; `.ci/run` installs it) validates the file; then every
service's command must name a module that exists, and every flag it passes
(and every ``REFLEXNAV_<SERVICE>_<NAME>`` variable it sets) must be one that
service's ``--help`` lists. No Docker engine is needed.
"""

from __future__ import annotations

import functools
import importlib.util
import re
import shlex
import shutil
import subprocess
import sys

import pytest
import yaml

from tests.helpers import REPO

COMPOSE = shutil.which("docker-compose")
pytestmark = pytest.mark.skipif(COMPOSE is None, reason="docker-compose is not installed (apt-get install docker-compose)")

PROFILES = {
    "robot": {"router", "camera", "fusion", "base", "ros-bridge"},
    "gpu": {"clip", "detic"},
    "sim": {"sim-router", "sim", "sim-base", "sim-fusion", "sim-clip", "sim-detic"},
}


@functools.cache
def config(profile: str) -> dict:
    out = subprocess.run(
        [COMPOSE, "-f", "compose.yaml", "--profile", profile, "config"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


@functools.cache
def help_of(command: tuple[str, ...]) -> str:
    out = subprocess.run([sys.executable, *command, "--help"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def argv_of(command: object) -> list[str]:
    words = command if isinstance(command, list) else shlex.split(str(command))
    if words[:1] == ["CMD"]:
        words = words[1:]
    return [str(w) for w in words]


def reflexnav_or_module(argv: list[str]) -> tuple[tuple[str, ...], list[str]]:
    """(the python command whose --help lists the flags, the remaining words) for a service or CLI command."""
    if argv[:2] == ["python", "-m"]:
        module = argv[2]
        assert importlib.util.find_spec(module) is not None, f"no module {module}"
        return ("-m", module), argv[3:]
    assert argv[0] == "reflexnav", argv
    return ("-m", "common.cli", argv[1]), argv[2:]


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_compose_validates_and_each_profile_holds_its_services(profile):
    services = config(profile)["services"]
    assert {name for name, s in services.items() if profile in s.get("profiles", [])} == PROFILES[profile]
    for name, s in services.items():
        # A wrong setting or missing weights (exit 2) must not restart forever.
        assert s.get("restart") not in ("always", "unless-stopped"), name


def test_every_command_names_a_module_and_flags_it_accepts():
    services = config("robot")["services"]
    checked = 0
    for name, s in services.items():
        if name == "ros-bridge":
            continue  # an external binary (zenoh-bridge-ros1): its flags are its own
        commands = [argv_of(s["command"])]
        test = (s.get("healthcheck") or {}).get("test")
        if test:
            commands.append(argv_of(test))
        for argv in commands:
            base, rest = reflexnav_or_module(argv)
            text = help_of(base)
            for word in rest:
                if word.startswith("--"):
                    assert re.search(rf"(^|\s){re.escape(word.split('=')[0])}[\s,=]", text), f"{name}: {word} not in {base} --help"
                    checked += 1
        if argv_of(s["command"])[:2] == ["python", "-m"]:
            module = argv_of(s["command"])[2]
            service = module.rsplit(".", 1)[-1]
            for var in s.get("environment", {}) or {}:
                m = re.fullmatch(rf"REFLEXNAV_{service.upper()}_([A-Z0-9_]+)", var)
                if m:
                    flag = "--" + m.group(1).lower().replace("_", "-")
                    assert flag in help_of(("-m", module)), f"{name}: {var} is no setting of {module}"
                    checked += 1
    assert checked > 20


def test_the_dockerfile_installs_dependencies_before_the_code_and_runs_unprivileged():
    text = (REPO / "Dockerfile").read_text()
    stages = re.split(r"^FROM ", text, flags=re.M)[1:]
    finals = [s for s in stages if re.match(r"\S+ AS (robot|gpu)", s)]
    assert len(finals) == 2
    for stage in finals:
        assert stage.index("requirements.py") < stage.index("COPY common"), "dependencies must come before the code"
        assert re.search(r"^USER reflexnav$", stage, re.M), "the image must not run as root"
    assert re.search(r"^ARG PYTHON_IMAGE=python:\d+\.\d+\.\d+-slim-\w+$", text, re.M), "pin the base image"
    ignored = (REPO / ".dockerignore").read_text().split()
    assert ".git" in ignored and ".venv*" in ignored and "deploy/certs" in ignored
