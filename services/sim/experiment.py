"""What an experiment is, whichever way it runs: the system's settings, the runs, when a step ends, what it reports.

One :class:`Setup` describes the system as the command lines of its
services (``python -m services.<name> ARGS`` for sim, clip, detic, fusion and
base). The real-time way starts those processes with exactly those
arguments; the fast way parses the same arguments with the same
``Settings`` classes (:meth:`Setup.settings`) and runs the code they
configure in one process. Both ways therefore run one experiment.

A run is a sequence of :class:`Step` (one instruction each) from the
scene's start, perturbed by the trial's seed; a step ends (:class:`StepWatch`)
after ``max_time_s``, at a collision, or when the robot has not moved for
``still_s`` since the system first answered the instruction (the first
command fusion sends that is neither stale nor idle: a scorer still loading
does not end a step). :class:`StepResult` is one entry of results.json.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from common.settings import Settings, SettingsError
from services.sim.scene import Scene

#: The services of a simulated system, in start order.
SYSTEM = ("sim", "clip", "detic", "fusion", "base")
_SETTINGS = {
    "sim": "services.sim.service",
    "clip": "services.clip.service",
    "detic": "services.detic.service",
    "fusion": "services.fusion.service",
    "base": "services.base.service",
}
MODES = ("all", "clip", "detic")
#: The stand-ins' arguments (``--perception oracle``).
ORACLE_ARGS = {"clip": ("--clip-backend", "oracle"), "detic": ("--detector", "oracle")}
#: What every simulated system passes: the base bridge talks to the simulator as to a Fetch's ROS 1 bridge.
BASE_ARGS = {"base": ("--base", "ros1")}


def settings_class(name: str) -> type[Settings]:
    return importlib.import_module(_SETTINGS[name]).Settings


def parse_service_settings(name: str, args: Sequence[str]) -> Settings:
    """``args`` read exactly as ``python -m services.<name> ARGS`` reads them (flags, then environment)."""
    from common.service import build_parser

    cls = settings_class(name)
    parser = build_parser(name, cls, None)
    parser.prog = f"{name} arguments"
    ns = parser.parse_args(list(args))  # a bad flag: one line and exit 2, as the service would
    return cls.from_args(ns, env_prefix=f"REFLEXNAV_{name.upper()}_")


@dataclass(frozen=True)
class Setup:
    """The system as each service's command-line arguments (see the module docstring)."""

    args: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = set(self.args) - set(SYSTEM)
        if unknown:
            raise ValueError(f"unknown services {sorted(unknown)}; known: {', '.join(SYSTEM)}")
        object.__setattr__(self, "args", {k: tuple(self.args.get(k, ())) for k in SYSTEM})

    def of(self, name: str) -> tuple[str, ...]:
        return self.args[name]

    def plus(self, name: str, *extra: str) -> Setup:
        """The same setup with ``extra`` after ``name``'s arguments (a later flag wins)."""
        return Setup({**self.args, name: self.args[name] + tuple(extra)})

    def settings(self, name: str) -> Settings:
        return parse_service_settings(name, self.args[name])

    def check(self) -> None:
        """Parse every service's arguments; SettingsError naming the service on a mistake."""
        for name in SYSTEM:
            try:
                self.settings(name)
            except SettingsError as exc:
                raise SettingsError(f"{name}: {exc}") from None
        clip, detic = self.settings("clip"), self.settings("detic")
        if clip.n_split != detic.n_split:  # fusion would refuse to fuse them
            raise SettingsError(f"clip n_split {clip.n_split} and detic n_split {detic.n_split} differ")


def system_setup(scene: str, *, perception: str = "oracle", extra: Mapping[str, Sequence[str]] | None = None) -> Setup:
    """The simulated system on ``scene``: the stand-ins (``oracle``) or the real models (``models``), plus ``extra``."""
    args: dict[str, tuple[str, ...]] = {name: () for name in SYSTEM}
    args["sim"] = ("--scene", scene)
    args["base"] = BASE_ARGS["base"]
    if perception == "oracle":
        args.update(ORACLE_ARGS)
    elif perception != "models":
        raise ValueError(f"perception {perception!r}: expected oracle or models")
    for name, more in (extra or {}).items():
        if name not in args:
            raise ValueError(f"unknown service {name!r}; known: {', '.join(SYSTEM)}")
        args[name] = args[name] + tuple(more)
    return Setup(args)


# -- runs and steps --------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One instruction of a run, and where it should bring the robot."""

    instruction: str
    target: tuple[float, float]
    success_radius: float
    #: Index of the scene's task (for file names and tables).
    task: int = 0


@dataclass(frozen=True)
class Run:
    """Steps run one after another from the (perturbed) start, in one fusion mode."""

    mode: str
    trial: int
    seed: int
    steps: tuple[Step, ...]


def task_steps(scene: Scene) -> list[Step]:
    return [Step(t.instruction, t.target, t.success_radius, i) for i, t in enumerate(scene.tasks)]


