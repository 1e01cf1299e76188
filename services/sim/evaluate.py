"""``reflexnav eval``: the paper's experiments on a simulated scene, with numbers.

    reflexnav eval --scene basic                       # every task x mode x 5 trials, fast, in-process
    reflexnav eval --scene basic --realtime            # the same, every service as its own process over zenoh
    reflexnav eval --scene advanced --fusion-mode all  # the paper's instruction sequence in one run
    reflexnav eval --scene basic --n-split 4,8,16      # a sweep: one result set per setting, and sweep.md
    reflexnav eval --scene basic --sector-profile      # the paper's preliminary experiment (N_split = 4)

Every run starts at the scene's start perturbed by its trial's seed and
gives its instruction(s) in one fusion mode; a step ends after 30 s, at a
collision, or once the robot has not moved for 2 s (docs/eval.md). Writes
``DIR/results.json``, ``DIR/results.md`` and ``DIR/<scene>-<task>.png``
(default ``DIR`` = ``eval-out``); a sweep writes one such set per setting
under ``DIR/<setting>/`` and compares them in ``DIR/sweep.md``.

Perception is the simulation stand-ins by default (``--perception
oracle``); ``--perception models`` runs the real CLIP and detector on the
rendered bands (their weights must be at hand; ``--args clip=...`` and
``--args detic=...`` pass the scorers' flags, as ``reflexnav up`` does).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import math
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from common.cliparse import Command, Parser, check_output, usage_error
from common.launcher import RouterUnavailable, parse_extra_args
from common.settings import SettingsError
from common.zconfig import BusConfigError, check_endpoint
from services.sim.experiment import MODES, EndRule, Setup, StepResult, plan_runs, system_setup
from services.sim.scene import Scene, SceneError, load_scene

log = logging.getLogger("sim.eval")

DEFAULT_OUT = "eval-out"
#: The start's perturbation of every trial: small, as when a person puts the robot down.
DEFAULT_JITTER_M = 0.05
DEFAULT_JITTER_RAD = 0.1
#: ``--smoothing on``: fusion's EMA weight of the past.
DEFAULT_EMA_ALPHA = 0.5


# -- sweeps ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Knob:
    """A sweepable option: its flag, and the service arguments one value becomes."""

    name: str
    help: str
    parse: Callable[[str], Any]
    to_args: Callable[[Any], dict[str, tuple[str, ...]]]
    stand_in: str = ""  # the service whose stand-in the knob needs ("clip", "detic"), if any


def _rate(raw: str) -> float:
    value = float(raw)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{raw} is not a probability in [0, 1]")
    return value


def _positive_int(raw: str) -> int:
    value = int(raw)
    if value < 1:
        raise ValueError(f"{raw} is not a positive integer")
    return value


def _onoff(raw: str) -> bool:
    low = raw.strip().lower()
    if low in ("on", "true", "1", "yes"):
        return True
    if low in ("off", "false", "0", "no"):
        return False
    raise ValueError(f"{raw!r} is not on or off")


KNOBS = (
    Knob("n_split", "sectors N of both scorers, e.g. 4,8,16", _positive_int,
         lambda v: {"clip": ("--n-split", str(v)), "detic": ("--n-split", str(v))}),
    Knob("n_extract", "best sectors fusion combines, e.g. 1,2,3", _positive_int, lambda v: {"fusion": ("--n-extract", str(v))}),
    Knob("miss_rate", "oracle detector: probability of missing an object per frame, e.g. 0,0.3", _rate,
         lambda v: {"detic": ("--oracle-miss-rate", str(v))}, "detic"),
    Knob("wrong_label_rate", "oracle detector: probability of a wrong label, e.g. 0,0.2", _rate,
         lambda v: {"detic": ("--oracle-wrong-label-rate", str(v))}, "detic"),
    Knob("flicker_rate", "oracle detector: per-frame flip of an object's detected state, e.g. 0,0.2", _rate,
         lambda v: {"detic": ("--oracle-flicker-rate", str(v))}, "detic"),
    Knob("clip_noise", "oracle CLIP: noise std on s_i, e.g. 0,0.05", lambda raw: float(raw),
         lambda v: {"clip": ("--oracle-noise-std", str(v))}, "clip"),
    Knob("smoothing", "fusion's smoothing of a_i: off,on (on = --ema-alpha)", _onoff, lambda v: {}),
)  # fmt: skip


def _values(knob: Knob, raw: str) -> list[Any]:
    out = []
    for item in raw.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            out.append(knob.parse(item))
        except ValueError as exc:
            raise ValueError(f"--{knob.name.replace('_', '-')}: {exc}") from None
    if not out:
        raise ValueError(f"--{knob.name.replace('_', '-')}: give at least one value")
    return out


def _label(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class Config:
    """One setting of the swept knobs (empty: the services' defaults)."""

    values: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        return ",".join(f"{k}={_label(v)}" for k, v in self.values) or "default"

    def extra_args(self, ema_alpha: float) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for name, value in self.values:
            knob = next(k for k in KNOBS if k.name == name)
            args = (
                knob.to_args(value)
                if name != "smoothing"
                else {"fusion": ("--ema-alpha", str(ema_alpha if value else 0.0))}
            )
            for service, words in args.items():
                out.setdefault(service, []).extend(words)
        return out


def configs(sweeps: dict[str, list[Any]]) -> list[Config]:
    """Every combination of the swept values (a knob given one value applies to all)."""
    names = list(sweeps)
    return [Config(tuple(zip(names, combo))) for combo in itertools.product(*(sweeps[n] for n in names))]


# -- command line ---------------------------------------------------------------------------


def build_parser(prog: str = "reflexnav eval") -> Parser:
    p = Parser(prog=prog, description=__doc__)
    p.add_argument(
        "--scene", default="basic", help="a shipped scene (basic, advanced) or a YAML/JSON file (default: basic)"
    )
    p.add_argument("--fusion-mode", default="all,clip,detic", metavar="MODES",
                   help="fusion modes, comma-separated (default: all,clip,detic)")  # fmt: skip
    p.add_argument("--trials", type=int, default=5, help="trials per task and mode (default: 5)")
    p.add_argument(
        "--tasks", default="", help="only these tasks of the scene, numbered from 1, e.g. 1,3 (default: all)"
    )
    p.add_argument("--seed", type=int, default=0, help="trial k uses seed SEED+k for its start and noise (default: 0)")
    p.add_argument("--realtime", action="store_true", help="every service as its own process over zenoh, in real time")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"where results go (default: {DEFAULT_OUT})")
    p.add_argument("--perception", choices=("oracle", "models"), default="oracle",
                   help="oracle: the simulation stand-ins (default); models: the real CLIP and detector")  # fmt: skip
    g = p.add_argument_group("sweeps (comma-separated values; several knobs: every combination)")
    for knob in KNOBS:
        g.add_argument(f"--{knob.name.replace('_', '-')}", metavar="VALUES", help=knob.help)
    g.add_argument(
        "--ema-alpha",
        type=float,
        default=DEFAULT_EMA_ALPHA,
        help=f"the EMA weight --smoothing on uses (default: {DEFAULT_EMA_ALPHA})",
    )
    p.add_argument("--sector-profile", action="store_true",
                   help="the paper's preliminary experiment instead: mean a_i per sector over 10 frames at the start, N_split = 4")  # fmt: skip
    p.add_argument("--profile-frames", type=int, default=10, help="frames averaged by --sector-profile (default: 10)")
    p.add_argument(
        "--start-jitter-m",
        type=float,
        default=DEFAULT_JITTER_M,
        help=f"start perturbation in x and y, ± m (default: {DEFAULT_JITTER_M})",
    )
    p.add_argument(
        "--start-jitter-rad",
        type=float,
        default=DEFAULT_JITTER_RAD,
        help=f"start heading perturbation, ± rad (default: {DEFAULT_JITTER_RAD})",
    )
    p.add_argument("--time-limit-s", type=float, default=30.0, help="a step ends after this long (default: 30)")
    p.add_argument(
        "--still-s", type=float, default=2.0, help="a step ends when the robot has not moved for this long (default: 2)"
    )
    p.add_argument("--args", action="append", default=[], metavar="SERVICE=ARGS",
                   help="extra flags for one service (sim, clip, detic, fusion, base), as `reflexnav up --args`")  # fmt: skip
    p.add_argument("--listen", default="", help="--realtime: the router's endpoint (default: a free loopback port)")
    p.add_argument("--quiet", action="store_true", help="no line per run")
    return p


