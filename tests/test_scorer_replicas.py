"""Scorers that scale out: two CLIP replicas, three robots (one of a two-chunk namespace), over zenoh.

The replicas are the real service as subprocesses (``--namespace '*'``, a
tiny random open_clip model from disk). Checked: every robot gets scores, no
frame of any robot is scored twice while both replicas are up, the split
is the one rendezvous hashing over the replicas' liveliness tokens gives,
and killing a replica hands its robots to the other within the stated time.
"""

from __future__ import annotations

import asyncio
import collections
import signal
import socket
import threading
import time

import pytest

from common.instruction import CurrentInstruction
from common.keys import Keys
from common.messages import Instruction, Scores
from common.scorer import ReplicaShare
from tests.helpers import LineReader, free_port, router_bus, wait_for
from tests.test_clip_service import clip_service

pytestmark = [pytest.mark.zenoh, pytest.mark.models, pytest.mark.slow]

ROBOTS = ("robot1", "robot2", "lab/robot3")
#: The stated hand-over: a killed replica's session ends at once (its TCP link closes), zenoh drops its
#: token and the survivor takes the robots at their next frame; 3 s bounds that on a loaded 2-core machine.
HANDOVER_S = 3.0


class Tally:
    """Scores per (robot, frame seq), and when each robot's first score after a moment arrived."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count: collections.Counter[tuple[str, int]] = collections.Counter()
        self.arrivals: list[tuple[float, str, int]] = []

    def on_payload(self, key: str, payload: bytes) -> None:
        msg = Scores.decode(payload)
        ns = Keys("*").namespace_of(key, "scores/clip")
        with self.lock:
            self.count[(ns, msg.frame_seq)] += 1
            self.arrivals.append((time.monotonic(), ns, msg.frame_seq))

    def robots_since(self, t: float) -> set[str]:
        with self.lock:
            return {ns for when, ns, _ in self.arrivals if when > t}

    def first_since(self, t: float, ns: str) -> float | None:
        with self.lock:
            times = [when for when, robot, _ in self.arrivals if when > t and robot == ns]
        return min(times) if times else None


async def publish_frames(bus, stop: asyncio.Event) -> None:
    """Every robot's camera: a small band at 10 Hz, seq counting up per robot."""
    from tests.helpers import band_frame

    seq = 0
    while not stop.is_set():
        seq += 1
        for ns in ROBOTS:
            bus.put(Keys(ns).frames_equirect, band_frame(seq, width=320, height=80))
        await asyncio.sleep(0.1)


@pytest.mark.timeout(300)
async def test_two_replicas_split_three_robots_without_double_work_and_hand_over(tiny_clip):
    port = free_port()
    async with router_bus(port) as bus:
        holder = CurrentInstruction(bus, "**/cmd/instruction")  # answers every robot's instruction query
        for i, ns in enumerate(ROBOTS):
            bus.put(Keys(ns).cmd_instruction, Instruction(id=10 + i, text="go to the kitchen", stamp_ns=time.time_ns()))
        await wait_for(lambda: all(holder.current(Keys(ns).cmd_instruction) for ns in ROBOTS), 5.0, "instructions held")
        tally = Tally()
        bus.tap("**/scores/clip", tally.on_payload)
        replicas = [clip_service(port, tiny_clip, "--namespace", "*", "--max-rate-hz", "10") for _ in range(2)]
        outs = [LineReader(p) for p in replicas]
        stop = asyncio.Event()
        camera = asyncio.create_task(publish_frames(bus, stop))
        try:
            await wait_until_alive(bus, 2)
            for out in outs:  # each replica has seen the other: the split is settled
                await wait_for(lambda out=out: out.has("replicas=2"), 90.0, "a replica seeing both")
            t_settled = time.monotonic() + 0.5
            await wait_for(lambda: tally.robots_since(t_settled) == set(ROBOTS), 30.0, "scores for every robot")
            await asyncio.sleep(2.0)  # an observed window: two more seconds of frames with both replicas
            with tally.lock:
                settled = [(ns, seq, n) for (ns, seq), n in tally.count.items()
                           if any(w > t_settled and r == ns and s == seq for w, r, s in tally.arrivals)]  # fmt: skip
            twice = [(ns, seq, n) for ns, seq, n in settled if n > 1]
            shares = "\n".join(line for out in outs for line in out.lines if "replicas changed" in line or "assigned" in line)
            assert not twice, f"scored more than once: {twice[:5]}\n{shares}"
            assert {ns for ns, _, _ in settled} == set(ROBOTS)

            # The split is rendezvous hashing over the two tokens: compute whose robots the first replica had.
            host = socket.gethostname()
            tokens = [f"health/clip/{host}-{p.pid}" for p in replicas]
            owner = {ns: max(tokens, key=lambda t, ns=ns: ReplicaShare._rank(ns, t)) for ns in ROBOTS}
            victim = max(tokens, key=lambda t: sum(owner[ns] == t for ns in ROBOTS))  # the one with more robots
            moved = [ns for ns in ROBOTS if owner[ns] == victim]
            assert moved, owner

            t_kill = time.monotonic()
            replicas[tokens.index(victim)].signal(signal.SIGKILL)
            await wait_for(lambda: set(moved) <= tally.robots_since(t_kill), HANDOVER_S + 10.0, "its robots taken over")
            handover = max(tally.first_since(t_kill, ns) - t_kill for ns in moved)
            print(f"\nreplica killed: {len(moved)} robot(s) moved to the other replica in {handover:.2f} s")
            assert handover < HANDOVER_S
            await wait_for(lambda: tally.robots_since(time.monotonic() - 0.6) == set(ROBOTS), 10.0, "every robot served")
        finally:
            stop.set()
            await camera
            for proc in replicas:
                proc.stop()


async def wait_until_alive(bus, count: int, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while len(await bus.alive("health/clip/*", timeout_s=0.5)) < count:
        assert time.monotonic() < deadline, f"fewer than {count} replicas came up"
        await asyncio.sleep(0.2)