def plan_runs(
    scene: Scene, modes: Sequence[str], trials: int, seed: int, *, sequence: bool | None = None,
    tasks: Sequence[int] | None = None,
) -> list[Run]:  # fmt: skip
    """Every task x mode x trial; a sequence scene (``scene.sequence``) runs its tasks in one run instead.

    Trial ``k`` has the seed ``seed + k`` in every mode and task, so the
    modes start from the same perturbed poses. ``tasks`` (0-based) keeps only
    those tasks, in the scene's order.
    """
    steps = [s for s in task_steps(scene) if tasks is None or s.task in tasks]
    in_sequence = scene.sequence if sequence is None else sequence
    runs = []
    for mode in modes:
        for k in range(trials):
            if in_sequence:
                runs.append(Run(mode, k, seed + k, tuple(steps)))
            else:
                runs.extend(Run(mode, k, seed + k, (s,)) for s in steps)
    return runs


@dataclass(frozen=True)
class EndRule:
    """When a step ends (docs/eval.md)."""

    max_time_s: float = 30.0
    still_s: float = 2.0
    #: The robot has not moved while it stays within this distance and heading of where it stopped;
    #: a reflex controller blocked before its goal dithers in place by a few hundredths of a radian.
    still_m: float = 0.02
    still_rad: float = 0.05


class StepWatch:
    """Follows one step and says when it is over: ``timeout``, ``collision``, ``arrived`` (at rest, fusion saying
    it has arrived) or ``stopped`` (at rest otherwise)."""

    def __init__(self, rule: EndRule, begin_s: float) -> None:
        self.rule = rule
        self.begin_s = begin_s
        self.engaged_s: float | None = None
        self._anchor: tuple[float, float, float, float] | None = None  # (t, x, y, yaw) where it last moved
        self.end: str = ""
        #: When the step's outcome was decided: the time the robot came to rest, collided, or ran out of time.
        self.end_s: float = begin_s
        self.last_reason = ""

    def engage(self, t: float) -> None:
        """The system answered the instruction (fusion's first command that is neither stale nor idle)."""
        if self.engaged_s is None:
            self.engaged_s = t

    def reason(self, reason: str) -> None:
        """Fusion's latest decision: a rest that ends with ``arrived`` is told apart from one that ends ``stopped``."""
        self.last_reason = reason

    def update(self, t: float, pose: Sequence[float], collided: bool, collision_s: float | None = None) -> str:
        """Feed the robot's pose (x, y, yaw) at ``t``; returns the end reason once the step is over, else ""."""
        if self.end:
            return self.end
        r = self.rule
        x, y, yaw = (float(v) for v in pose)
        if collided:
            self.end, self.end_s = "collision", collision_s if collision_s is not None else t
            return self.end
        a = self._anchor
        turned = abs(math.remainder(yaw - a[3], math.tau)) if a is not None else math.inf
        if a is None or math.hypot(x - a[1], y - a[2]) > r.still_m or turned > r.still_rad:
            self._anchor = a = (t, x, y, yaw)
        if self.engaged_s is not None:
            since = max(a[0], self.engaged_s)
            if t - since >= r.still_s:
                self.end, self.end_s = ("arrived" if self.last_reason == "arrived" else "stopped"), since
                return self.end
        if t - self.begin_s >= r.max_time_s:
            self.end, self.end_s = "timeout", self.begin_s + r.max_time_s
        return self.end

    @property
    def time_s(self) -> float:
        return self.end_s - self.begin_s


@dataclass
class StepResult:
    """One step of one run: an entry of results.json (:meth:`to_json`), plus what the plots need."""

    instruction: str
    mode: str
    trial: int
    step: int
    start_error_m: float
    final_error_m: float
    success: bool
    collided: bool
    time_s: float
    path_m: float
    #: How it ended: arrived, stopped, timeout, collision, or not-run (an earlier step of its run collided).
    end: str = ""
    task: int = 0
    target: tuple[float, float] = (0.0, 0.0)
    success_radius: float = 0.5
    #: (t s, x m, y m, yaw rad) in the world frame, from the step's start.
    trajectory: list[tuple[float, float, float, float]] = field(default_factory=list)

    JSON_FIELDS = (
        "instruction", "mode", "trial", "step", "start_error_m", "final_error_m", "success", "collided", "time_s", "path_m",
        "end",
    )  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        out = {name: getattr(self, name) for name in self.JSON_FIELDS}
        for name in ("start_error_m", "final_error_m", "time_s", "path_m"):
            out[name] = round(float(out[name]), 4)
        return out


def not_run(step: Step, mode: str, trial: int, index: int, pose: tuple[float, float, float]) -> StepResult:
    """A step that never ran because an earlier step of its run collided: a failure, the collision carried."""
    error = math.hypot(pose[0] - step.target[0], pose[1] - step.target[1])
    return StepResult(
        step.instruction, mode, trial, index, error, error, False, True, 0.0, 0.0, "not-run", step.task, step.target,
        step.success_radius, [(0.0, *pose)],
    )  # fmt: skip


def _sim_profile() -> Any:
    from common.launcher import LaunchProfile

    return LaunchProfile(
        "sim",
        "the simulator (basic scene; --args sim='--scene advanced') in the camera's and the robot's place, "
        "with the stand-in perception",
        SYSTEM,
        dict(system_setup("basic").args),
    )


#: ``reflexnav up --profile sim``: the simulated system of ``reflexnav demo``, left running for the operator's commands.
SIM_PROFILE = _sim_profile()
