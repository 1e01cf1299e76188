"""The fast way: the whole simulated system in one process, on a simulated clock.

Runs the code the services run, configured by the same settings
(:class:`services.sim.experiment.Setup`), without a bus and without waiting:

* the simulator's :class:`~services.sim.world.World` (its physics, renderer
  and laser), the robot's command timeout, and the scan sent through the ROS 1
  encoding and the base bridge's decoder (:mod:`services.sim.rosio`,
  :class:`services.base.ros.Ros1Codec`);
* both scorers' model sides (:class:`common.scorer.SectorModel`: the stand-ins,
  or the real models) and the scorer loop's own result-to-``Scores`` code
  (normalisation, evidence mask) with the loop's timing: each takes the newest
  frame when it is free, at most ``max_rate_hz`` times a second, and its
  result is published ``compute_s`` later (:class:`Latency`), dropped if the
  instruction changed meanwhile;
* fusion's :class:`~services.fusion.controller.ReflexController` at its
  ``rate_hz``; the base bridge's :class:`~services.base.safety.CommandGate`
  at its ``publish_hz``.

Time advances in fixed steps of :data:`TICK_S`; at each, whatever is due
runs in the order frames, laser, scorers, fusion, base, then the physics
steps the robot. A 30 s step takes about a second of CPU with the stand-ins
(the renderer dominates; the stand-ins need the truth only, so the colour
lookup is skipped).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from common.bus import Received
from common.log import RateLimitedLog
from common.messages import ANSWER_REASONS, Instruction, Scores
from common.scorer import ScorerStats, SectorModel, _scores_message
from common.sectors import sector_yaws
from services.base.safety import ZERO, CommandGate
from services.fusion.controller import ReflexController
from services.sim import render
from services.sim.experiment import EndRule, Run, Setup, StepResult, StepWatch, not_run
from services.sim.scene import load_scene
from services.sim.truth import LocalTruth

log = logging.getLogger("sim.fast")

#: The simulated clock's step (s): every rate of the system is honoured to within it.
TICK_S = 0.005
#: Simulated wall clock at t = 0 (ns): any realistic epoch; stamps only need to be positive.
EPOCH_NS = 1_800_000_000 * 10**9


@dataclass(frozen=True)
class Latency:
    """From taking a frame to publishing its scores, per scorer, on the simulated clock (s).

    The defaults are what the real-time system shows with the stand-ins on a
    2-core machine (docs/eval.md): about 25 ms from a frame's capture stamp to
    its scores, of which rendering is 20 ms and the stand-in 1-2 ms; the
    wait for a scorer's rate cap comes on top, as in the loop. Give the real
    models' compute time (``Scores.compute_ms``) to simulate them.
    """

    clip_s: float = 0.025
    detic_s: float = 0.025


class Perception:
    """Both scorers' model sides for the fast way, built once and reused by every run."""

    def __init__(self, setup: Setup) -> None:
        self.clip_settings = setup.settings("clip")
        self.detic_settings = setup.settings("detic")
        self.truth = LocalTruth()
        self._encoders: dict[tuple[str, int], Any] = {}
        self.clip: SectorModel = self._build_clip()
        self.detic: SectorModel = self._build_detic()
        self.stand_ins = [m for m in ("clip", "detic") if getattr(self, m).name.startswith("oracle:")]

    def _encoder(self, model: str, cache_size: int = 4096) -> Any:
        from services.detic.sbert import SentenceEncoder

        key = (model, cache_size)
        if key not in self._encoders:
            self._encoders[key] = SentenceEncoder(model, cache_size=cache_size)
        return self._encoders[key]

    def _build_clip(self) -> SectorModel:
        s = self.clip_settings
        if s.clip_backend == "oracle":
            from services.clip.oracle import OracleClip

            cfg = s.clip_backend_config
            return OracleClip(cfg, self._encoder(cfg.sbert_model), self.truth, n_split=s.n_split, overlap=s.overlap)
        from services.clip.backend import CLIP_BACKENDS
        from common.runtime import apply_threads

        apply_threads(s.threads)
        return CLIP_BACKENDS.build(s.clip_backend, s.clip_backend_config, s.context(None))

    def _build_detic(self) -> SectorModel:
        s = self.detic_settings
        if s.detector == "oracle":
            from services.detic.detectors.oracle import OracleDetector
            from services.detic.service import DeticScorer
            from services.detic.vocabulary import load_vocabulary

            detector = OracleDetector(s.detector_config, load_vocabulary(s.vocabulary), self.truth)
            encoder = self._encoder(s.sbert_model, s.sentence_cache_size)
            return DeticScorer(detector, encoder, n_split=s.n_split, overlap=s.overlap)
        from services.detic.service import build_scorer

        return build_scorer(s)

    @property
    def needs_pixels(self) -> bool:
        return len(self.stand_ins) < 2

    def reseed(self, seed: int) -> None:
        """Restart the stand-ins' noise for a new run."""
        for model in (self.clip, getattr(self.detic, "detector", None)):
            if hasattr(model, "reseed"):
                model.reseed(seed)


