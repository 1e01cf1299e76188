"""The bus contract, run against the in-memory fake and against real zenoh peers."""

from __future__ import annotations

import asyncio

import pytest

from common.bus import Traffic
from common.instruction import CurrentInstruction
from common.messages import Instruction, Velocity
from tests.helpers import put_until, wait_for


def vel(i: int) -> Velocity:
    return Velocity(stamp_ns=i, linear_x_mps=0.1, linear_y_mps=0.0, angular_z_radps=0.0, frame_seq=i)


async def test_latest_roundtrip_and_fields(bus_pair):
    a, b = bus_pair
    sub = b.subscribe_latest(b.keys.cmd_velocity, Velocity.decode)
    pub = a.publisher(a.keys.cmd_velocity, Traffic.CONTROL)
    got = await put_until(lambda: pub.put(vel(7)), sub.next)
    assert got.key == "cmd/velocity"
    assert got.msg == vel(7)
    assert got.received_ns > 0


async def test_queued_keeps_order_and_bounds_depth(bus_pair):
    """A consumer that falls behind keeps the newest ``depth`` commands, in order, and counts what it lost.

    The commands go out one at a time, each once the last one is stored: control traffic is sent with
    congestion control DROP, and a burst of 20 puts in a row loses its tail in the sender's own queue when
    zenoh's sending thread does not get a core for a millisecond (measured with a core kept busy: 2 of 10
    bursts lost 12 and 18 commands). What is checked is the subscription's queue, which never gets read
    meanwhile, so it overflows all the same.
    """
    a, b = bus_pair
    warm_ups: list[Velocity] = []  # commands 0, counted as decoded (before they are stored)

    def decode(payload: bytes) -> Velocity:
        msg = Velocity.decode(payload)
        if msg.frame_seq == 0:
            warm_ups.append(msg)
        return msg

    def stored() -> int:
        """Commands 1.. stored so far; never more than there are (a warm-up counts before it is stored)."""
        return sub.received - len(warm_ups)

    sub = b.subscribe_queued(b.keys.cmd_velocity, decode, depth=5)
    pub = a.publisher(a.keys.cmd_velocity, Traffic.CONTROL)
    await put_until(lambda: pub.put(vel(0)), sub.next)
    while True:  # drain what the warm-up left (a straggler still in flight comes before command 1)
        try:
            await sub.next(timeout=0.2)
        except TimeoutError:
            break
    for i in range(1, 21):
        pub.put(vel(i))
        await wait_for(lambda: stored() >= i, 5.0, f"command {i} stored")
    seqs = [(await sub.next(timeout=1.0)).msg.frame_seq for _ in range(5)]
    assert seqs == [16, 17, 18, 19, 20]  # the newest `depth`, in order
    assert sub.overflowed >= 15
    with pytest.raises(TimeoutError):
        await sub.next(timeout=0.05)


async def test_latest_only_slow_consumer_sees_recent_without_backlog(bus_pair):
    a, b = bus_pair
    sub = b.subscribe_latest(b.keys.cmd_velocity, Velocity.decode)
    pub = a.publisher(a.keys.cmd_velocity)
    await put_until(lambda: pub.put(vel(0)), sub.next)
    n = 300
    seen: list[int] = []

    async def produce():
        for i in range(1, n + 1):
            pub.put(vel(i))
            await asyncio.sleep(0.001)

    async def consume():
        while not seen or seen[-1] < n:
            got = await sub.next(timeout=5.0)
            seen.append(got.msg.frame_seq)
            await asyncio.sleep(0.02)  # a consumer ~20x slower than the producer

    await asyncio.gather(produce(), consume())
    assert seen[-1] == n  # the last one always arrives
    assert len(seen) < n / 3  # it skipped instead of queueing
    assert seen == sorted(seen)
    with pytest.raises(TimeoutError):  # and nothing is left behind
        await sub.next(timeout=0.1)