@dataclass
class Options:
    scene: Scene
    scene_arg: str
    modes: tuple[str, ...]
    tasks: tuple[int, ...] | None
    trials: int
    seed: int
    realtime: bool
    out: Path
    perception: str
    configs: list[Config]
    swept: bool
    ema_alpha: float
    extra: dict[str, tuple[str, ...]]
    rule: EndRule
    listen: str
    quiet: bool
    sector_profile: bool
    profile_frames: int

    def setup(self, config: Config) -> Setup:
        extra: dict[str, list[str]] = {k: list(v) for k, v in self.extra.items()}
        extra.setdefault("sim", [])
        extra["sim"] = ["--start-jitter-m", str(self.jitter_m), "--start-jitter-rad", str(self.jitter_rad)] + extra[
            "sim"
        ]
        for service, words in config.extra_args(self.ema_alpha).items():
            extra.setdefault(service, []).extend(words)
        return system_setup(self.scene_arg, perception=self.perception, extra=extra)

    jitter_m: float = DEFAULT_JITTER_M
    jitter_rad: float = DEFAULT_JITTER_RAD


def parse(argv: Sequence[str], prog: str) -> Options:
    parser = build_parser(prog)
    a = parser.parse_args(list(argv))
    try:
        scene = load_scene(a.scene)
    except SceneError as exc:
        usage_error(prog, f"--scene: {exc}")
    modes = tuple(m.strip() for m in a.fusion_mode.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        usage_error(prog, f"--fusion-mode: {', '.join(bad) or '(none)'} not among {', '.join(MODES)}")
    if a.trials < 1:
        usage_error(prog, f"--trials: {a.trials} is below 1")
    if not scene.tasks and not a.sector_profile:
        usage_error(prog, f"--scene: {scene.name} has no tasks to run")
    sweeps: dict[str, list[Any]] = {}
    tasks = None
    try:
        if a.tasks.strip():
            tasks = tuple(int(t) - 1 for t in a.tasks.split(",") if t.strip())
            if not tasks or any(not 0 <= t < len(scene.tasks) for t in tasks):
                raise ValueError(f"--tasks: {a.tasks!r}: {scene.name} has tasks 1 to {len(scene.tasks)}")
        for knob in KNOBS:
            raw = getattr(a, knob.name)
            if raw is not None:
                sweeps[knob.name] = _values(knob, raw)
                if knob.stand_in and a.perception != "oracle":
                    raise ValueError(
                        f"--{knob.name.replace('_', '-')} sets the {knob.stand_in} stand-in's noise; it needs --perception oracle"
                    )
        extra = parse_extra_args(a.args)
        unknown = set(extra) - {"sim", "clip", "detic", "fusion", "base"}
        if unknown:
            raise ValueError(f"--args: unknown service(s) {', '.join(sorted(unknown))}")
        if a.listen:
            check_endpoint(a.listen, "--listen")
        if not (a.time_limit_s > 0 and a.still_s > 0 and a.start_jitter_m >= 0 and a.start_jitter_rad >= 0):
            raise ValueError("--time-limit-s and --still-s must be positive, the jitters not negative")
    except (ValueError, BusConfigError) as exc:
        usage_error(prog, str(exc))
    check_output(prog, "--out", Path(a.out), folder=True)  # before the run, not after it
    cfgs = configs(sweeps)
    opts = Options(
        scene=scene, scene_arg=a.scene, modes=modes, tasks=tasks, trials=a.trials, seed=a.seed, realtime=a.realtime, out=Path(a.out),
        perception=a.perception, configs=cfgs, swept=len(cfgs) > 1, ema_alpha=a.ema_alpha, extra=extra,
        rule=EndRule(max_time_s=a.time_limit_s, still_s=a.still_s), listen=a.listen, quiet=a.quiet,
        sector_profile=a.sector_profile, profile_frames=max(1, a.profile_frames), jitter_m=a.start_jitter_m,
        jitter_rad=a.start_jitter_rad,
    )  # fmt: skip
    for cfg in cfgs:  # every service's arguments must parse before anything runs
        try:
            opts.setup(cfg).check()
        except SettingsError as exc:
            usage_error(prog, f"{cfg.label}: {exc}")
    return opts


# -- running --------------------------------------------------------------------------------


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _progress(opts: Options, label: str) -> Callable[[int, int, list[StepResult]], None]:
    def say(i: int, n: int, results: list[StepResult]) -> None:
        if opts.quiet:
            return
        for r in results:
            outcome = "collision" if r.collided else ("success" if r.success else "missed")
            where = f" [{label}]" if opts.swept else ""
            print(
                f"[{i}/{n}]{where} {r.mode} trial {r.trial} step {r.step + 1}: {r.instruction!r}: "
                f"{r.start_error_m:.2f} -> {r.final_error_m:.2f} m, {outcome}, {r.time_s:.1f} s ({r.end})",
                flush=True,
            )

    return say


def run_config(opts: Options, config: Config) -> tuple[list[StepResult], dict[str, Any]]:
    """Every run of one configuration, the fast way or the real-time way; returns results and run facts."""
    setup = opts.setup(config)
    runs = plan_runs(opts.scene, opts.modes, opts.trials, opts.seed, tasks=opts.tasks)
    t0 = time.monotonic()
    facts: dict[str, Any] = {"way": "realtime" if opts.realtime else "fast", "runs": len(runs)}
    if opts.realtime:
        from services.sim.realtime import RealtimeSystem

        async def go() -> list[StepResult]:
            listen = opts.listen or free_endpoint()
            logs = opts.out / (config.label if opts.swept else "") / "logs"
            async with RealtimeSystem(setup, listen=listen, log_dir=logs, rule=opts.rule) as rt:
                results = await rt.run_all(runs, progress=_progress(opts, config.label))
                facts["delay_ms_median"] = {m: float(np.median(v)) for m, v in rt.delay_ms.items() if v}
                facts["compute_ms_median"] = {m: float(np.median(v)) for m, v in rt.compute_ms.items() if v}
                return results

        results = asyncio.run(go())
    else:
        from services.sim.fast import FastSystem

        system = FastSystem(setup, rule=opts.rule)
        facts["stand_ins"] = system.perception.stand_ins
        results = system.run_all(runs, progress=_progress(opts, config.label))
    facts["wall_s"] = round(time.monotonic() - t0, 1)
    return results, facts


def _notes(opts: Options, config: Config, facts: dict[str, Any]) -> list[str]:
    how = (
        "real time, every service as its own process over zenoh"
        if opts.realtime
        else "fast, in-process on a simulated clock"
    )
    perception = (
        "the simulation stand-ins (oracle CLIP and detector on the ground truth)"
        if opts.perception == "oracle"
        else "the real models"
    )
    return [
        f"Scene `{opts.scene.name}`, {opts.trials} trial(s) per task and mode, seed {opts.seed}, start within "
        f"±{opts.jitter_m:g} m / ±{opts.jitter_rad:g} rad; perception: {perception}; setting: `{config.label}`.",
        f"Run {how}: {facts['runs']} runs in {facts['wall_s']:.0f} s. A step ends after {opts.rule.max_time_s:g} s, at a "
        f"collision, or when the robot has not moved for {opts.rule.still_s:g} s; success = final error within the task's "
        "success radius and no collision.",
    ]


def write_sweep(opts: Options, table: list[tuple[Config, list[StepResult], dict[str, Any]]]) -> list[Path]:
    from services.sim.report import summary

    lines = [f"# Sweep on `{opts.scene.name}`", "", f"{opts.trials} trial(s) per task and mode, seed {opts.seed}. "
             "Per setting and mode: success rate over every step, mean final error (m), collisions.", ""]  # fmt: skip
    header = "| setting | " + " | ".join(f"{m}: success | {m}: error | {m}: coll." for m in opts.modes) + " |"
    lines += [header, "|---|" + "---|---|---|" * len(opts.modes)]
    data = []
    for cfg, results, facts in table:
        row = [f"`{cfg.label}`"]
        entry: dict[str, Any] = {"setting": dict(cfg.values), "wall_s": facts["wall_s"], "modes": {}}
        for m in opts.modes:
            rs = [r for r in results if r.mode == m]
            rate = sum(r.success for r in rs) / len(rs) if rs else math.nan
            err = float(np.mean([r.final_error_m for r in rs])) if rs else math.nan
            coll = sum(r.collided for r in rs)
            row += [f"{rate:.0%}", f"{err:.2f}", str(coll)]
            entry["modes"][m] = {"success_rate": rate, "final_error_m": err, "collisions": coll, "steps": len(rs)}
        entry["per_task"] = {f"{t}:{m}": v for (t, m), v in summary(results).items()}
        lines.append("| " + " | ".join(row) + " |")
        data.append(entry)
    out_md, out_json = opts.out / "sweep.md", opts.out / "sweep.json"
    out_md.write_text("\n".join(lines) + "\n")
    out_json.write_text(json.dumps({"scene": opts.scene.name, "settings": data}, indent=1) + "\n")
    return [out_md, out_json]


def evaluate(opts: Options) -> int:
    from services.sim.report import write_results

    t0 = time.monotonic()
    table = []
    for cfg in opts.configs:
        out = opts.out / cfg.label if opts.swept else opts.out
        if not opts.quiet:
            print(
                f"eval: {opts.scene.name}, setting {cfg.label}, {'real time' if opts.realtime else 'fast'} -> {out}",
                flush=True,
            )
        results, facts = run_config(opts, cfg)
        files = write_results(out, opts.scene, results, title=f"{opts.scene.name} ({cfg.label})" if opts.swept else opts.scene.name,
                              notes=_notes(opts, cfg, facts))  # fmt: skip
        (out / "run.json").write_text(json.dumps({"setting": dict(cfg.values), **facts}, indent=1) + "\n")
        table.append((cfg, results, facts))
        ok = sum(r.success for r in results)
        print(f"eval: {cfg.label}: {ok}/{len(results)} steps succeeded, {sum(r.collided for r in results)} collisions, "
              f"{facts['wall_s']:.1f} s; wrote {files[0]}, {files[1]} and {len(files) - 2} plot(s)", flush=True)  # fmt: skip
    if opts.swept:
        written = write_sweep(opts, table)
        print(f"eval: wrote {written[0]}", flush=True)
    print(f"eval: done in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


# -- the preliminary experiment -----------------------------------------------------------


def sector_profile(opts: Options, n_split: int = 4) -> dict[str, Any]:
    """Mean a_i per sector over ``opts.profile_frames`` frames at the start, for each task's instruction."""
    from common.log import RateLimitedLog
    from common.messages import Instruction
    from common.scorer import ScorerStats, _scores_message
    from common.sectors import sector_yaws
    from services.sim.fast import EPOCH_NS, Perception, _Frame
    from services.sim.render import renderer

    setup = opts.setup(Config()).plus("clip", "--n-split", str(n_split)).plus("detic", "--n-split", str(n_split))
    perception = Perception(setup)
    world = setup.settings("sim").replace(seed=opts.seed, start_jitter_m=0.0, start_jitter_rad=0.0).world()
    render = renderer(world.scene, world.band_width, world.band_height)
    yaws = tuple(sector_yaws(n_split).tolist())
    warn, stats = RateLimitedLog(log), ScorerStats()
    out: dict[str, Any] = {"scene": opts.scene.name, "n_split": n_split, "frames": opts.profile_frames,
                           "sector_yaw_deg": [round(math.degrees(y), 1) for y in yaws], "instructions": {}}  # fmt: skip
    blank = np.zeros((1, 1, 3), np.uint8)
    frames = []
    for k in range(opts.profile_frames):
        rgb, truth = render.render(world.pose, pixels=perception.needs_pixels)
        band = rgb if rgb is not None else np.broadcast_to(blank, (world.band_height, world.band_width, 3))
        frames.append((_Frame(k, EPOCH_NS + k * 100_000_000, band), truth))
    for i, task in enumerate(opts.scene.tasks):
        ins = Instruction(id=i + 1, text=task.instruction, stamp_ns=EPOCH_NS)
        per: dict[str, list[np.ndarray]] = {"clip": [], "detic": []}
        for name in per:
            model = getattr(perception, name)
            model.prepare(task.instruction)
            for frame, truth in frames:
                perception.truth.attach(frame.band, truth)
                result = model.score([frame.band])[0]
                msg = _scores_message(model.name, frame, ins, yaws, result, 0.0, EPOCH_NS, warn, stats)  # type: ignore[arg-type]
                if msg is not None:
                    per[name].append(np.asarray(msg.normalized))
        a = {m: np.mean(v, axis=0) if v else np.full(n_split, np.nan) for m, v in per.items()}
        e = (
            np.mean([c * d for c, d in zip(per["clip"], per["detic"])], axis=0)
            if per["clip"] and per["detic"]
            else np.full(n_split, np.nan)
        )
        out["instructions"][task.instruction] = {"clip": a["clip"].round(3).tolist(), "detic": a["detic"].round(3).tolist(),
                                                 "all": np.asarray(e).round(3).tolist()}  # fmt: skip
    return out


def profile_text(profile: dict[str, Any]) -> str:
    lines = [f"Sector profile on {profile['scene']}: mean a_i over {profile['frames']} frames at the start, "
             f"N_split = {profile['n_split']} (sector yaw: 0 = ahead, + = left)"]  # fmt: skip
    head = "  sector " + "".join(f"{f'{i} ({y:+.0f}°)':>14}" for i, y in enumerate(profile["sector_yaw_deg"]))
    for text, rows in profile["instructions"].items():
        lines += ["", f"{text!r}", head]
        for name in ("clip", "detic", "all"):
            lines.append(f"  {name:<6} " + "".join(f"{v:>14.2f}" for v in rows[name]))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None, prog: str = "reflexnav eval") -> int:
    from common.log import setup_logging

    opts = parse(sys.argv[1:] if argv is None else argv, prog)
    setup_logging("WARNING", "text")
    try:
        if opts.sector_profile:
            profile = sector_profile(opts)
            text = profile_text(profile)
            print(text)
            opts.out.mkdir(parents=True, exist_ok=True)
            (opts.out / "sector-profile.json").write_text(json.dumps(profile, indent=1) + "\n")
            (opts.out / "sector-profile.md").write_text("```\n" + text + "\n```\n")
            return 0
        return evaluate(opts)
    except RouterUnavailable as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a service failing (realtime) or a model that cannot load: one message, status 1
        from common.scorer import ModelUnavailable
        from services.sim.realtime import ServiceFailed

        if isinstance(exc, (ServiceFailed, ModelUnavailable)):
            print(f"{prog}: {exc}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        return 130


COMMAND = Command("eval", "run the paper's experiments on a simulated scene (results.json, results.md, plots)", main)

if __name__ == "__main__":
    sys.exit(main())