@dataclass
class _Frame:
    seq: int
    stamp_ns: int
    band: np.ndarray


class _Scorer:
    """One scorer loop on the simulated clock (common.scorer.run_scorer's timing, see the module docstring)."""

    def __init__(self, name: str, model: SectorModel, n_split: int, max_rate_hz: float, compute_s: float) -> None:
        self.name, self.model = name, model
        self.period_s = 1.0 / max_rate_hz
        self.compute_s = compute_s
        self.yaws = tuple(sector_yaws(n_split).tolist())
        self.key = f"scores/{name}"
        self.stats = ScorerStats()
        self.warn = RateLimitedLog(log)
        self.prepared: str | None = None
        self.reset()

    def reset(self) -> None:
        self.last_start = -math.inf
        self.seen_seq = -1
        self.pending: tuple[float, Any, _Frame, Instruction] | None = None
        self.latest: Received[Scores] | None = None

    def tick(self, t: float, now_ns: int, frame: _Frame | None, ins: Instruction | None) -> None:
        if self.pending is not None and t >= self.pending[0] - 1e-9:
            _, result, f, was = self.pending
            self.pending = None
            if ins is not None and ins.id == was.id and not result.skipped:
                msg = _scores_message(
                    self.model.name, f, was, self.yaws, result, self.compute_s * 1e3, now_ns, self.warn, self.stats  # type: ignore[arg-type]
                )
                if msg is not None:
                    self.latest = Received(self.key, msg, now_ns)
        if (
            self.pending is not None
            or frame is None
            or frame.seq <= self.seen_seq
            or t < self.last_start + self.period_s - 1e-9
        ):
            return
        self.seen_seq = frame.seq
        if ins is None or ins.is_stop:
            return
        self.last_start = t
        if self.prepared != ins.text:
            self.model.prepare(ins.text)
            self.prepared = ins.text
        result = self.model.score([frame.band])[0]
        self.pending = (t + self.compute_s, result, frame, ins)