async def test_wildcard_latest_keeps_one_slot_per_key(bus_pair):
    a, b = bus_pair
    sub = b.subscribe_latest("*/cmd/velocity", Velocity.decode)
    await put_until(lambda: a.put("r1/cmd/velocity", vel(1)), sub.next)
    a.put("r2/cmd/velocity", vel(2))
    a.put("r1/cmd/velocity", vel(3))
    await wait_for(lambda: len(sub.all_latest()) == 2 and sub.latest("r1/cmd/velocity").msg.frame_seq == 3, 5, "both robots")
    assert {r.key: r.msg.frame_seq for r in sub.all_latest()} == {"r1/cmd/velocity": 3, "r2/cmd/velocity": 2}
    assert {r.key for r in sub.take_unseen()} <= {"r1/cmd/velocity", "r2/cmd/velocity"}
    assert sub.take_unseen() == []


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x00garbage\xff", b"\x93\x01\x02\x03", Velocity(1, 0.0, 0.0, 0.0).encode()[:-3]],
    ids=["empty", "random", "msgpack-array", "truncated"],
)
async def test_bad_payload_is_counted_and_subscriber_survives(bus_pair, payload):
    a, b = bus_pair
    sub = b.subscribe_latest(b.keys.cmd_velocity, Velocity.decode)
    await put_until(lambda: a.put(a.keys.cmd_velocity, vel(1)), sub.next)
    a.put(a.keys.cmd_velocity, payload)
    await wait_for(lambda: b.dropped["cmd/velocity"] >= 1, 5.0, "the bad payload counted")
    got = await put_until(lambda: a.put(a.keys.cmd_velocity, vel(2)), sub.next)
    assert got.msg.frame_seq == 2


async def test_liveliness_tokens_appear_and_vanish(bus_pair):
    a, b = bus_pair
    a.declare_token(a.keys.health("fusion", "x1"))
    await wait_for_async(lambda: b.alive("health/**"), ["health/fusion/x1"], 10.0)
    await a.close()
    await wait_for_async(lambda: b.alive("health/**"), [], 10.0)


async def test_watched_tokens_follow_appearances_and_losses(bus_pair):
    a, b = bus_pair
    a.declare_token(a.keys.health("clip", "r1"))
    await wait_for_async(lambda: b.alive("health/**"), ["health/clip/r1"], 10.0)
    watched = b.watch_tokens(b.keys.replicas("clip"))  # r1 is there already: history
    await wait_for(lambda: watched.members == {"health/clip/r1"}, 10.0, "r1 seen")
    v = watched.version
    a.declare_token(a.keys.health("clip", "r2"))
    a.declare_token(a.keys.health("detic", "d1"))  # another service: not a replica
    await wait_for(lambda: watched.members == {"health/clip/r1", "health/clip/r2"}, 10.0, "r2 seen")
    assert watched.version > v
    await a.close()
    await wait_for(lambda: watched.members == frozenset(), 10.0, "both gone with their session")


async def test_a_replica_share_heals_a_token_its_subscription_missed(bus_pair, monkeypatch):
    """zenoh's router can miss a token declared just as a liveliness subscriber with history is declared:
    the share's periodic query brings it back (and a vanished one out), so no robot waits on a replica forever."""
    import logging

    from common import scorer

    monkeypatch.setattr(scorer, "RESYNC_S", 0.1)
    a, b = bus_pair
    a.declare_token(a.keys.health("clip", "r1"))
    await wait_for_async(lambda: b.alive("health/**"), ["health/clip/r1"], 10.0)
    share = scorer.ReplicaShare(b, "clip", logging.getLogger("test"))
    await wait_for(lambda: "health/clip/r1" in share.tokens.members, 10.0, "r1 seen")
    share.tokens._change("health/clip/r1", False)  # what a missed declaration leaves behind
    share.tokens._change("health/clip/ghost", True)  # and a missed loss
    await wait_for(lambda: share.tokens.members == {"health/clip/r1"}, 10.0, "membership healed by the query")


