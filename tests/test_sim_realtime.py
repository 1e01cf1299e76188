"""The real-time way's rules without its processes: when a step counts as answered, and the simulator's physics step cap.

:class:`~services.sim.realtime.RealtimeSystem` runs here on the in-memory bus
(its own wiring, the router swapped for a memory bus), the test standing in
for fusion, the scorers and the simulator; the simulator's physics loop runs
on a fake clock that stalls once.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest

from common.bus import MemoryBus, MemoryNetwork
from common.clock import FakeClock
from common.messages import Instruction, Scores, SimTruth, Velocity
from common.sectors import sector_yaws
from services.sim import realtime
from services.sim import service as sim_service
from services.sim.experiment import EndRule, Run, Setup, Step, StepResult

RULE = EndRule(max_time_s=1.0, still_s=0.3)
STILL = SimTruth(frame_seq=1, frame_stamp_ns=1, time_s=0.0, x_m=1.0, y_m=0.0, yaw_rad=0.0, linear_mps=0.0,
                 angular_radps=0.0, path_m=0.0, collided=False, width=2000, height=500)  # fmt: skip
STEP = Step("Go to the kitchen", (3.0, 0.0), 0.5)
RUN = Run("clip", 0, 0, (STEP,))


@contextlib.asynccontextmanager
async def system_on_memory(monkeypatch, tmp_path):
    """A RealtimeSystem whose router is a memory bus, and the test's bus beside it."""
    net = MemoryNetwork()
    monkeypatch.setattr(realtime, "ZenohBus", lambda config, keys, describe: MemoryBus(net, keys=keys))
    system = realtime.RealtimeSystem(Setup(), listen="tcp/127.0.0.1:9", log_dir=tmp_path, rule=RULE)
    async with system, MemoryBus(net) as test:
        system.latest_truth = STILL
        yield system, test


def scores_for(ins: Instruction, stamp_ns: int) -> Scores:
    yaws = tuple(sector_yaws(8).tolist())
    return Scores("clip", 1, stamp_ns, stamp_ns, ins.id, yaws, (0.5,) * 8, (0.1, 0.1, 0.1, 1.0, 1.0, 0.1, 0.1, 0.1))


async def a_step(system, test, answer) -> StepResult:
    """Run one step; ``answer(ins)`` is what the rest of the system does once the instruction is out."""
    instructions = test.subscribe_queued(test.keys.cmd_instruction, Instruction.decode, depth=16)
    task = asyncio.create_task(system.step(STEP, RUN, 0))
    ins = (await instructions.next(timeout=5.0)).msg
    answer(ins)
    test.put(test.keys.key("sim/truth"), STILL)  # the step wakes on the truth and reads what came before it
    return await asyncio.wait_for(task, 10.0)


async def test_a_command_stamped_before_the_first_score_does_not_count_as_the_answer(monkeypatch, tmp_path):
    """A step is answered by fusion's first track/blocked command stamped at or after the first score of its
    instruction: a command from before (fusion still acting on the last instruction) leaves it unanswered."""
    async with system_on_memory(monkeypatch, tmp_path) as (system, test):

        def early_command(ins: Instruction) -> None:
            now = time.time_ns()
            test.put(test.keys.cmd_velocity, Velocity(now, 0.3, 0.0, 0.0, reason="track"))  # in flight from before
            test.put(test.keys.scores_clip, scores_for(ins, now + 1_000_000))  # the first score, 1 ms later

        result = await a_step(system, test, early_command)
        assert (result.end, result.time_s) == ("timeout", RULE.max_time_s)  # never answered: the robot never moved

        def answered(ins: Instruction) -> None:
            now = time.time_ns()
            test.put(test.keys.scores_clip, scores_for(ins, now))
            test.put(test.keys.cmd_velocity, Velocity(now + 1_000_000, 0.3, 0.0, 0.0, reason="track"))

        result = await a_step(system, test, answered)
        assert result.end == "stopped" and result.time_s < RULE.max_time_s  # answered, and then it stood still


class StallingClock(FakeClock):
    """Moves as slept on, except once, when the process stalls for ``stall_s``; stops the loop after ``stop_at`` sleeps."""

    def __init__(self, stall_at: int, stall_s: float, stop_at: int) -> None:
        super().__init__()
        self.stall_at, self.stall_s, self.stop_at = stall_at, stall_s, stop_at
        self.sleeps = 0
        self.stopped = asyncio.Event()

    async def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        if self.sleeps == self.stall_at:
            self.advance(self.stall_s)
        if self.sleeps >= self.stop_at:
            self.stopped.set()
            await asyncio.Future()  # held here until cancelled
        await super().sleep(seconds)


async def test_a_stalled_physics_loop_steps_at_most_a_tenth_of_a_second():
    """A loop that stalls for 2 s (a GC pause, a swapped-out process) does not move the robot 2 s at once."""
    clock = StallingClock(stall_at=10, stall_s=2.0, stop_at=20)
    settings = sim_service.Settings(band_width=200, band_height=100)
    async with MemoryBus(MemoryNetwork(), clock=clock) as bus:
        world = settings.world()
        sim = sim_service.Simulator(settings, world, bus)
        steps: list[float] = []
        step = world.step
        world.step = lambda cmd, dt: (steps.append(dt), step(cmd, dt))[1]  # type: ignore[method-assign]
        task = asyncio.create_task(sim.physics())
        await asyncio.wait_for(clock.stopped.wait(), 5.0)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    elapsed_s = clock.monotonic_ns() / 1e9
    assert elapsed_s > 2.0 and len(steps) >= 15  # the premise: the stall happened, between steps
    assert max(steps) == pytest.approx(0.1)  # the stalled interval is simulated as 0.1 s, not 2 s
    assert sorted(steps)[-2] == pytest.approx(0.02)  # every other step is one physics period (50 Hz)
    assert world.time_s == pytest.approx(sum(steps)) and world.time_s < elapsed_s - 1.8
