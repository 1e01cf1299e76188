"""``reflexnav demo``: watch the system drive, on any machine: the simulator and every service over zenoh.

    reflexnav demo                                   # basic scene, "Go to the kitchen"
    reflexnav demo --scene advanced                  # the paper's three instructions in turn
    reflexnav demo --instruction "Go to the desk" --headless --out demo-out

Starts the simulator (in the camera's and the robot's place, behind the
keys of the Fetch's ROS 1 bridge) and clip, detic, fusion and base
(``--base ros1``), each its own process, as zenoh clients of a router this
command holds on ``--listen`` (``tcp/127.0.0.1:7447``). The scorers warm up
with the e-stop engaged, then the instruction is given and the robot drives
until it has not moved for 2 s, collides, or ``--time-limit-s`` passes. Each
instruction ends with one line: where the robot stopped, how far from the
target, after how long, whether it collided (or, when time ran out with
the robot blocked and still turning toward its best direction, that it was
turning in place). ``DIR/trajectory.png`` shows
the path (``--out``, default ``demo-out``); the services' logs are in
``DIR/logs/``. The run is also watched by ``reflexnav view`` (Rerun: the
band with the sector boundaries and detections, a_clip, a_detic and e per
sector, the chosen heading, the speeds, the room from above with the
robot's trajectory; docs/view.md), its own process that skips to the
newest messages when it lags: with a display (and without ``--headless``)
it opens the Rerun viewer, otherwise it saves ``DIR/demo.rrd`` (open it
later with ``rerun DIR/demo.rrd``). Without rerun-sdk there is no view,
and the demo says so.

``--perception auto`` (the default) runs the real models (CLIP ViT-B-32,
OWL-ViT) when their weights are present (in the Hugging Face cache, or the
local paths given with ``--args``) or can be downloaded, and otherwise the
simulation stand-ins, saying which and why in one line. It never waits on
a hub it cannot reach: ``HF_HUB_OFFLINE=1`` means no network, and otherwise
one connection attempt of 2 s decides.

Exit status: 0 when the run completed (whether or not the target was
reached), 1 when a service failed, 2 for a usage mistake.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from common.cliparse import Command, Parser, check_output, usage_error
from common.hub import hub_reachable, offline_env
from common.launcher import DEFAULT_LISTEN, LaunchPlan, RouterUnavailable, parse_extra_args
from common.settings import SettingsError
from common.zconfig import BusConfigError, check_endpoint
from services.sim.experiment import MODES, EndRule, Run, Setup, Step, StepResult, system_setup, task_steps
from services.sim.scene import Scene, SceneError, load_scene

log = logging.getLogger("sim.demo")

DEFAULT_INSTRUCTION = "Go to the kitchen"
DEFAULT_OUT = "demo-out"
#: How long the scorers may take to load before the demo gives up (s): stand-ins, real models.
STARTUP_S = {"oracle": 120.0, "models": 900.0}
#: open_clip's hub repository of the default CLIP (ViT-B-32, openai), so the cache check needs no torch import.
OPENAI_B32_REPO = "timm/vit_base_patch32_clip_224.openai"


# -- which perception -------------------------------------------------------------------------


def _cached(repo: str) -> bool:
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import LocalEntryNotFoundError
    except ImportError:
        return False
    try:
        snapshot_download(repo, local_files_only=True)
        return True
    except (LocalEntryNotFoundError, OSError, ValueError):
        return False


def missing_weights(setup: Setup) -> list[str]:
    """What the real models would need and is not on this machine (empty: everything is present)."""
    missing = []
    clip = setup.settings("clip")
    if clip.clip_backend == "open_clip":
        from services.clip.weights import ModelLoadError, resolve_weights

        cfg = clip.clip_backend_config
        try:
            source = resolve_weights(cfg.pretrained, cfg.model)
        except ModelLoadError:
            source = None
        if source is None:
            missing.append(f"CLIP weights {cfg.pretrained!r}")
        elif source.kind == "tag":
            repo = (
                OPENAI_B32_REPO
                if (cfg.model, source.value) == ("ViT-B-32", "openai")
                else _open_clip_repo(cfg.model, source.value)
            )
            if not repo or not _cached(repo):
                missing.append(f"CLIP {cfg.model}/{source.value} (hub {repo or '?'})")
    detic = setup.settings("detic")
    if detic.detector == "owlvit":
        from services.detic.backend import looks_local

        model = detic.detector_config.model
        if not (Path(model).expanduser().exists() if looks_local(model) else _cached(model)):
            missing.append(f"OWL-ViT {model}")
    return missing


def _open_clip_repo(model: str, tag: str) -> str:
    try:
        import open_clip

        return str(open_clip.get_pretrained_cfg(model, tag).get("hf_hub", "")).strip("/")
    except Exception:  # open_clip missing, or an unknown tag: treat as not present
        return ""


def choose_perception(asked: str, models_setup: Setup) -> tuple[str, str]:
    """``oracle`` or ``models`` for ``--perception asked``, and the one line that says why."""
    if asked == "oracle":
        return (
            "oracle",
            "perception: the simulation stand-ins (oracle CLIP and detector reading the simulator's ground truth), as asked",
        )
    if asked == "models":
        return "models", "perception: the real models (CLIP and the detector on the rendered frames), as asked"
    missing = missing_weights(models_setup)
    if not missing:
        return "models", "perception: the real models: their weights are on this machine"
    what = ", ".join(missing)
    if offline_env():
        return (
            "oracle",
            f"perception: the simulation stand-ins: {what} not on this machine and HF_HUB_OFFLINE is set (--perception models to insist)",
        )
    if hub_reachable():
        return "models", f"perception: the real models: {what} will be downloaded from the Hugging Face hub first"
    return (
        "oracle",
        f"perception: the simulation stand-ins: {what} not on this machine and the hub is unreachable (--perception models to insist)",
    )


# -- the run ------------------------------------------------------------------------------------


def steps_for(scene: Scene, instruction: str | None) -> list[Step]:
    """The scene's sequence (advanced), or one instruction with the target of the task it names (if any)."""
    if instruction is None:
        if scene.sequence:
            return task_steps(scene)
        instruction = (
            DEFAULT_INSTRUCTION
            if any(t.instruction == DEFAULT_INSTRUCTION for t in scene.tasks) or not scene.tasks
            else scene.tasks[0].instruction
        )
    for i, t in enumerate(scene.tasks):
        if t.instruction.strip().lower() == instruction.strip().lower():
            return [Step(instruction, t.target, t.success_radius, i)]
    return [Step(instruction, (math.nan, math.nan), math.nan, -1)]