def test_a_resync_never_overrides_a_change_seen_while_the_query_was_out():
    from common.bus import TokenSet

    tokens = TokenSet("health/clip/*")
    tokens._change("health/clip/a", True)
    v = tokens.version
    tokens._change("health/clip/b", True)  # seen by the subscription after the query left
    assert not tokens.resync(["health/clip/a"], v)
    assert tokens.members == {"health/clip/a", "health/clip/b"}
    # b is missing from one answer: not yet gone (a query that timed out answers with less than is alive) ...
    assert not tokens.resync(["health/clip/a"], tokens.version)
    assert tokens.members == {"health/clip/a", "health/clip/b"}
    # ... missing from the next one too: gone
    assert tokens.resync(["health/clip/a"], tokens.version)
    assert tokens.members == {"health/clip/a"}
    assert not tokens.resync(["health/clip/a"], tokens.version), "no change, no new version"
    # a token in an answer joins at once
    assert tokens.resync(["health/clip/a", "health/clip/c"], tokens.version)
    assert tokens.members == {"health/clip/a", "health/clip/c"}


def test_an_empty_answer_between_full_ones_never_drops_a_live_token():
    """A liveliness query that timed out answers with nothing: that removes no one, nor counts toward removing."""
    from common.bus import TokenSet

    tokens = TokenSet("health/clip/*")
    for key in ("health/clip/a", "health/clip/b"):
        tokens._change(key, True)
    for answer in ([], ["health/clip/a", "health/clip/b"], [], ["health/clip/b"], [], ["health/clip/a", "health/clip/b"]):
        tokens.resync(answer, tokens.version)
        assert tokens.members == {"health/clip/a", "health/clip/b"}, answer


async def wait_for_async(query, expected, timeout):
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        got = await query()
        if got == expected:
            return
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"expected {expected}, last got {got}")
        await asyncio.sleep(0.05)


async def test_late_joiner_receives_current_instruction(bus_pair):
    a, b = bus_pair
    holder = CurrentInstruction(a)  # e.g. fusion, already running
    ins = Instruction(id=42, text="Go to the kitchen", stamp_ns=1)
    await put_until(lambda: a.put(a.keys.cmd_instruction, ins), holder.next)
    # A scorer starts afterwards and still gets it, from the holder.
    late = CurrentInstruction(b)
    await wait_for(lambda: late.current() is not None, 10.0, "late joiner got the instruction")
    assert late.current() == ins


async def test_older_instruction_never_replaces_newer(bus_pair):
    a, b = bus_pair
    current = CurrentInstruction(b)
    await put_until(lambda: a.put(a.keys.cmd_instruction, Instruction(id=10, text="new", stamp_ns=2)), current.next)
    a.put(a.keys.cmd_instruction, Instruction(id=11, text="newer", stamp_ns=3))
    await wait_for(lambda: current.current().id == 11, 5.0, "id 11")
    a.put(a.keys.cmd_instruction, Instruction(id=9, text="old", stamp_ns=4))  # later, but an older id
    await wait_for(lambda: current.sub.ignored >= 1, 5.0, "id 9 seen and ignored")
    assert current.current().id == 11 and current.current().text == "newer"


async def test_query_reaches_every_holder(bus_pair):
    a, b = bus_pair
    CurrentInstruction(a)
    CurrentInstruction(b)
    ins = Instruction(id=5, text="x", stamp_ns=1)
    a.put(a.keys.cmd_instruction, ins)
    async def two_holders():
        while len(r := await b.query(b.keys.cmd_instruction, Instruction.decode, 1.0)) < 2 or any(x.msg != ins for x in r):
            a.put(a.keys.cmd_instruction, ins)
            await asyncio.sleep(0.05)
        return r
    replies = await asyncio.wait_for(two_holders(), 10)
    assert [r.msg for r in replies] == [ins, ins]


async def test_namespaces_keep_robots_apart(bus_pair):
    a, b = bus_pair
    r1 = b.subscribe_latest("robot1/cmd/velocity", Velocity.decode)
    r2 = b.subscribe_latest("robot2/cmd/velocity", Velocity.decode)
    await put_until(lambda: a.put("robot1/cmd/velocity", vel(1)), r1.next)
    with pytest.raises(TimeoutError):
        await r2.next(timeout=0.2)
