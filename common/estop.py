"""The latched e-stop state, as the base, fusion and the launcher hold it: no clock can defeat it.

``cmd/estop`` is latched, and its rule is the receiver's, not the sender's
clock's (docs/design.md, "Safety rules"):

* **Engaging is honoured at once, whatever its stamp** (0, an hour ahead,
  2^63 − 1): it replaces whatever is held.
* **A release counts only when it arrives after the engage it releases**
  (this holder's own ordering: arrival order) **and its stamp is within**
  :data:`MAX_SKEW_NS` **of this holder's clock**. A release stamped far ahead
  or behind (a careless peer, a replay, a broken clock) is refused, counted
  and logged, and the e-stop stays engaged; the operator's next release,
  stamped by a sane clock, works.

So a stamp can neither keep an engage from stopping the robot (the old
"newest stamp wins" let a release stamped in the future outrank every later
engage, and 2^63 − 1 disabled the e-stop for good) nor free it. Every holder
answers queries on the key with the message that set its state, so a
process that (re)starts while the e-stop is engaged learns it at once; when
holders disagree, an engaged answer wins (a starting process errs on the
safe side). Who may publish on the key at all is the router's access-control
list's business (only the operator: docs/deploy.md).

The base also keeps its latch in a file (:class:`EStopFile`): a restart of
the whole robot (router, fusion and the base at once, so that no holder is
left to answer) would otherwise forget an engaged e-stop. It starts engaged
when the file says engaged or cannot be read, and motion after that needs
the operator's release.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path

from common.bus import Bus, LatestSubscription
from common.cliparse import output_problem
from common.log import RateLimitedLog
from common.messages import MAX_LABEL_CHARS, EStop

log = logging.getLogger("reflexnav.estop")

#: A release stamped further than this from the holder's clock is refused (the skew a sane, NTP-kept clock stays within).
MAX_SKEW_NS = 5_000_000_000


class LatchedEStop:
    """Subscribe to, fetch and serve the latched e-stop state on ``bus``."""

    def __init__(self, bus: Bus, *, serve: bool = True, max_skew_ns: int = MAX_SKEW_NS, fetch_timeout_s: float = 1.0) -> None:
        self._clock = bus.clock
        self._max_skew_ns = max_skew_ns
        self._warn = RateLimitedLog(log)
        self._lock = threading.Lock()
        #: Releases refused for a stamp outside the skew bound.
        self.refused = 0
        self.sub: LatestSubscription[EStop] = bus.subscribe_latest(bus.keys.cmd_estop, EStop.decode, newer=self._accept)
        if serve:
            bus.serve_latest(bus.keys.cmd_estop, self.sub)
        bus.spawn(self._fetch(bus, fetch_timeout_s))

    async def _fetch(self, bus: Bus, timeout_s: float) -> None:
        """What the live holders hold, errring on the safe side.

        Their answers may predate a message that reached this holder since it
        started, so an answered release never replaces anything held, and an
        engaged answer wins over any answered release.
        """
        answers = []
        for key, payload in await bus.query_raw(bus.keys.cmd_estop, timeout_s):
            try:
                answers.append((key, payload, EStop.decode(payload)))
            except Exception as exc:  # counted and logged like a bad sample
                bus._reject(key, exc)
        held = self.sub.latest() is not None
        for key, payload, state in sorted(answers, key=lambda a: a[2].engaged):  # releases first
            if state.engaged or not held:
                self.sub.offer(key, payload)
                held = True

    def _accept(self, held: EStop | None, new: EStop) -> bool:
        """Whether ``new`` (arriving now, after ``held``, or first) replaces the held state; runs on zenoh's threads."""
        skew_ns = new.stamp_ns - self._clock.time_ns()
        if new.engaged:
            if abs(skew_ns) > self._max_skew_ns:
                self._warn.warning("engage-skew", "e-stop engaged by a message stamped far from this clock: honoured",
                                   skew_s=round(skew_ns / 1e9, 1))  # fmt: skip
            return True
        if abs(skew_ns) > self._max_skew_ns:
            with self._lock:
                self.refused += 1
                refused = self.refused
            self._warn.warning(
                "release-skew", "e-stop release refused: its stamp is too far from this clock",
                skew_s=round(skew_ns / 1e9, 1), max_skew_s=self._max_skew_ns / 1e9, refused=refused, reason=repr(new.reason),
            )  # fmt: skip
            return False
        return True  # it arrived after whatever is held: by this holder's ordering it is newer

    @property
    def state(self) -> EStop | None:
        got = self.sub.latest()
        return got.msg if got is not None else None

    @property
    def engaged(self) -> bool:
        state = self.state
        return state is not None and state.engaged


#: The e-stop state file's format version.
STATE_VERSION = 1


def default_state_path(namespace: str = "", env: dict[str, str] | None = None) -> Path:
    """Where the base keeps its latch unless told (``--estop-state``): ``$XDG_STATE_HOME/reflexnav/estop.json``
    (``~/.local/state`` when unset), one file per robot namespace (``estop-fetch1.json``)."""
    env = os.environ if env is None else env  # type: ignore[assignment]
    root = Path(env.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
    name = f"estop-{namespace.replace('/', '_')}.json" if namespace else "estop.json"
    return root / "reflexnav" / name


class EStopStateError(RuntimeError):
    """The state file's place cannot be written: the latch could not survive a restart."""


class EStopFile:
    """The base's latch on disk: written on every change, read once at start.

    The file is replaced atomically (a temporary file beside it, fsync,
    rename), so a crash leaves the old state or the new one, never half of
    one. :meth:`restore` gives the state to start in: engaged when the file
    says so *or cannot be read* (garbled, unreadable), nothing when there is
    no file yet (a first start; the state is written then, so a missing file
    later means another place or a wiped disk, which the log says).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path).expanduser()

    def check_writable(self) -> None:
        """Create the folder and check that the file can be written there; EStopStateError says why not."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise EStopStateError(f"{self.path}: cannot write there ({exc.strerror or exc})") from None
        problem = output_problem(self.path)
        if problem:
            raise EStopStateError(f"{self.path}: {problem}")

    def restore(self, now_ns: int) -> tuple[EStop | None, str]:
        """The state to start in (None: no file, released) and one line saying why."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None, f"no e-stop state at {self.path}: a first start, released"
        except OSError as exc:
            return self._engaged(now_ns, f"unreadable ({exc.strerror or exc})"), f"e-stop state {self.path} unreadable: engaged"
        try:
            doc = json.loads(raw)
            if not (isinstance(doc, dict) and doc.get("v") == STATE_VERSION and isinstance(doc.get("engaged"), bool)):
                raise ValueError("not an e-stop state")
            reason = str(doc.get("reason", ""))
        except ValueError as exc:
            return self._engaged(now_ns, f"garbled ({exc})"), f"e-stop state {self.path} garbled: engaged"
        if not doc["engaged"]:
            return None, f"e-stop state {self.path}: released"
        return self._engaged(now_ns, reason), f"e-stop state {self.path}: engaged before the restart, still engaged"

    @staticmethod
    def _engaged(now_ns: int, why: str) -> EStop:
        return EStop(now_ns, True, f"restored: {why}"[:MAX_LABEL_CHARS])

    def save(self, state: EStop) -> None:
        """Write ``state`` (raises OSError: the caller logs it; the latch in memory is unchanged)."""
        doc = {"v": STATE_VERSION, "engaged": state.engaged, "stamp_ns": state.stamp_ns, "reason": state.reason}
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        try:  # the rename itself, durable
            fd = os.open(self.path.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
