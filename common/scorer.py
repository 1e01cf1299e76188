"""The loop both scorers share: newest frame, current instruction, own rate.

A scorer takes the newest ``frames/equirect`` as soon as it is free, at most
``max_rate_hz`` times a second, and never queues: frames that arrived while
it was busy are skipped. With the namespace ``*`` it serves every robot: the
newest frame of each robot goes into one batch, and each answer is published
under that robot's namespace.

The model work is a :class:`SectorModel`; this loop owns everything else:

* the instruction: ``prepare`` is called (in a worker thread) whenever the
  text to score changes, so a model encodes each instruction once and may
  cache it; an empty instruction means stop (no scores published for it); a
  result computed for an instruction that changed meanwhile is dropped;
* robots on different instructions (namespace ``*``): one ``score`` call per
  instruction text per round, newest instruction first, so none starves;
* validation: a frame that does not decode, is narrower than ``n_split``
  columns, or that the model declines (:meth:`SectorResult.skip`, e.g. a
  band too small to detect in) is skipped alone, counted and logged as
  skipped; a result with NaN/inf similarities, the wrong
  number of sectors, or a model call that raises, is logged (rate-limited)
  and not published, and the loop goes on;
* normalisation (:func:`common.sectors.normalize`, with the result's
  evidence mask when it has one: sectors without evidence sit at 0.1);
* publishing ``Scores`` (s_i, a_i, sector yaws, frame seq/stamp,
  instruction id, compute time), plus ``Detections`` when the model has them.
"""

from __future__ import annotations

import asyncio
import contextvars
import hashlib
import logging
import time
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from common.bus import Bus, Received
from common.clock import RateCap
from common.instruction import CurrentInstruction
from common.keys import CMD_INSTRUCTION, FRAMES_EQUIRECT, Keys
from common.log import RateLimitedLog
from common.messages import Detections, Frame, Instruction, MessageError, Scores
from common.sectors import normalize, sector_yaws
from common.service import declare_ready, instance_id


#: Exit status of a scorer whose model cannot be loaded (no weights offline, a missing file).
EXIT_NO_MODEL = 2
#: How often a scorer replica asks who else is alive, besides watching the liveliness tokens (s).
RESYNC_S = 2.0


class ModelUnavailable(RuntimeError):
    """A scorer's model (or the library it needs) cannot be loaded; the message says how to provide it."""


@dataclass(frozen=True)
class SectorResult:
    """What a model returns for one frame: s_i per sector, and optional extras."""

    similarity: np.ndarray
    #: Detic: the label sentence of each sector.
    sentences: tuple[str, ...] = ()
    #: Detic: (labels, boxes_xyxy, scores) on the whole band.
    detections: tuple[tuple[str, ...], tuple[tuple[float, float, float, float], ...], tuple[float, ...]] | None = None
    #: Which sectors have evidence (Detic: detections); None = all. See common.sectors.normalize.
    evidence: np.ndarray | None = None
    #: Why the model did not score this frame ("" = it did); the loop counts and logs it as skipped.
    skipped: str = ""

    @classmethod
    def skip(cls, reason: str) -> SectorResult:
        """The model declines this frame (an unusable band): skipped, not an error."""
        return cls(np.zeros(0), skipped=reason)


class SectorModel(Protocol):
    """A scorer's model side; both methods block and run in a worker thread."""

    #: Written into ``Scores.model``.
    name: str

    def prepare(self, text: str) -> None:
        """Encode the instruction ``text``; called whenever the text to score changes (cache per text)."""

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        """Score each HxWx3 RGB band against the prepared instruction."""


@dataclass
class ScorerStats:
    """Counters of one :func:`run_scorer` loop (frames, not batches)."""

    scored: int = 0
    published: int = 0
    rejected: int = 0
    stale_results: int = 0
    #: Frames skipped: undecodable, narrower than n_split columns, or declined by the model.
    skipped_frames: int = 0
    #: Frames whose model call (prepare or score) raised; the loop logs it and goes on.
    failed: int = 0
    compute_ms: list[float] = field(default_factory=list)


Work = tuple[Received[Frame], str, Instruction]

#: The frames of the model call in progress, as ``(band, received frame)`` pairs: the loop sets it around
#: every ``prepare``/``score`` call (asyncio.to_thread carries it into the worker thread), so a model, or a
#: part of one such as a detector, that needs more than pixels (the simulator's stand-ins look the frame's
#: ground truth up by its key and seq) finds the frame a band came from with :func:`frame_of`.
SCORING_FRAMES: contextvars.ContextVar[tuple[tuple[np.ndarray, Received[Frame]], ...]] = contextvars.ContextVar(
    "scoring_frames", default=()
)


