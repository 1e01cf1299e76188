"""The async bus adapter: one interface over Zenoh and over an in-memory fake.

Zenoh calls back on its own threads; this adapter decodes there (validation
is off the event loop) and hands results to the loop through a thread-safe
slot plus ``loop.call_soon_threadsafe``. Two kinds of subscription, chosen
explicitly:

* :class:`LatestSubscription` (frames, scores, scans, instruction, e-stop):
  one slot per concrete key holding the newest message. A slow consumer skips
  what it missed and never lags; memory stays bounded whatever the rate.
* :class:`QueuedSubscription` (commands): a small FIFO of ``depth``; on
  overflow the oldest is dropped and counted.

A payload that fails to decode is counted per key (:attr:`Bus.dropped`),
logged rate-limited with the key and the reason, and dropped: no subscriber
callback ever raises.

Late joiners: :meth:`Bus.serve_latest` answers queries on a key with what a
latest-only subscription holds, and ``subscribe_latest(..., fetch_current=True)``
queries that on start, so the current instruction (or e-stop) reaches a
process that started after it was published.

:class:`ZenohBus` is the real thing; :class:`MemoryBus` instances sharing one
:class:`MemoryNetwork` behave the same inside one process, for tests.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import Enum
from typing import Any, AsyncIterator, Awaitable, Callable, Generic, Iterable, TypeVar

from common.clock import Backoff, Clock, SystemClock
from common.keys import Keys, is_concrete, key_matches
from common.log import RateLimitedLog
from common.messages import Message, MessageError
from common.zconfig import unreachable_hint, zenoh_reason

log = logging.getLogger("reflexnav.bus")

T = TypeVar("T")
Decoder = Callable[[bytes], T]
#: Decides whether ``new`` replaces ``old`` (None: nothing held yet) in a latest-only slot.
Newer = Callable[[Any, Any], bool]


class BusUnavailable(ConnectionError):
    """The bus could not be reached (no router at the configured endpoints)."""


class Traffic(Enum):
    """How a publisher's messages travel."""

    #: Frames, scores, scans: dropped under congestion, default priority.
    DATA = "data"
    #: Velocity, e-stop, instructions: highest priority, sent without batching.
    CONTROL = "control"


@dataclass(frozen=True)
class Received(Generic[T]):
    """A decoded message with the concrete key it came on and when it arrived."""

    key: str
    msg: T
    received_ns: int


def _payload_bytes(msg: Message | bytes | bytearray) -> bytes | bytearray:
    """What zenoh puts: a message's encoding, or bytes/bytearray as they are (a FrameBuffer's payload: no copy)."""
    if isinstance(msg, Message):
        return msg.encode()
    if isinstance(msg, (bytes, bytearray)):
        return msg
    if isinstance(msg, memoryview):
        return bytes(msg)
    raise TypeError(f"publish a Message or bytes, not {type(msg).__name__}")