class FastSystem:
    """Runs :class:`~services.sim.experiment.Run` s of one setup (see the module docstring)."""

    def __init__(self, setup: Setup, *, perception: Perception | None = None, latency: Latency = Latency(),
                 rule: EndRule = EndRule()) -> None:  # fmt: skip
        from services.base.ros import Ros1Codec, SensorPose

        self.setup = setup
        self.sim = setup.settings("sim")
        self.scene = load_scene(self.sim.scene)
        self.fusion = setup.settings("fusion")
        self.base = setup.settings("base")
        self.perception = perception or Perception(setup)
        self.latency = latency
        self.rule = rule
        self.codec = Ros1Codec()
        self.laser_pose = SensorPose(self.base.laser_x_m, self.base.laser_y_m, self.base.laser_yaw_rad)
        p = self.perception
        self.scorers = {
            "clip": _Scorer("clip", p.clip, p.clip_settings.n_split, p.clip_settings.max_rate_hz, latency.clip_s),
            "detic": _Scorer("detic", p.detic, p.detic_settings.n_split, p.detic_settings.max_rate_hz, latency.detic_s),
        }

    def run(self, run: Run) -> list[StepResult]:
        """One run: its steps in turn from the perturbed start of its seed."""
        from services.sim.rosio import encode_scan

        world = self.sim.world(scene=self.scene, seed=run.seed)
        renderer = render.renderer(world.scene, world.band_width, world.band_height)
        pixels = self.perception.needs_pixels
        blank = np.zeros((1, 1, 3), np.uint8)
        self.perception.reseed(run.seed)
        for s in self.scorers.values():
            s.reset()
        controller = ReflexController(self.fusion.control())
        gate = CommandGate(self.base.limits())
        frame_dt, scan_dt = 1.0 / self.sim.frame_rate_hz, 1.0 / self.sim.scan_rate_hz
        fusion_dt, base_dt = 1.0 / self.fusion.rate_hz, 1.0 / self.base.publish_hz
        cmd_timeout_s = self.sim.cmd_timeout_ms / 1e3
        # Loop phases within a period: frames first, then the laser, fusion and the base (arbitrary, fixed).
        due = {"frame": 0.0, "scan": 0.011, "fusion": 0.023, "base": 0.037}
        frame: _Frame | None = None
        scan: Received[Any] | None = None
        cmd, cmd_t = ZERO, -math.inf
        seq = scan_seq = 0
        t = 0.0
        results: list[StepResult] = []
        ins_id = 0
        for index, step in enumerate(run.steps):
            if world.collided:  # a collision ends the run
                results.append(not_run(step, run.mode, run.trial, index, world.pose))
                continue
            ins_id += 1
            ns = EPOCH_NS + round(t * 1e9)
            ins = Instruction(id=ins_id, text=step.instruction, stamp_ns=ns, mode=run.mode)
            watch = StepWatch(self.rule, t)
            start_error, path0 = world.distance_to(step.target), world.path_m
            trajectory = [(0.0, *world.pose)]
            used = ("clip", "detic") if run.mode == "all" else (run.mode,)
            while True:
                mono = round(t * 1e9)
                now = EPOCH_NS + mono
                if t >= due["frame"] - 1e-9:
                    due["frame"] += frame_dt
                    rgb, truth = renderer.render(world.pose, pixels=pixels)
                    band = rgb if rgb is not None else np.broadcast_to(blank, (world.band_height, world.band_width, 3))
                    self.perception.truth.attach(band, truth)
                    frame = _Frame(seq, now, band)
                    seq += 1
                    trajectory.append((t - watch.begin_s, *world.pose))
                if t >= due["scan"] - 1e-9:
                    due["scan"] += scan_dt
                    payload = encode_scan(self.codec, world.scan(), seq=scan_seq, stamp_ns=now)
                    scan_seq += 1
                    msg = self.codec.decode_scan(
                        payload, now_ns=now, pose=self.laser_pose, stamp_from=self.base.stamp_from
                    )
                    scan = Received("sensors/scan", msg, now)
                for name in used:
                    self.scorers[name].tick(t, now, frame, ins)
                if t >= due["fusion"] - 1e-9:
                    due["fusion"] += fusion_dt
                    clip, detic = self.scorers["clip"].latest, self.scorers["detic"].latest
                    decision = controller.step(now, ins, clip, detic, scan, False)
                    gate.on_command(decision.velocity, mono)
                    if decision.velocity.reason in ANSWER_REASONS:
                        watch.engage(t)
                    watch.reason(decision.velocity.reason)
                if t >= due["base"] - 1e-9:
                    due["base"] += base_dt
                    out = gate.tick(mono)
                    if out is not None:
                        cmd, cmd_t = out, t
                following = cmd if t - cmd_t <= cmd_timeout_s and not world.collided else ZERO
                world.step(following, TICK_S)
                t += TICK_S
                end = watch.update(t, world.pose, world.collided, world.collision_time_s)
                if end:
                    break
            trajectory.append((t - watch.begin_s, *world.pose))
            final = world.distance_to(step.target)
            results.append(
                StepResult(
                    instruction=step.instruction, mode=run.mode, trial=run.trial, step=index,
                    start_error_m=start_error, final_error_m=final, success=final <= step.success_radius and not world.collided,
                    collided=world.collided, time_s=watch.time_s, path_m=world.path_m - path0, end=end, task=step.task,
                    target=step.target, success_radius=step.success_radius, trajectory=trajectory,
                )
            )  # fmt: skip
        return results

    def run_all(self, runs: Sequence[Run], progress: Any = None) -> list[StepResult]:
        out = []
        for i, r in enumerate(runs):
            out.extend(self.run(r))
            if progress is not None:
                progress(i + 1, len(runs), out[-len(r.steps) :])
        return out