def frame_of(band: np.ndarray) -> Received[Frame] | None:
    """The frame ``band`` (the very array handed to the model) was decoded from, in the current model call."""
    for image, got in SCORING_FRAMES.get():
        if image is band:
            return got
    return None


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
    service: str | None = None,
) -> None:
    """Score the newest frame(s) at up to ``max_rate_hz`` until cancelled.

    ``scores_key`` and ``detections_key`` are key names without namespace
    (``scores/clip``); each result goes under its frame's robot namespace.
    Frames of robots that share an instruction text are scored in one
    ``model.score`` call; robots on different instructions are scored in
    turn within the same round (newest instruction first), so none starves.
    A model call that raises is logged (rate-limited) and counted in
    ``stats.failed``; the loop goes on with the next frame.

    With ``service`` (the scorer's name, ``clip``/``detic``), replicas of it
    split the robots between them (see :class:`ReplicaShare`), and the
    service is declared ready here: its model is loaded, it scores.
    """
    loop = _Scorer(bus, model, scores_key, detections_key, n_split, log, stats if stats is not None else ScorerStats())
    share = ReplicaShare(bus, service, log) if service else None
    if service:
        declare_ready(bus, service)
    frames = bus.subscribe_latest(bus.keys.frames_equirect, Frame.decode)
    cap = RateCap(max_rate_hz, bus.clock)
    def ours(batch: dict[str, Received[Frame]]) -> dict[str, Received[Frame]]:
        if share is None:
            return batch
        return {k: got for k, got in batch.items() if share.mine(bus.keys.namespace_of(k, FRAMES_EQUIRECT))}

    while True:
        first = await frames.next()  # wait for something new (this marks it seen) ...
        pending = ours({first.key: first, **{got.key: got for got in frames.take_unseen()}})
        if not pending:
            continue  # only another replica's robots
        await cap.wait()
        # ... then, once the rate cap allows, the newest frame of every robot of ours (a newer one that
        # came during the wait replaces the one that woke us)
        pending.update(ours({got.key: got for got in frames.take_unseen()}))
        await loop.score_round(list(pending.values()))


class ReplicaShare:
    """Which robots this replica of a scorer serves: rendezvous hashing over the live replicas.

    Every replica of a service declares its liveliness token
    (``health/<service>/<host>-<pid>``, common.service); each one watches the
    tokens of its service and takes a robot namespace when its own token has
    the highest ``blake2b(namespace, token)`` among the live ones. So N
    replicas split the robots without talking to each other and without
    double work, one robot goes to one replica (the others stand by), and
    when a replica's session ends (a crash, a kill, a partition past zenoh's
    lease) its token vanishes and its robots move to the others at the next
    frame, while the other robots stay where they are. The token set is
    also checked against a liveliness query every :data:`RESYNC_S` (zenoh's
    router can miss a token declared as a watcher's history is answered).
    """

    def __init__(self, bus: Bus, service: str, log: logging.Logger) -> None:
        self.me = bus.keys.health(service, instance_id())
        self.tokens = bus.watch_tokens(bus.keys.replicas(service), resync_s=RESYNC_S)
        self._log = log
        self._seen_version = -1
        self._owner: dict[str, bool] = {}

    @staticmethod
    def _rank(namespace: str, token: str) -> bytes:
        return hashlib.blake2b(f"{namespace}\x00{token}".encode(), digest_size=8).digest()

    def owner(self, namespace: str) -> str:
        """The replica (its token key) that serves ``namespace`` now."""
        members = self.tokens.members | {self.me}  # ours counts even before its own declaration is seen
        return max(members, key=lambda token: self._rank(namespace, token))

    def mine(self, namespace: str) -> bool:
        if self.tokens.version != self._seen_version:
            self._seen_version = self.tokens.version
            self._owner.clear()
            self._log.info("replicas changed", extra={"fields": {"replicas": len(self.tokens.members | {self.me})}})
        mine = self._owner.get(namespace)
        if mine is None:
            mine = self._owner[namespace] = self.owner(namespace) == self.me
            self._log.info(
                "robot assigned", extra={"fields": {"robot": namespace or "-", "to": "this replica" if mine else "another replica"}}
            )
        return mine