class _Subscription(Generic[T]):
    """Shared machinery: decode on the producer's thread, wake the loop once."""

    def __init__(self, bus: Bus, key: str, decoder: Decoder[T], concrete_only: bool = True) -> None:
        self._bus = bus
        self.key = key
        self._decoder = decoder
        self._concrete_only = concrete_only
        self._loop = bus.loop
        self._lock = threading.Lock()
        self._event = asyncio.Event()
        self._wake_pending = False
        self._closed = False
        self._undeclare: Callable[[], None] | None = None
        #: Messages accepted (decoded and valid).
        self.received = 0

    # -- producer side (any thread) -------------------------------------------------
    def _on_payload(self, key: str, payload: bytes) -> None:
        if self._concrete_only and not is_concrete(key):
            # zenoh delivers a put on `**/cmd/estop` or `cmd/*` to a `cmd/estop` subscriber under that
            # expression: reflexnav's data only ever comes on concrete keys, so such a sample is refused.
            self._bus._reject(key, MessageError("a sample on a key expression with wildcards: only concrete keys carry data"))
            return
        try:
            msg = self._decoder(payload)
        except Exception as exc:  # a decoder must never take a callback down
            self._bus._reject(key, exc)
            return
        item = Received(key, msg, self._bus.clock.time_ns())
        with self._lock:
            if self._closed or not self._store(item):
                return
            self.received += 1
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            self._loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # loop already closed during shutdown
            pass

    def _store(self, item: Received[T]) -> bool:
        raise NotImplementedError

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._event.set()

    # -- consumer side (event loop) -------------------------------------------------
    def _pop(self) -> Received[T] | None:
        raise NotImplementedError

    async def next(self, timeout: float | None = None) -> Received[T]:
        """The next message; raises TimeoutError after ``timeout`` seconds."""
        async with asyncio.timeout(timeout):
            while True:
                with self._lock:
                    item = self._pop()
                if item is not None:
                    return item
                if self._closed:
                    raise EOFError(f"subscription to {self.key} is closed")
                self._event.clear()
                await self._event.wait()

    def __aiter__(self) -> AsyncIterator[Received[T]]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[Received[T]]:
        while True:
            try:
                yield await self.next()
            except EOFError:
                return

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._event.set()
        if self._undeclare is not None:
            self._undeclare()


class LatestSubscription(_Subscription[T]):
    """Keeps only the newest message per concrete key (a wildcard key has several).

    A concrete subscription has one slot, whatever key a sample names, so
    ``newer`` orders every sample of the logical key against the one held;
    ``newer`` is asked for the first sample too (with ``None`` held).
    """

    def __init__(
        self, bus: Bus, key: str, decoder: Decoder[T], newer: Newer | None = None, concrete_only: bool = True
    ) -> None:
        super().__init__(bus, key, decoder, concrete_only)
        self._newer = newer
        self._wildcard = not is_concrete(key)
        self._slots: dict[str, Received[T]] = {}
        self._unseen: dict[str, None] = {}  # insertion-ordered set
        #: Valid messages not taken because ``newer`` said the held one wins (an older instruction, say).
        self.ignored = 0

    def _store(self, item: Received[T]) -> bool:
        slot = item.key if self._wildcard else self.key
        old = self._slots.get(slot)
        if self._newer is not None and not self._newer(old.msg if old is not None else None, item.msg):
            self.ignored += 1
            return False
        self._slots[slot] = item
        self._unseen.pop(slot, None)
        self._unseen[slot] = None
        return True

    def _pop(self) -> Received[T] | None:
        if not self._unseen:
            return None
        key = next(reversed(self._unseen))  # most recently updated first
        del self._unseen[key]
        return self._slots[key]

    def latest(self, key: str | None = None) -> Received[T] | None:
        """The newest message (of ``key``, or of any key), seen or not."""
        with self._lock:
            if key is not None:
                return self._slots.get(key)
            if not self._slots:
                return None
            return max(self._slots.values(), key=lambda r: r.received_ns)

    def all_latest(self) -> list[Received[T]]:
        """The newest message of every key, seen or not."""
        with self._lock:
            return list(self._slots.values())

    def take_unseen(self) -> list[Received[T]]:
        """Every key's newest message not yet returned, marking them seen."""
        with self._lock:
            out = [self._slots[k] for k in self._unseen]
            self._unseen.clear()
        return out

    def offer(self, key: str, payload: bytes) -> None:
        """Feed a payload obtained another way (a query reply) through the same path."""
        self._on_payload(key, payload)


class QueuedSubscription(_Subscription[T]):
    """A FIFO of at most ``depth`` messages; the oldest is dropped on overflow."""

    def __init__(self, bus: Bus, key: str, decoder: Decoder[T], depth: int, concrete_only: bool = True) -> None:
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        super().__init__(bus, key, decoder, concrete_only)
        self._queue: collections.deque[Received[T]] = collections.deque()
        self._depth = depth
        #: Messages dropped because the consumer fell ``depth`` behind.
        self.overflowed = 0

    def _store(self, item: Received[T]) -> bool:
        if len(self._queue) >= self._depth:
            self._queue.popleft()
            self.overflowed += 1
        self._queue.append(item)
        return True

    def _pop(self) -> Received[T] | None:
        return self._queue.popleft() if self._queue else None


