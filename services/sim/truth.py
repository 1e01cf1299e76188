"""The simulator's ground truth on the bus, and how the perception stand-ins find it.

The simulator publishes, with every ``frames/equirect`` frame, a
:class:`common.messages.SimTruth` on ``sim/truth`` stamped with that frame's
``seq`` and ``stamp_ns`` (:func:`to_message`): the robot's pose and what the
frame shows. The stand-ins (``--clip-backend oracle``, ``--detector oracle``)
turn it back into a :class:`~services.sim.render.BandTruth` (:func:`from_message`)
and need it for exactly the frame they score. Two sources, one protocol
(:class:`TruthSource`, ``truth_for(band) -> BandTruth | None``):

* :class:`BusTruth`, in the services: a :class:`TruthBook` of the most recent
  truths filled from ``sim/truth`` (every robot's under ``--namespace '*'``),
  looked up by the scored frame's key, seq and stamp, which the scorer loop
  gives every model call (:func:`common.scorer.frame_of`). Truth is
  published before its frame, but on another key; a lookup waits briefly
  for it rather than miss it.
* :class:`LocalTruth`, in the fast in-process evaluation: the runner renders
  the band and hands its truth over directly (:meth:`LocalTruth.attach`).

Nothing here imports a model.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any, Protocol

import numpy as np

from common.keys import FRAMES_EQUIRECT, SIM_TRUTH, Keys
from common.log import RateLimitedLog
from common.messages import MessageError, SimTruth
from services.sim.render import BandTruth, VisibleObject, circular_runs

log = logging.getLogger("sim.truth")

#: Truths kept per book: a few seconds of frames at 10 Hz for a few robots.
BOOK_CAPACITY = 256
#: How long a lookup waits for a frame's truth to arrive (s).
LOOKUP_WAIT_S = 0.5


class TruthSource(Protocol):
    """Where a stand-in gets the ground truth of the band it is scoring."""

    def truth_for(self, band: np.ndarray) -> BandTruth | None:
        """The truth of ``band`` (the very array the model was handed), or None when there is none."""


# -- the message ---------------------------------------------------------------------------


def to_message(
    truth: BandTruth,
    *,
    frame_seq: int,
    frame_stamp_ns: int,
    time_s: float,
    speeds: tuple[float, float] = (0.0, 0.0),
    path_m: float = 0.0,
    collision: str | None = None,
) -> SimTruth:
    """A frame's :class:`BandTruth` and the robot's state as the ``sim/truth`` message."""
    regions = sorted({r for r in truth.regions if r})
    index = {name: i for i, name in enumerate(regions)}
    region_runs = []
    for name in regions:
        mask = np.fromiter((r == name for r in truth.regions), dtype=bool, count=len(truth.regions))
        region_runs += [(index[name], a, b) for a, b in circular_runs(mask)]
    x, y, yaw = truth.pose
    return SimTruth(
        frame_seq=frame_seq,
        frame_stamp_ns=frame_stamp_ns,
        time_s=max(0.0, float(time_s)),
        x_m=float(x),
        y_m=float(y),
        yaw_rad=float(yaw),
        linear_mps=float(speeds[0]),
        angular_radps=float(speeds[1]),
        path_m=float(path_m),
        collided=collision is not None,
        collision=(collision or "")[:256],
        width=truth.width,
        height=truth.height,
        labels=tuple(o.label for o in truth.objects),
        object_ids=tuple(o.index for o in truth.objects),
        scene_labels=tuple(o.scene_label for o in truth.objects),
        boxes_xyxy=tuple(o.box(truth.width) for o in truth.objects),
        pixels=tuple(float(o.pixels) for o in truth.objects),
        distances_m=tuple(float(o.distance_m) for o in truth.objects),
        object_spans=tuple((i, a, b) for i, o in enumerate(truth.objects) for a, b in o.spans),
        regions=tuple(regions),
        region_runs=tuple(region_runs),
        robot_region=truth.robot_region,
    )


def from_message(msg: SimTruth) -> BandTruth:
    """The :class:`BandTruth` a ``sim/truth`` message describes.

    Each object keeps its scene index; its rows come from its box.
    """
    spans: list[list[tuple[int, int]]] = [[] for _ in msg.labels]
    for i, a, b in msg.object_spans:
        spans[i].append((a, b))
    objects = tuple(
        VisibleObject(
            index=msg.object_ids[i],
            label=label,
            scene_label=msg.scene_labels[i],
            spans=tuple(spans[i]),
            rows=(int(msg.boxes_xyxy[i][1]), int(msg.boxes_xyxy[i][3])),
            distance_m=msg.distances_m[i],
            pixels=int(msg.pixels[i]),
        )
        for i, label in enumerate(msg.labels)
    )
    regions = [""] * msg.width
    for k, a, b in msg.region_runs:
        for u in range(a, b):
            regions[u % msg.width] = msg.regions[k]
    return BandTruth(
        pose=(msg.x_m, msg.y_m, msg.yaw_rad),
        width=msg.width,
        height=msg.height,
        objects=objects,
        regions=tuple(regions),
        robot_region=msg.robot_region,
    )


# -- sources ---------------------------------------------------------------------------------


class TruthBook:
    """The most recent truths by (namespace, frame seq, frame stamp); thread-safe, bounded."""

    def __init__(self, capacity: int = BOOK_CAPACITY) -> None:
        self.capacity = capacity
        self._items: collections.OrderedDict[tuple[str, int, int], SimTruth] = collections.OrderedDict()
        self._changed = threading.Condition()
        #: Truths added, and lookups that found nothing in time.
        self.added = 0
        self.missed = 0

    def add(self, namespace: str, msg: SimTruth) -> None:
        with self._changed:
            self._items[(namespace, msg.frame_seq, msg.frame_stamp_ns)] = msg
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
            self.added += 1
            self._changed.notify_all()

    def get(self, namespace: str, seq: int, stamp_ns: int, wait_s: float = 0.0) -> SimTruth | None:
        """The truth of that frame, waiting up to ``wait_s`` for it to arrive."""
        key = (namespace, seq, stamp_ns)
        with self._changed:
            found = (
                self._changed.wait_for(lambda: key in self._items, timeout=wait_s) if wait_s > 0 else key in self._items
            )
            if not found:
                self.missed += 1
                return None
            return self._items[key]


class BusTruth:
    """Ground truth from ``sim/truth`` for the frames the scorer loop is scoring (see the module docstring)."""

    def __init__(self, bus: Any, wait_s: float = LOOKUP_WAIT_S) -> None:
        self.keys: Keys = bus.keys
        self.book = TruthBook()
        self.wait_s = wait_s
        self._warn = RateLimitedLog(log)
        self.rejected = 0
        self._untap = bus.tap(bus.keys.key(SIM_TRUTH), self._on_payload)

    def _on_payload(self, key: str, payload: bytes) -> None:  # on zenoh's threads
        try:
            msg = SimTruth.decode(payload)
            ns = self.keys.namespace_of(key, SIM_TRUTH)
        except (MessageError, ValueError) as exc:
            self.rejected += 1
            self._warn.warning("truth", "dropped invalid ground truth", key=key, reason=str(exc)[:300])
            return
        self.book.add(ns, msg)

    def truth_for(self, band: np.ndarray) -> BandTruth | None:
        from common.scorer import frame_of

        got = frame_of(band)
        if got is None:
            return None
        try:
            ns = self.keys.namespace_of(got.key, FRAMES_EQUIRECT)
        except ValueError:
            return None
        msg = self.book.get(ns, got.msg.seq, got.msg.stamp_ns, self.wait_s)
        return None if msg is None else from_message(msg)

    def close(self) -> None:
        self._untap()


class LocalTruth:
    """Truth handed over by an in-process runner: :meth:`attach` a band's truth before scoring it."""

    def __init__(self) -> None:
        self._held: list[tuple[np.ndarray, BandTruth]] = []

    def attach(self, band: np.ndarray, truth: BandTruth) -> None:
        """Make ``truth`` the answer for ``band`` (only the most recent few are kept)."""
        self._held = [(band, truth)] + self._held[:7]

    def truth_for(self, band: np.ndarray) -> BandTruth | None:
        for b, t in self._held:
            if b is band:
                return t
        return None