def summary_line(result: StepResult, prefix: str = "demo", rule: EndRule = EndRule()) -> str:
    """The line that ends an instruction; ``rule`` is the one the step was watched by."""
    x, y = result.trajectory[-1][1], result.trajectory[-1][2]
    if result.end == "arrived":
        where = f"arrived at ({x:.2f}, {y:.2f}) m"
    elif result.end != "timeout":
        where = f"stopped at ({x:.2f}, {y:.2f}) m"
    elif _turning_in_place(result.trajectory, rule):
        where = f"at ({x:.2f}, {y:.2f}) m, turning in place, when time ran out"
    else:
        where = f"at ({x:.2f}, {y:.2f}) m when time ran out"
    if math.isfinite(result.final_error_m):
        reached = "within" if result.final_error_m <= result.success_radius else "outside"
        target = f"{result.final_error_m:.2f} m from the target ({reached} its {result.success_radius:g} m radius)"
    else:
        target = "no target (the scene has no task with this instruction)"
    collided = "collided" if result.collided else "no collision"
    return f"{prefix}: {result.instruction!r}: {where}, {target}, after {result.time_s:.1f} s, {collided}"


def _turning_in_place(trajectory: Sequence[tuple[float, float, float, float]], rule: EndRule) -> bool:
    """Blocked short of its goal, the robot may keep turning toward its best direction (rotation stays allowed):
    it has not travelled over the last ``still_s`` but its heading has moved, so it never counts as at rest."""
    t_end, x, y, _ = trajectory[-1]
    recent = [p for p in trajectory if p[0] >= t_end - rule.still_s]
    if len(recent) < 2 or trajectory[0][0] > t_end - rule.still_s:
        return False
    still = all(math.hypot(p[1] - x, p[2] - y) <= rule.still_m for p in recent)
    return still and max(abs(math.remainder(p[3] - recent[0][3], math.tau)) for p in recent) > rule.still_rad


