"""The loop both scorers share: newest frame, current instruction, own rate.

A scorer takes the newest ``frames/equirect`` as soon as it is free, at most
``max_rate_hz`` times a second, and never queues: frames that arrived while
it was busy are skipped. With the namespace ``*`` it serves every robot: the
newest frame of each robot goes into one batch, and each answer is published
under that robot's namespace.

The model work is a :class:`SectorModel`; this loop owns everything else:

* the instruction: encoded once per new id (``prepare``), in a worker thread;
  an empty instruction means stop (no scores published for it); a result
  computed for an instruction that changed meanwhile is dropped;
* validation: a result with NaN/inf similarities, or the wrong number of
  sectors, is logged and not published;
* publishing ``Scores`` (s_i, a_i, sector yaws, frame seq/stamp,
  instruction id, compute time), plus ``Detections`` when the model has them.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from common.bus import Bus, Received
from common.instruction import CurrentInstruction
from common.keys import CMD_INSTRUCTION, FRAMES_EQUIRECT, Keys
from common.log import RateLimitedLog
from common.messages import Detections, Frame, Instruction, MessageError, Scores
from common.sectors import normalize, sector_yaws


@dataclass(frozen=True)
class SectorResult:
    """What a model returns for one frame: s_i per sector, and optional extras."""

    similarity: np.ndarray
    #: Detic: the label sentence of each sector.
    sentences: tuple[str, ...] = ()
    #: Detic: (labels, boxes_xyxy, scores) on the whole band.
    detections: tuple[tuple[str, ...], tuple[tuple[float, float, float, float], ...], tuple[float, ...]] | None = None


class SectorModel(Protocol):
    """A scorer's model side; both methods block and run in a worker thread."""

    #: Written into ``Scores.model``.
    name: str

    def prepare(self, text: str) -> None:
        """Encode the instruction ``text`` (called once per new instruction)."""

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        """Score each HxWx3 RGB band against the prepared instruction."""


@dataclass
class ScorerStats:
    scored: int = 0
    published: int = 0
    rejected: int = 0
    stale_results: int = 0
    compute_ms: list[float] = field(default_factory=list)


async def run_scorer(
    bus: Bus,
    model: SectorModel,
    *,
    scores_key: str,
    n_split: int,
    max_rate_hz: float,
    detections_key: str | None = None,
    log: logging.Logger,
    stats: ScorerStats | None = None,
) -> None:
    """Score the newest frame(s) at up to ``max_rate_hz`` until cancelled.

    ``scores_key`` and ``detections_key`` are key names without namespace
    (``scores/clip``); each result goes under its frame's robot namespace.
    """
    stats = stats if stats is not None else ScorerStats()
    keys = bus.keys
    frames = bus.subscribe_latest(keys.frames_equirect, Frame.decode)
    instructions = CurrentInstruction(bus)
    yaws = tuple(sector_yaws(n_split).tolist())
    warn = RateLimitedLog(log)
    min_period_ns = int(1e9 / max_rate_hz)
    prepared_text: str | None = None  # the instruction text whose embedding the model holds
    last_start = None

    while True:
        await frames.next()  # wait for something new; then take the newest of every robot
        now = bus.clock.monotonic_ns()
        if last_start is not None and now - last_start < min_period_ns:
            await bus.clock.sleep((min_period_ns - (now - last_start)) / 1e9)
        last_start = bus.clock.monotonic_ns()
        batch = frames.take_unseen()
        work: list[tuple[Received[Frame], str, Instruction]] = []
        for got in batch:
            ns = keys.namespace_of(got.key, FRAMES_EQUIRECT)
            ins = _instruction_for(instructions, keys, ns)
            if ins is not None and not ins.is_stop:
                work.append((got, ns, ins))
        if not work:
            continue
        # One model serves one instruction at a time; with several robots on
        # different instructions, the newest instruction's robots go first.
        target = max((ins for _, _, ins in work), key=lambda i: (i.stamp_ns, i.id))
        work = [w for w in work if w[2].text == target.text]
        if prepared_text != target.text:
            await asyncio.to_thread(model.prepare, target.text)
            prepared_text = target.text
        t0 = time.perf_counter()
        try:
            images = await asyncio.to_thread(lambda: [g.msg.image() for g, _, _ in work])
        except MessageError as exc:
            warn.warning("decode", "frame does not decode, skipped", reason=str(exc))
            continue
        results = await asyncio.to_thread(model.score, images)
        compute_ms = (time.perf_counter() - t0) * 1e3
        stats.scored += len(work)
        stats.compute_ms.append(compute_ms)
        for (got, ns, ins), result in zip(work, results):
            current = _instruction_for(instructions, keys, ns)
            if current is None or current.id != ins.id:
                stats.stale_results += 1  # the instruction changed while we computed
                continue
            msg = _scores_message(model.name, got.msg, ins, yaws, result, compute_ms, bus.clock.time_ns(), warn, stats)
            if msg is None:
                continue
            out = Keys(ns)
            bus.put(out.key(scores_key), msg)
            stats.published += 1
            if detections_key and result.detections is not None:
                labels, boxes, confidences = result.detections
                try:
                    det = Detections(got.msg.seq, msg.stamp_ns, labels, boxes, confidences)
                except MessageError as exc:
                    warn.warning("detections", "invalid detections not published", reason=str(exc))
                else:
                    bus.put(out.key(detections_key), det)


def _instruction_for(instructions: CurrentInstruction, keys: Keys, ns: str) -> Instruction | None:
    """The current instruction of the robot in namespace ``ns``."""
    if keys.namespace == "*":
        return instructions.current(Keys(ns).key(CMD_INSTRUCTION))
    return instructions.current()


def _scores_message(
    model_name: str,
    frame: Frame,
    ins: Instruction,
    yaws: tuple[float, ...],
    result: SectorResult,
    compute_ms: float,
    stamp_ns: int,
    warn: RateLimitedLog,
    stats: ScorerStats,
) -> Scores | None:
    s = np.asarray(result.similarity, dtype=np.float64)
    if s.shape != (len(yaws),):
        stats.rejected += 1
        warn.warning("shape", "model returned the wrong number of sectors, not published", got=s.shape, expected=len(yaws))
        return None
    try:
        a = normalize(s)
        return Scores(
            model=model_name,
            frame_seq=frame.seq,
            frame_stamp_ns=frame.stamp_ns,
            stamp_ns=stamp_ns,
            instruction_id=ins.id,
            sector_yaw_rad=yaws,
            similarity=tuple(np.clip(s, -1.0, 1.0).tolist()),
            normalized=tuple(a.tolist()),
            sentences=result.sentences,
            compute_ms=compute_ms,
        )
    except (ValueError, MessageError) as exc:
        stats.rejected += 1
        warn.warning("invalid", "model output rejected, not published", reason=str(exc))
        return None