class Publisher:
    """Publishes on one key; ``put`` takes a Message (encoded here) or raw bytes.

    ``matched()`` says whether a subscriber of this key is known to this
    session (zenoh's matching status): a tool that must not lose its first
    messages waits on it (``wait_matched``) instead of sleeping.
    """

    def __init__(
        self, key: str, put: Callable[[bytes], None], undeclare: Callable[[], None], matched: Callable[[], bool] | None = None
    ) -> None:
        self.key = key
        self._put = put
        self._undeclare = undeclare
        self._matched = matched or (lambda: True)
        self.sent = 0

    def put(self, msg: Message | bytes) -> None:
        self._put(_payload_bytes(msg))
        self.sent += 1

    def matched(self) -> bool:
        """Whether a subscriber matching this key is known now."""
        return self._matched()

    async def wait_matched(self, timeout_s: float) -> bool:
        """Until a subscriber matches this key or ``timeout_s`` passes; returns whether one does."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not self.matched():
            if asyncio.get_running_loop().time() >= deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    def close(self) -> None:
        self._undeclare()


class TokenSet:
    """The live liveliness tokens matching a pattern, kept current by the bus (thread-safe).

    ``members`` is the set now; ``version`` grows at every change, so a loop
    can tell whether anything moved since it last looked.
    """

    def __init__(self, pattern: str) -> None:
        self.pattern = pattern
        self._lock = threading.Lock()
        self._members: set[str] = set()
        self.version = 0
        self._undeclare: Callable[[], None] | None = None
        #: Members the last resync's answer lacked: gone if the next answer lacks them too.
        self._missing: set[str] = set()

    @property
    def members(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._members)

    def _change(self, key: str, alive: bool) -> None:
        with self._lock:
            before = len(self._members)
            (self._members.add if alive else self._members.discard)(key)
            if len(self._members) != before:
                self.version += 1

    def resync(self, alive: Iterable[str], version: int) -> bool:
        """Bring the members in line with ``alive`` (a liveliness query's answer) if nothing changed since ``version``.

        The subscription alone can miss a token declared at the moment it was
        declared (zenoh's routers answer the history and forward the new
        declaration separately); a periodic query heals that. A token in the
        answer joins at once; a member the answer lacks leaves only when the
        next answer lacks it too, since a query that timed out on a loaded
        router answers with less than is alive (one such answer must not
        make a replica take a live one's robots); an empty answer, what a
        timed-out query gives, says nothing and changes nothing (the
        subscription still reports every loss it sees). A change seen by the
        subscription while the query was out wins: the answer is dropped and
        the next round asks again. Returns whether the members changed.
        """
        with self._lock:
            if self.version != version:
                self._missing = set()
                return False
            new = set(alive)
            if not new:
                return False
            missing = self._members - new
            gone = missing & self._missing
            self._missing = missing - gone
            members = (self._members | new) - gone
            if members == self._members:
                return False
            self._members = members
            self.version += 1
            return True

    def close(self) -> None:
        if self._undeclare is not None:
            self._undeclare()


class Bus(ABC):
    """What services use to talk; see the module docstring for the semantics."""

    def __init__(self, clock: Clock | None = None, keys: Keys | None = None) -> None:
        self.clock: Clock = clock or SystemClock()
        #: The key names under this bus's robot namespace.
        self.keys = keys or Keys()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closables: list[Any] = []
        self._reject_log = RateLimitedLog(log)
        self._dropped_lock = threading.Lock()
        #: Rejected payloads per concrete key.
        self.dropped: collections.Counter[str] = collections.Counter()
        #: What the process reports beside its counters in its ``stats/<service>/<id>`` answer (common.service):
        #: name -> a callable giving a msgpack-able value (a scorer: the instruction id it scores for).
        self.reports: dict[str, Callable[[], Any]] = {}

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise RuntimeError("bus is not open: use 'async with bus:'")
        return self._loop

    async def __aenter__(self) -> Bus:
        self._loop = asyncio.get_running_loop()
        await self._open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Undeclare everything in reverse order, then close the session."""
        while self._closables:
            item = self._closables.pop()
            with contextlib.suppress(Exception):
                item.close()
        await self._close()

    def _reject(self, key: str, exc: BaseException) -> None:
        with self._dropped_lock:
            self.dropped[key] += 1
            count = self.dropped[key]
        reason = str(exc) if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}"
        self._reject_log.warning(key, "dropped invalid payload", key=key, reason=repr(reason[:300]), dropped=count)

    # -- subscriptions ----------------------------------------------------------------
    def subscribe_latest(
        self,
        key: str,
        decoder: Decoder[T],
        *,
        newer: Newer | None = None,
        fetch_current: bool = False,
        fetch_timeout_s: float = 1.0,
        concrete_only: bool = True,
    ) -> LatestSubscription[T]:
        """Latest-only subscription; ``fetch_current`` also asks live holders (see serve_latest).

        A sample whose key has wildcards (a put on ``**/cmd/estop``) is refused unless ``concrete_only``
        is off, for keys that a foreign publisher names so (zenoh-bridge-ros1's literal ``*`` chunk).
        """
        sub = LatestSubscription(self, key, decoder, newer, concrete_only)
        sub._undeclare = self._declare_subscriber(key, sub._on_payload)
        self._closables.append(sub)
        if fetch_current:
            self.spawn(self.fetch_into(sub, fetch_timeout_s))
        return sub

    def subscribe_queued(
        self, key: str, decoder: Decoder[T], depth: int = 8, *, concrete_only: bool = True
    ) -> QueuedSubscription[T]:
        sub = QueuedSubscription(self, key, decoder, depth, concrete_only)
        sub._undeclare = self._declare_subscriber(key, sub._on_payload)
        self._closables.append(sub)
        return sub

    def tap(self, key: str, on_payload: Callable[[str, bytes], None]) -> Callable[[], None]:
        """Raw ``on_payload(key, bytes)`` for every sample of ``key``, on any thread.

        For tools that look at traffic without decoding it (``reflexnav
        status``); returns the function that undeclares it.
        """
        return self._declare_subscriber(key, on_payload)

    async def fetch_into(self, sub: LatestSubscription[Any], timeout_s: float) -> None:
        """Ask the holders of ``sub``'s key for what they hold and offer each answer to ``sub``."""
        for key, payload in await self.query_raw(sub.key, timeout_s):
            sub.offer(key, payload)

    def spawn(self, coro: Any) -> None:
        """Run ``coro`` on the bus's loop until it ends or the bus closes."""
        task = self.loop.create_task(coro)
        self._closables.append(_TaskCloser(task))

    def every(self, period_s: float, ask: Callable[[], Awaitable[object]]) -> None:
        """Await ``ask()`` every ``period_s`` seconds until the bus closes; a round that fails (no router right
        now, a query that times out) is skipped, and the next one asks again."""

        async def rounds() -> None:
            while True:
                await asyncio.sleep(period_s)
                with contextlib.suppress(Exception):
                    await ask()

        self.spawn(rounds())

    # -- publishing -------------------------------------------------------------------
    def publisher(self, key: str, traffic: Traffic = Traffic.DATA) -> Publisher:
        pub = self._declare_publisher(key, traffic)
        self._closables.append(pub)
        return pub

    def put(self, key: str, msg: Message | bytes, traffic: Traffic = Traffic.DATA) -> None:
        """One-off publication on any concrete key (e.g. answering under a robot's namespace)."""
        self._put(key, _payload_bytes(msg), traffic)

    # -- late joiners -----------------------------------------------------------------
    def serve_latest(self, key: str, sub: LatestSubscription[Any], encode: Callable[[Any], bytes] | None = None) -> None:
        """Answer queries on ``key`` with the newest message of each key ``sub`` holds."""
        encode = encode or _payload_bytes

        def provide() -> list[tuple[str, bytes]]:
            return [(r.key, encode(r.msg)) for r in sub.all_latest()]

        self.serve(key, provide)

    def serve_held(self, key: str, sub: LatestSubscription[Any]) -> None:
        """Answer queries on concrete ``key`` with the newest message ``sub`` holds, under ``key`` itself.

        What an acting service confirms under its own identity (``held/<service>/<id>/...``, common.keys).
        """

        def provide() -> list[tuple[str, bytes]]:
            got = sub.latest()
            return [] if got is None else [(key, _payload_bytes(got.msg))]

        self.serve(key, provide)

    def serve(self, key: str, provide: Callable[[], Iterable[tuple[str, bytes]]]) -> None:
        """Answer queries on ``key`` with what ``provide`` returns (called on any thread)."""
        self._closables.append(_Closer(self._declare_queryable(key, provide)))

    async def query(self, key: str, decoder: Decoder[T], timeout_s: float = 1.0) -> list[Received[T]]:
        """Ask every holder of ``key``; invalid replies are dropped like bad samples."""
        out = []
        for rkey, payload in await self.query_raw(key, timeout_s):
            try:
                out.append(Received(rkey, decoder(payload), self.clock.time_ns()))
            except Exception as exc:
                self._reject(rkey, exc)
        return out

    # -- liveliness -------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        """Announce presence on ``key`` until the bus closes."""
        self._closables.append(_Closer(self._declare_token(key)))

    def watch_tokens(self, pattern: str, resync_s: float | None = None) -> TokenSet:
        """The live tokens matching ``pattern``, those already there included, kept current until the bus closes.

        With ``resync_s`` the set is also checked against a liveliness query
        every ``resync_s`` seconds (:meth:`TokenSet.resync`), for a watcher
        that must not miss a token for good.
        """
        tokens = TokenSet(pattern)
        tokens._undeclare = self._watch_tokens(pattern, tokens._change)
        self._closables.append(tokens)
        if resync_s:
            self.every(resync_s, lambda: self._resync(tokens, timeout_s=max(1.0, 2 * resync_s)))
        return tokens

    async def _resync(self, tokens: TokenSet, timeout_s: float) -> None:
        version = tokens.version
        # the answer normally comes in milliseconds; the timeout only bounds a router that is slow to reply
        alive = await self.alive(tokens.pattern, timeout_s=timeout_s)
        if tokens.resync(alive, version):
            log.debug("liveliness tokens resynchronised", extra={"fields": {"pattern": tokens.pattern}})

    # -- backend hooks ------------------------------------------------------------------
    @abstractmethod
    async def _open(self) -> None: ...

    @abstractmethod
    async def _close(self) -> None: ...

    @abstractmethod
    def _declare_subscriber(self, key: str, on_payload: Callable[[str, bytes], None]) -> Callable[[], None]: ...

    @abstractmethod
    def _declare_publisher(self, key: str, traffic: Traffic) -> Publisher: ...

    @abstractmethod
    def _put(self, key: str, payload: bytes, traffic: Traffic) -> None: ...

    @abstractmethod
    def _declare_queryable(
        self, key: str, provide: Callable[[], Iterable[tuple[str, bytes]]]
    ) -> Callable[[], None]: ...

    @abstractmethod
    async def query_raw(self, key: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        """Replies to a query on ``key`` as (key, payload) pairs."""

    @abstractmethod
    def _declare_token(self, key: str) -> Callable[[], None]: ...

    @abstractmethod
    def _watch_tokens(self, pattern: str, on_change: Callable[[str, bool], None]) -> Callable[[], None]:
        """Call ``on_change(key, alive)`` for the tokens there now and every later appearance or loss."""

    @abstractmethod
    async def alive(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens currently matching ``pattern``, sorted."""

    async def flush(self, timeout_s: float = 0.3) -> None:
        """Return once what was put before has left this process (a last zero before the session closes).

        A query travels behind the puts on the same links, and its final
        answer comes back only after the router has taken them; bounded by
        ``timeout_s``. Best effort: a session that cannot query (its router
        gone) returns at once, as there is nothing more to wait for.
        """
        try:
            await self.query_raw(self.keys.key("@flush"), timeout_s)
        except Exception:  # noqa: BLE001 (a shutdown path: nothing to report to)
            log.debug("flush query failed", exc_info=True)


class _Closer:
    def __init__(self, fn: Callable[[], None]) -> None:
        self._fn = fn

    def close(self) -> None:
        self._fn()


class _TaskCloser:
    def __init__(self, task: asyncio.Task[Any]) -> None:
        self._task = task

    def close(self) -> None:
        self._task.cancel()


# ==================================================================================
# Zenoh
# ==================================================================================


#: Payloads at least this large (frames) are written straight into zenoh shared memory when ``shm`` is on.
SHM_MIN_BYTES = 64 * 1024
#: The shared-memory pool of one process: a few 3 MB frames in flight (Docker's /dev/shm is 64 MB by default).
SHM_POOL_BYTES = 32 * 1024 * 1024


class _ShmWriter:
    """Writes large payloads into a zenoh shared-memory pool, so a subscriber on this host reads them in place.

    zenoh carries a shared-memory buffer to a subscriber on another host (or
    one with shared memory off) over the network by itself, so this is never
    wrong, only faster where it applies. An allocation the pool cannot serve
    (every buffer still held by slow readers) falls back to a plain put rather
    than block a real-time publisher; both are counted.
    """

    def __init__(self, pool_bytes: int) -> None:
        self.pool_bytes = pool_bytes
        self._provider: Any = None
        self._broken = False
        self.sent = 0
        self.fallbacks = 0
        self._fallback_log = RateLimitedLog(log, interval_s=10.0)

    def wrap(self, payload: bytes | bytearray) -> Any:
        """``payload`` as a shared-memory buffer, or itself when that is not possible."""
        if self._broken or len(payload) < SHM_MIN_BYTES:
            return payload
        import zenoh
        from zenoh import shm

        try:
            if self._provider is None:
                self._provider = shm.ShmProvider.default_backend(self.pool_bytes)
            buf = self._provider.alloc(len(payload), policy=shm.GarbageCollect())
        except zenoh.ZError as exc:
            if self._provider is None:  # no shared memory on this host (no /dev/shm): the network it is
                self._broken = True
                log.warning("shared memory unavailable: frames go over the network", extra={"fields": {"reason": str(exc)}})
            else:  # the pool is full: every buffer still held by readers slower than this publisher
                self._fallback_log.warning(
                    "shm-pool", "shared-memory pool full: this payload goes over the network",
                    pool_bytes=self.pool_bytes, fallbacks=self.fallbacks + 1, reason=str(exc),
                )  # fmt: skip
            self.fallbacks += 1
            return payload
        buf[0 : len(payload)] = payload  # the one copy in; the subscriber's to_bytes() is the one copy out
        self.sent += 1
        return buf


class ZenohBus(Bus):
    """The bus over a zenoh session opened from ``config`` (see common.zconfig).

    With ``shm`` (the default of ``BusOptions``, ``--no-shm`` to turn it off)
    frames and other large payloads are written into zenoh shared memory.
    """

    def __init__(
        self,
        config: Any,
        clock: Clock | None = None,
        keys: Keys | None = None,
        *,
        open_retry: bool = False,
        describe: str = "",
        shm: bool = False,
        shm_pool_bytes: int = SHM_POOL_BYTES,
    ) -> None:
        super().__init__(clock, keys)
        self._config = config
        self._open_retry = open_retry
        self._describe = describe or "the configured endpoints"
        self.session: Any = None
        #: Shared-memory writes and their fallbacks (None when shm is off).
        self.shm = _ShmWriter(shm_pool_bytes) if shm else None
        #: Large payloads that arrived in shared memory (read in place, not over a socket).
        self.shm_received = 0

    def shm_counts(self) -> dict[str, int] | None:
        """Payloads written into shared memory, fallen back to the network, received in it (None: shm off)."""
        if self.shm is None:
            return None
        return {"written": self.shm.sent, "fallbacks": self.shm.fallbacks, "received": self.shm_received}

    async def _open(self) -> None:
        """Open the session; with ``open_retry``, wait (with backoff) for the router.

        A zenoh client cannot open while its router is down. Services retry,
        so they may start in any order; CLI commands fail at once instead,
        with a :class:`BusUnavailable` that says what was tried.
        """
        import zenoh

        backoff = Backoff(0.25, 5.0)
        while True:
            try:
                # zenoh.open connects over the network: keep it off the loop.
                self.session = await asyncio.to_thread(zenoh.open, self._config)
                return
            except zenoh.ZError as exc:
                if not self._open_retry:
                    hint = await asyncio.to_thread(unreachable_hint, self._config)
                    raise BusUnavailable(f"cannot reach zenoh at {self._describe} ({zenoh_reason(exc)}); {hint}") from None
                delay = backoff.next()
                log.warning("waiting for zenoh", extra={"fields": {"at": self._describe, "retry_s": delay}})
                await asyncio.sleep(delay)

    async def _close(self) -> None:
        if self.session is not None:
            session, self.session = self.session, None
            await asyncio.to_thread(session.close)

    def _declare_subscriber(self, key: str, on_payload: Callable[[str, bytes], None]) -> Callable[[], None]:
        def callback(sample: Any) -> None:
            try:
                payload = sample.payload
                if len(payload) >= SHM_MIN_BYTES and payload.as_shm() is not None:
                    self.shm_received += 1
                # The one copy out of zenoh (ZBytes has no buffer protocol); decoders take views of it from here.
                on_payload(str(sample.key_expr), payload.to_bytes())
            except Exception:  # never let an exception reach zenoh's thread
                log.exception("subscriber callback failed", extra={"fields": {"key": key}})

        sub = self.session.declare_subscriber(key, callback)
        return sub.undeclare

    def _publisher_options(self, traffic: Traffic) -> dict[str, Any]:
        import zenoh

        if traffic is Traffic.CONTROL:
            return {
                "congestion_control": zenoh.CongestionControl.DROP,
                "priority": zenoh.Priority.REAL_TIME,
                "express": True,
            }
        return {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.DATA}

    def _declare_publisher(self, key: str, traffic: Traffic) -> Publisher:
        pub = self.session.declare_publisher(key, **self._publisher_options(traffic))
        shm = self.shm
        put = pub.put if shm is None else (lambda payload: pub.put(shm.wrap(payload)))
        return Publisher(key, put, pub.undeclare, lambda: bool(pub.matching_status.matching))

    def _put(self, key: str, payload: bytes, traffic: Traffic) -> None:
        if self.shm is not None:
            payload = self.shm.wrap(payload)
        self.session.put(key, payload, **self._publisher_options(traffic))

    def _declare_queryable(self, key: str, provide: Callable[[], Iterable[tuple[str, bytes]]]) -> Callable[[], None]:
        import zenoh

        def callback(query: Any) -> None:
            try:
                asked = zenoh.KeyExpr(str(query.key_expr))
                for rkey, payload in provide():
                    if asked.intersects(zenoh.KeyExpr(rkey)):
                        query.reply(rkey, payload)
            except Exception:
                log.exception("queryable failed", extra={"fields": {"key": key}})

        queryable = self.session.declare_queryable(key, callback)
        return queryable.undeclare

    async def query_raw(self, key: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        import zenoh

        def run() -> list[tuple[str, bytes]]:
            out = []
            replies = self.session.get(
                key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s
            )
            for reply in replies:
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            return out

        return await asyncio.to_thread(run)

    def _declare_token(self, key: str) -> Callable[[], None]:
        token = self.session.liveliness().declare_token(key)
        return token.undeclare

    def _watch_tokens(self, pattern: str, on_change: Callable[[str, bool], None]) -> Callable[[], None]:
        import zenoh

        def callback(sample: Any) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed", extra={"fields": {"pattern": pattern}})

        sub = self.session.liveliness().declare_subscriber(pattern, callback, history=True)
        return sub.undeclare

    async def alive(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        def run() -> list[str]:
            replies = self.session.liveliness().get(pattern, timeout=timeout_s)
            return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})

        return await asyncio.to_thread(run)


# ==================================================================================
# In-memory fake
# ==================================================================================


class MemoryNetwork:
    """What several :class:`MemoryBus` instances share: subscribers, queryables, tokens."""

    def __init__(self) -> None:
        self.subscribers: list[tuple[str, Callable[[str, bytes], None]]] = []
        self.queryables: list[tuple[str, Callable[[], Iterable[tuple[str, bytes]]]]] = []
        self.tokens: collections.Counter[str] = collections.Counter()
        self.token_watchers: list[tuple[str, Callable[[str, bool], None]]] = []

    def token_changed(self, key: str, alive: bool) -> None:
        for pattern, on_change in list(self.token_watchers):
            if key_matches(pattern, key):
                on_change(key, alive)

    def deliver(self, key: str, payload: bytes) -> None:
        for pattern, callback in list(self.subscribers):
            if key_matches(pattern, key) or key_matches(key, pattern):
                callback(key, payload)


class MemoryBus(Bus):
    """An in-process bus with the same semantics, for tests."""

    def __init__(self, network: MemoryNetwork | None = None, clock: Clock | None = None, keys: Keys | None = None) -> None:
        super().__init__(clock, keys)
        self.network = network or MemoryNetwork()

    async def _open(self) -> None:
        pass

    async def _close(self) -> None:
        pass

    def _remove(self, table: list[Any], entry: Any) -> Callable[[], None]:
        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                table.remove(entry)

        return undeclare

    def _declare_subscriber(self, key: str, on_payload: Callable[[str, bytes], None]) -> Callable[[], None]:
        entry = (key, on_payload)
        self.network.subscribers.append(entry)
        return self._remove(self.network.subscribers, entry)

    def _declare_publisher(self, key: str, traffic: Traffic) -> Publisher:
        def matched() -> bool:
            return any(key_matches(p, key) or key_matches(key, p) for p, _ in list(self.network.subscribers))

        return Publisher(key, lambda payload: self.network.deliver(key, payload), lambda: None, matched)

    def _put(self, key: str, payload: bytes, traffic: Traffic) -> None:
        self.network.deliver(key, payload)

    def _declare_queryable(self, key: str, provide: Callable[[], Iterable[tuple[str, bytes]]]) -> Callable[[], None]:
        entry = (key, provide)
        self.network.queryables.append(entry)
        return self._remove(self.network.queryables, entry)

    async def query_raw(self, key: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        out = []
        for pattern, provide in list(self.network.queryables):
            if key_matches(pattern, key) or key_matches(key, pattern):
                out.extend((k, p) for k, p in provide() if key_matches(key, k))
        await asyncio.sleep(0)
        return out

    def _declare_token(self, key: str) -> Callable[[], None]:
        self.network.tokens[key] += 1
        if self.network.tokens[key] == 1:
            self.network.token_changed(key, True)
        done = False

        def undeclare() -> None:
            nonlocal done
            if not done:
                done = True
                self.network.tokens[key] -= 1
                if self.network.tokens[key] <= 0:
                    del self.network.tokens[key]
                    self.network.token_changed(key, False)

        return undeclare

    def _watch_tokens(self, pattern: str, on_change: Callable[[str, bool], None]) -> Callable[[], None]:
        for key in list(self.network.tokens):
            if key_matches(pattern, key):
                on_change(key, True)
        entry = (pattern, on_change)
        self.network.token_watchers.append(entry)
        return self._remove(self.network.token_watchers, entry)

    async def alive(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        await asyncio.sleep(0)
        return sorted(k for k in self.network.tokens if key_matches(pattern, k))