class _Scorer:
    """The state of one :func:`run_scorer` loop and the work of one round."""

    def __init__(
        self,
        bus: Bus,
        model: SectorModel,
        scores_key: str,
        detections_key: str | None,
        n_split: int,
        log: logging.Logger,
        stats: ScorerStats,
    ) -> None:
        self.bus = bus
        self.model = model
        self.scores_key = scores_key
        self.detections_key = detections_key
        self.n_split = n_split
        self.stats = stats
        self.yaws = tuple(sector_yaws(n_split).tolist())
        self.instructions = CurrentInstruction(bus, serve=False)  # a scorer asks, never answers (authority)
        bus.reports["instruction"] = self.instructions.held_ids  # ... and says which id it scores for, in its stats
        self.warn = RateLimitedLog(log)
        #: The instruction text whose embedding the model holds.
        self.prepared: str | None = None

    async def score_round(self, batch: list[Received[Frame]]) -> None:
        groups: dict[str, list[Work]] = {}
        for got in batch:
            ns = self.bus.keys.namespace_of(got.key, FRAMES_EQUIRECT)
            ins = self.instruction(ns)
            if ins is not None and not ins.is_stop:
                groups.setdefault(ins.text, []).append((got, ns, ins))
        # One model call serves one instruction; the newest instruction's robots go first.
        order = sorted(groups.values(), key=lambda ws: max((i.stamp_ns, i.id) for _, _, i in ws), reverse=True)
        for work in order:
            await self.score_group(work)

    def instruction(self, ns: str) -> Instruction | None:
        """The current instruction of the robot in namespace ``ns``."""
        if self.bus.keys.namespace == "*":
            return self.instructions.current(Keys(ns).key(CMD_INSTRUCTION))
        return self.instructions.current()

    async def score_group(self, work: list[Work]) -> None:
        """Score the frames of robots sharing one instruction text, and publish what is valid."""
        stats, warn = self.stats, self.warn
        text = work[0][2].text
        t0 = time.perf_counter()
        work, images = await asyncio.to_thread(_decode, work, self.n_split, warn, stats)
        if not work:
            return
        frames = SCORING_FRAMES.set(tuple((image, got) for image, (got, _, _) in zip(images, work)))
        try:
            if self.prepared != text:
                self.prepared = None  # a failed prepare must not leave a wrong embedding marked current
                await asyncio.to_thread(self.model.prepare, text)
                self.prepared = text
            results = await asyncio.to_thread(self.model.score, images)
        except Exception as exc:  # a model failure must not end the service; the next frame tries again
            stats.failed += len(work)
            warn.warning("model", "model call failed, frames not scored", error=f"{type(exc).__name__}: {exc}"[:300])
            return
        finally:
            SCORING_FRAMES.reset(frames)
        compute_ms = (time.perf_counter() - t0) * 1e3
        stats.scored += len(work)
        stats.compute_ms.append(compute_ms)
        if len(results) != len(work):
            stats.rejected += len(work)
            warn.warning("count", "model returned a result count unlike the frame count", got=len(results), expected=len(work))
            return
        for (got, ns, ins), result in zip(work, results):
            if result.skipped:
                stats.skipped_frames += 1
                warn.warning("declined", "frame skipped by the model", key=got.key, seq=got.msg.seq, reason=result.skipped)
                continue
            current = self.instruction(ns)
            if current is None or current.id != ins.id:
                stats.stale_results += 1  # the instruction changed while we computed
                continue
            msg = _scores_message(
                self.model.name, got.msg, ins, self.yaws, result, compute_ms, self.bus.clock.time_ns(), warn, stats
            )
            if msg is None:
                continue
            out = Keys(ns)
            self.bus.put(out.key(self.scores_key), msg)
            stats.published += 1
            if self.detections_key and result.detections is not None:
                labels, boxes, confidences = result.detections
                try:
                    det = Detections(got.msg.seq, msg.stamp_ns, labels, boxes, confidences)
                except MessageError as exc:
                    warn.warning("detections", "invalid detections not published", reason=str(exc))
                else:
                    self.bus.put(out.key(self.detections_key), det)


def _decode(work: list[Work], n_split: int, warn: RateLimitedLog, stats: ScorerStats) -> tuple[list[Work], list[np.ndarray]]:
    """Decode each frame (in a worker thread); a frame that cannot be scored is skipped alone."""
    kept, images = [], []
    for item in work:
        frame = item[0].msg
        try:
            image = frame.image()
        except MessageError as exc:
            stats.skipped_frames += 1
            warn.warning("decode", "frame does not decode, skipped", key=item[0].key, seq=frame.seq, reason=str(exc))
            continue
        if image.shape[1] < n_split:
            stats.skipped_frames += 1
            warn.warning("narrow", "frame narrower than n_split columns, skipped", key=item[0].key, width=image.shape[1], n_split=n_split)
            continue
        kept.append(item)
        images.append(image)
    return kept, images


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
        a = normalize(s, result.evidence)
        if result.evidence is not None:
            s = np.where(result.evidence, s, 0.0)  # no evidence, no similarity: published as 0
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