def plot_trajectory(scene: Scene, results: Sequence[StepResult], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.patches import Circle

    from services.sim.report import _aspect, draw_scene

    fig, ax = plt.subplots(figsize=(7.0, 7.0 * _aspect(scene)), dpi=110)
    draw_scene(ax, scene)
    colors = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e")
    for k, r in enumerate(results):
        c = colors[k % len(colors)]
        xy = [(p[1], p[2]) for p in r.trajectory]
        if xy:
            ax.plot(
                [p[0] for p in xy], [p[1] for p in xy], color=c, lw=2.0, zorder=5, label=f"{k + 1}: {r.instruction}"
            )
            ax.plot(*xy[-1], marker="x" if r.collided else "s", ms=8, color=c, mec="black", zorder=6, ls="none")
        if math.isfinite(r.target[0]):
            ax.add_patch(Circle(r.target, r.success_radius, fill=False, ls="--", lw=1.2, ec=c, zorder=4))
            ax.plot(*r.target, marker="*", ms=15, mfc="gold", mec=c, zorder=6, ls="none")
    if results and results[0].trajectory:
        p0 = results[0].trajectory[0]
        ax.plot(p0[1], p0[2], marker="o", ms=9, mfc="white", mec="black", zorder=7, ls="none", label="start")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


class DemoView:
    """``reflexnav view`` as a child of the demo: the Rerun view of the run, opened or saved to ``save``.

    The very command (and drawing code, services.view) a user runs by hand,
    as its own process and a zenoh client of the demo's router: its
    subscriptions are latest-only, so when drawing lags it skips to the
    newest messages and never holds the pipeline back; it runs at a lower
    CPU priority (nice +10) so that on a busy machine the services get the
    cores first. Its output goes to ``log_path``. A view that fails (no
    viewer can be spawned, say) is reported in one line and the run goes
    on: the view is never a reason to stop the robot or the demo.
    """

    STOP_S = 30.0  # flushing a long recording to disk

    def __init__(self, scene: str, endpoint: str, save: Path | None, log_path: Path) -> None:
        self.cmd = [sys.executable, "-m", "common.cli", "view", "--scene", scene, "--connect", endpoint]
        if save is not None:
            self.cmd += ["--out", str(save)]
        self.save = save
        self.log_path = log_path
        self.proc: asyncio.subprocess.Process | None = None
        self._said = False

    async def start(self) -> None:
        from services.sim.realtime import _die_with_parent

        def child() -> None:  # between fork and exec
            _die_with_parent()
            with contextlib.suppress(OSError):
                os.nice(10)

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as out:
            self.proc = await asyncio.create_subprocess_exec(
                *self.cmd, stdin=asyncio.subprocess.DEVNULL, stdout=out, stderr=asyncio.subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0"),
                preexec_fn=child if sys.platform.startswith("linux") else None, start_new_session=True,
            )  # fmt: skip

    def check(self) -> None:
        """Say once, between instructions, that the view has gone (the run goes on without it)."""
        proc = self.proc
        if proc is not None and proc.returncode is not None and not self._said:
            self._said = True
            print(f"demo: the Rerun view exited with status {proc.returncode}; going on without it (see {self.log_path})", flush=True)

    async def stop(self) -> int | None:
        """End the view (SIGTERM: it flushes what it drew) and return its exit status (None: it never started)."""
        proc = self.proc
        if proc is None:
            return None
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), self.STOP_S)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()
        return proc.returncode


def rerun_installed() -> bool:
    return importlib.util.find_spec("rerun") is not None


def _display() -> bool:
    return sys.platform == "darwin" or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


async def drive(setup: Setup, steps: list[Step], *, listen: str, out: Path, rule: EndRule, startup_s: float,
                mode: str, view: DemoView | None = None) -> list[StepResult]:  # fmt: skip
    from services.sim.realtime import RealtimeSystem

    async with RealtimeSystem(setup, listen=listen, log_dir=out / "logs", rule=rule, startup_timeout_s=startup_s) as rt:
        try:
            if view is not None:
                await view.start()  # first, so that it sees the run from its start
            return await _drive(rt, steps, listen=listen, out=out, mode=mode, view=view)
        finally:
            if view is not None:
                _report_view(view, await view.stop())


def _report_view(view: DemoView, status: int | None) -> None:
    if view.save is None:
        if status not in (0, -signal.SIGTERM, None) and not view._said:
            print(f"demo: the Rerun view exited with status {status} (see {view.log_path})", flush=True)
        return
    if status == 0 and view.save.is_file():
        size = view.save.stat().st_size / 1e6
        print(f"demo: wrote {view.save} ({size:.1f} MB; open it with `rerun {view.save}`)", flush=True)
    else:
        print(f"demo: the Rerun view exited with status {status}: no {view.save} (see {view.log_path})", flush=True)


async def _drive(rt: Any, steps: list[Step], *, listen: str, out: Path, mode: str, view: DemoView | None) -> list[StepResult]:
    print(
        f"demo: starting the simulator, clip, detic, fusion and base on {listen} (logs in {out / 'logs'})",
        flush=True,
    )
    await rt.start_services()
    await rt.start_sim(0)
    print("demo: loading the scorers, the e-stop holds the robot meanwhile", flush=True)
    took = await rt.warm_up(steps[0].instruction)
    print(f"demo: scorers ready after {took:.1f} s; driving", flush=True)
    results = []
    run = Run(mode, 0, 0, tuple(steps))
    for index, step in enumerate(steps):
        print(f"demo: instruction {index + 1}/{len(steps)}: {step.instruction!r}", flush=True)
        result = await rt.step(step, run, index)
        results.append(result)
        print(f"demo: step {index + 1} ended ({result.end}) after {result.time_s:.1f} s", flush=True)
        if result.collided:
            break
        if view is not None:
            view.check()
    return results


