"""The robot-side install: camera, fusion, base and the CLI in a venv without torch (make setup-robot).

The robot image (Dockerfile target ``robot``) carries no torch, so nothing a
robot runs may import it, not even lazily at start. Here, in that venv:
torch is absent, every robot-side module imports and every robot-side
command answers ``--help``, and the robot side's own tests pass (the quick
tier; the slow ones run in the full suite with the same code).
"""

from __future__ import annotations

import subprocess

import pytest

from tests.helpers import REPO

VENV = REPO / ".venv-robot"
PY = VENV / "bin" / "python"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not PY.exists(), reason="no .venv-robot: run `make setup-robot` (`make test` does)"),
]

ROBOT_MODULES = (
    "common.cli", "common.launcher", "common.bus", "common.messages", "common.estop", "common.scorer",
    "services.camera.service", "services.camera.calibrate", "services.fusion.service", "services.base.service",
    "services.base.links", "services.base.ros",
)  # fmt: skip
ROBOT_COMMANDS = (
    ["-m", "services.camera"], ["-m", "services.fusion"], ["-m", "services.base"],
    ["-m", "common.cli"], ["-m", "common.cli", "up"], ["-m", "common.cli", "status"], ["-m", "common.cli", "estop"],
    ["-m", "common.cli", "calibrate"],
)  # fmt: skip
ROBOT_TESTS = (
    "tests/test_common_units.py", "tests/test_messages.py", "tests/test_bus_contract.py", "tests/test_estop.py",
    "tests/test_frame_transport.py", "tests/test_launcher_pump.py", "tests/test_camera_sources.py",
    "tests/test_camera_stitch.py", "tests/test_camera_service.py", "tests/test_fusion_logic.py",
    "tests/test_fusion_controller.py", "tests/test_base_safety.py", "tests/test_base_ros.py",
)  # fmt: skip


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(PY), *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_the_robot_venv_has_no_torch_and_every_robot_module_imports_without_it():
    probe = (
        "import importlib, sys\n"
        f"for m in {ROBOT_MODULES!r}: importlib.import_module(m)\n"
        "heavy = [m for m in ('torch', 'transformers', 'open_clip', 'sentence_transformers') if m in sys.modules]\n"
        "print('heavy:', heavy)\n"
        "import torch\n"
    )
    out = run("-c", probe)
    assert "heavy: []" in out.stdout, out.stdout + out.stderr
    assert "No module named 'torch'" in out.stderr  # the venv truly has none


@pytest.mark.parametrize("argv", ROBOT_COMMANDS, ids=lambda a: " ".join(a[1:]))
def test_robot_commands_answer_help_without_torch(argv):
    out = run(*argv, "--help")
    assert out.returncode == 0 and "usage" in out.stdout, out.stderr


def test_the_robot_sides_tests_pass_without_torch():
    out = run("-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "not slow and not models", *ROBOT_TESTS, timeout=900)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