def build_parser(prog: str) -> Parser:
    p = Parser(prog=prog, description=__doc__)
    p.add_argument(
        "--scene", default="basic", help="a shipped scene (basic, advanced) or a YAML/JSON file (default: basic)"
    )
    p.add_argument("--instruction", default=None,
                   help=f"what to say (default: {DEFAULT_INSTRUCTION!r}; on a sequence scene, its instructions in turn)")  # fmt: skip
    p.add_argument("--perception", choices=("auto", "oracle", "models"), default="auto",
                   help="auto (default): the real models when their weights are present or downloadable, else the stand-ins")  # fmt: skip
    p.add_argument("--fusion-mode", choices=MODES, default="all", help="fusion mode (default: all)")
    p.add_argument("--headless", action="store_true", help="no viewer window: save the Rerun view to DIR/demo.rrd (the PNG is written either way)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"where trajectory.png and the logs go (default: {DEFAULT_OUT})")
    p.add_argument("--time-limit-s", type=float, default=60.0, help="longest drive per instruction, s (default: 60)")
    p.add_argument("--listen", default=DEFAULT_LISTEN, help=f"the router's endpoint (default: {DEFAULT_LISTEN})")
    p.add_argument("--args", action="append", default=[], metavar="SERVICE=ARGS",
                   help="extra flags for one service (sim, clip, detic, fusion, base), e.g. clip='--clip-pretrained DIR'")  # fmt: skip
    return p


def main(argv: Sequence[str] | None = None, prog: str = "reflexnav demo") -> int:
    from common.log import setup_logging

    a = build_parser(prog).parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        scene = load_scene(a.scene)
        check_endpoint(a.listen, "--listen")
        extra = parse_extra_args(a.args)
        unknown = set(extra) - {"sim", "clip", "detic", "fusion", "base"}
        if unknown:
            raise ValueError(f"--args: unknown service(s) {', '.join(sorted(unknown))}")
        if not a.time_limit_s > 0:
            raise ValueError(f"--time-limit-s: {a.time_limit_s} is not positive")
        models_setup = system_setup(a.scene, perception="models", extra=extra)
        models_setup.check()
        system_setup(a.scene, perception="oracle", extra=extra).check()
    except SceneError as exc:
        usage_error(prog, f"--scene: {exc}")
    except (ValueError, BusConfigError, SettingsError) as exc:
        usage_error(prog, str(exc))
    check_output(prog, "--out", Path(a.out), folder=True)  # before the run, not after it
    setup_logging("WARNING", "text")
    perception, why = choose_perception(a.perception, models_setup)
    print(f"demo: {why}", flush=True)
    setup = system_setup(a.scene, perception=perception, extra=extra)
    steps = steps_for(scene, a.instruction)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    view = None
    endpoint = LaunchPlan(listen=a.listen, services=()).child_endpoint
    if not rerun_installed():
        print("demo: no view: rerun-sdk is not installed (pip install 'reflexnav[view]'); the PNG is written either way", flush=True)
    elif not a.headless and _display():
        print("demo: opening the Rerun view (reflexnav view)", flush=True)
        view = DemoView(a.scene, endpoint, None, out / "logs" / "view.log")
    else:
        why = "" if a.headless else " (no display)"
        print(f"demo: saving the Rerun view to {out / 'demo.rrd'}{why}; the PNG is written either way", flush=True)
        (out / "demo.rrd").unlink(missing_ok=True)
        view = DemoView(a.scene, endpoint, out / "demo.rrd", out / "logs" / "view.log")
    from services.sim.realtime import ServiceFailed

    rule = EndRule(max_time_s=a.time_limit_s)
    t0 = time.monotonic()
    try:
        results = asyncio.run(
            drive(setup, steps, listen=a.listen, out=out, rule=rule, startup_s=STARTUP_S[perception],
                  mode=a.fusion_mode, view=view)  # fmt: skip
        )
    except RouterUnavailable as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except ServiceFailed as exc:
        print(f"{prog}: a service failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    png = plot_trajectory(
        scene, results, out / "trajectory.png", f"{scene.name}: {perception} perception, mode {a.fusion_mode}"
    )
    print(f"demo: wrote {png} ({time.monotonic() - t0:.0f} s in all)", flush=True)
    for result in results:  # the last line is the summary of the last instruction
        print(summary_line(result, rule=rule), flush=True)
    return 0


COMMAND = Command(
    "demo", "watch the system drive in the simulator: every service over zenoh, no robot, no camera", main
)

if __name__ == "__main__":
    sys.exit(main())
