"""The real-time way: the simulator and every service as its own process over zenoh.

:class:`RealtimeSystem` holds a zenoh router on one loopback endpoint (as
``reflexnav up`` does, holding the current instruction and e-stop for late
joiners) and starts ``python -m services.<name> --zenoh-mode client
--connect <endpoint> ARGS`` for clip, detic, fusion and base with the
:class:`~services.sim.experiment.Setup`'s arguments, each logging to
``<log_dir>/<name>.log``. The simulator is started afresh for every run
(``--seed`` of the run), so every run begins at its own perturbed start on a
clean world; the other services stay up.

Before the first run the scorers are warmed up with the e-stop engaged (the
robot cannot move): the first instruction is given and the system waits
until both scorers have published for it, so model loading is not counted
in any step. A step gives its instruction (with the run's fusion mode) and
follows ``sim/truth`` until the :class:`~services.sim.experiment.StepWatch`
ends it; the clock is this process's monotonic one. A service that dies
ends everything with :class:`ServiceFailed`, naming it and quoting its log.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from common.bus import Received, Traffic, ZenohBus
from common.estop import LatchedEStop
from common.instruction import CurrentInstruction
from common.keys import SIM_TRUTH, Keys
from common.launcher import LaunchPlan, RouterUnavailable, router_options
from common.messages import ANSWER_REASONS, EStop, Instruction, Scores, SimTruth, Velocity
from common.service import instance_id
from common.zconfig import zenoh_config
from services.sim.experiment import SYSTEM, EndRule, Run, Setup, Step, StepResult, StepWatch, not_run

log = logging.getLogger("sim.realtime")

#: How long the simulator may take to publish its first truth, and a scorer to answer once warm (s).
SIM_START_S = 60.0
STOP_TIMEOUT_S = 4.0


class ServiceFailed(RuntimeError):
    """A service of the simulated system exited while it should run; the message names it and quotes its log."""


def _die_with_parent() -> None:  # in the child, between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class ServiceProcesses:
    """Services as child processes, each a zenoh client of ``endpoint``, each logging to its own file."""

    def __init__(self, endpoint: str, log_dir: Path, namespace: str = "") -> None:
        self.plan = LaunchPlan(listen=endpoint, services=(), namespace=namespace)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, asyncio.subprocess.Process] = {}
        self._stopping: set[str] = set()

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    async def start(self, name: str, args: Sequence[str]) -> None:
        cmd = self.plan.command(name) + list(args)
        with open(self.log_path(name), "ab") as out:
            out.write(f"--- {time.strftime('%H:%M:%S')} {' '.join(cmd[1:])}\n".encode())
            out.flush()
            proc = await asyncio.create_subprocess_exec(
                *cmd,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=out,
                stderr=asyncio.subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
                start_new_session=True,
            )
        self.children[name] = proc
        self._stopping.discard(name)
        log.debug("started %s (pid %d)", name, proc.pid)

    def tail(self, name: str, lines: int = 12) -> str:
        try:
            text = self.log_path(name).read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def check(self) -> None:
        """Raise ServiceFailed for the first child that exited without being asked to."""
        for name, proc in self.children.items():
            if proc.returncode is not None and name not in self._stopping:
                raise ServiceFailed(
                    f"service {name} exited with status {proc.returncode}; the end of {self.log_path(name)}:\n{self.tail(name)}"
                )

    async def stop(self, name: str) -> None:
        proc = self.children.get(name)
        if proc is None:
            return
        self._stopping.add(name)
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()

    async def stop_all(self) -> None:
        await asyncio.gather(*(self.stop(name) for name in list(self.children)))


class RealtimeSystem:
    """The simulated system as processes over zenoh (see the module docstring); ``async with`` it."""

    def __init__(
        self,
        setup: Setup,
        *,
        listen: str,
        log_dir: Path,
        rule: EndRule = EndRule(),
        startup_timeout_s: float = 120.0,
        say: Callable[[str], None] | None = None,
    ) -> None:
        self.setup = setup
        self.listen = listen
        self.rule = rule
        self.startup_timeout_s = startup_timeout_s
        self.say = say or (lambda line: log.info(line))
        self.procs = ServiceProcesses(LaunchPlan(listen=listen, services=()).child_endpoint, log_dir)
        self.bus: ZenohBus | None = None
        self._ins_id = 0
        self._warm = False
        self.latest_truth: SimTruth | None = None
        #: Per scorer, for every score seen during steps: its frame's age when it was published (ms),
        #: capture to score (what the fast way's Latency simulates), and the model's own compute time (ms).
        self.delay_ms: dict[str, list[float]] = {"clip": [], "detic": []}
        self.compute_ms: dict[str, list[float]] = {"clip": [], "detic": []}
        self._seen_scores: dict[str, tuple[int, int]] = {}
        #: Called with every ground truth a step sees (the demo's live view); its failure is logged, not raised.
        self.on_truth: Callable[[SimTruth], None] | None = None

    # -- lifecycle
    async def __aenter__(self) -> RealtimeSystem:
        plan = LaunchPlan(listen=self.listen, services=())
        bus = ZenohBus(zenoh_config(router_options(plan)), keys=Keys(), describe=self.listen)
        try:
            await bus.__aenter__()
        except Exception as exc:
            from common.launcher import _router_problem

            raise RouterUnavailable(_router_problem(self.listen, exc)) from None
        self.bus = bus
        self.instructions = CurrentInstruction(bus)
        self.estop = LatchedEStop(bus)
        bus.declare_token(bus.keys.health("eval", instance_id()))
        self.truth = bus.subscribe_queued(bus.keys.key(SIM_TRUTH), SimTruth.decode, depth=512)
        self.velocity = bus.subscribe_queued(bus.keys.cmd_velocity, Velocity.decode, depth=256)
        self.scores = {m: bus.subscribe_latest(bus.keys.key(f"scores/{m}"), Scores.decode) for m in ("clip", "detic")}
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            if self.bus is not None:
                self._instruct("")  # stop, whatever happens next
                await asyncio.sleep(0.2)
        finally:
            await self.procs.stop_all()
            if self.bus is not None:
                await self.bus.close()

    async def start_services(self) -> None:
        """Start clip, detic, fusion and base (the simulator starts with each run).

        The simulated robot's e-stop latch is kept beside the logs, never in the place a real robot's base
        keeps its own (``--estop-state``'s default): a simulation never starts a real robot engaged, nor
        the other way round; a later flag in the setup wins.
        """
        for name in SYSTEM:
            if name != "sim":
                extra = ("--estop-state", str(self.procs.log_dir / "estop.json")) if name == "base" else ()
                await self.procs.start(name, extra + self.setup.of(name))

    async def start_sim(self, seed: int) -> SimTruth:
        """(Re)start the simulator with ``seed``; returns its first truth."""
        await self.procs.stop("sim")
        await self._drain(self.truth)
        await self.procs.start("sim", self.setup.of("sim") + ("--seed", str(seed)))
        deadline = time.monotonic() + SIM_START_S
        while True:
            self.procs.check()
            try:
                got = await self.truth.next(timeout=0.5)
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise ServiceFailed(f"the simulator published no ground truth within {SIM_START_S:.0f} s") from None
                continue
            self.latest_truth = got.msg
            return got.msg

    # -- the bus side of an operator
    def _instruct(self, text: str, mode: str = "") -> Instruction:
        assert self.bus is not None
        self._ins_id = max(self._ins_id + 1, time.time_ns() // 1_000_000)
        ins = Instruction(id=self._ins_id, text=text, stamp_ns=time.time_ns(), mode=mode)
        self.bus.put(self.bus.keys.cmd_instruction, ins, Traffic.CONTROL)
        return ins

    def _set_estop(self, engaged: bool, reason: str) -> None:
        assert self.bus is not None
        self.bus.put(self.bus.keys.cmd_estop, EStop(time.time_ns(), engaged, reason), Traffic.CONTROL)

    @staticmethod
    async def _drain(sub: Any) -> list[Received[Any]]:
        """What a queued subscription holds now, without waiting for more."""
        out = []
        while True:
            try:
                out.append(await sub.next(timeout=0))
            except TimeoutError:
                return out

    async def warm_up(self, instruction: str, modes: Sequence[str] = ("clip", "detic")) -> float:
        """Load and warm the scorers with the robot held by the e-stop; returns the seconds it took."""
        t0 = time.monotonic()
        self._set_estop(True, "eval: warming up the scorers")
        ins = self._instruct(instruction)
        waiting = set(modes)
        deadline = t0 + self.startup_timeout_s
        while waiting:
            self.procs.check()
            if time.monotonic() > deadline:
                raise ServiceFailed(
                    f"no scores from {', '.join(sorted(waiting))} within {self.startup_timeout_s:.0f} s; see "
                    + ", ".join(str(self.procs.log_path(m)) for m in sorted(waiting))
                )
            await self._drain(self.truth)
            for m in list(waiting):
                got = self.scores[m].latest()
                if got is not None and got.msg.instruction_id == ins.id:
                    waiting.discard(m)
            await asyncio.sleep(0.1)
        self._instruct("")
        await asyncio.sleep(0.3)
        self._set_estop(False, "eval: scorers ready")
        await asyncio.sleep(0.3)
        self._warm = True
        return time.monotonic() - t0

    async def run(self, run: Run) -> list[StepResult]:
        """One run: a fresh simulator with the run's seed, then its steps in turn."""
        truth = await self.start_sim(run.seed)
        if not self._warm:
            await self.warm_up(run.steps[0].instruction)
            truth = await self.start_sim(run.seed)  # warm-up frames came from a world that was standing still anyway
        results = []
        for index, step in enumerate(run.steps):
            if truth.collided:
                results.append(not_run(step, run.mode, run.trial, index, (truth.x_m, truth.y_m, truth.yaw_rad)))
                continue
            result = await self.step(step, run, index)
            results.append(result)
            truth = self.latest_truth or truth
        self._instruct("")
        await self.procs.stop("sim")
        return results

    async def step(self, step: Step, run: Run, index: int) -> StepResult:
        """Give one instruction and follow the robot until the step ends."""
        assert self.latest_truth is not None
        await self._drain(self.velocity)
        start = self.latest_truth
        ins = self._instruct(step.instruction, run.mode)
        t0 = time.monotonic()
        watch = StepWatch(self.rule, 0.0)
        used = ("clip", "detic") if run.mode == "all" else (run.mode,)
        first_scores_ns: int | None = None
        trajectory = [(0.0, start.x_m, start.y_m, start.yaw_rad)]
        last = start
        end = ""
        while not end:
            self.procs.check()
            fresh_truth = False
            try:
                got = await self.truth.next(timeout=0.5)
                last, fresh_truth = got.msg, True
                self.latest_truth = last
            except TimeoutError:
                pass
            t = time.monotonic() - t0
            for m in used:
                got_scores = self.scores[m].latest()
                if got_scores is not None and self._seen_scores.get(m) != (
                    got_scores.msg.frame_seq,
                    got_scores.msg.stamp_ns,
                ):
                    self._seen_scores[m] = (got_scores.msg.frame_seq, got_scores.msg.stamp_ns)
                    self.compute_ms[m].append(got_scores.msg.compute_ms)
                    self.delay_ms[m].append((got_scores.msg.stamp_ns - got_scores.msg.frame_stamp_ns) / 1e6)
            if first_scores_ns is None:
                fresh = [self.scores[m].latest() for m in used]
                stamps = [g.msg.stamp_ns for g in fresh if g is not None and g.msg.instruction_id == ins.id]
                if stamps:
                    first_scores_ns = min(stamps)
            for v in await self._drain(self.velocity):
                watch.reason(v.msg.reason)
                if (
                    first_scores_ns is not None
                    and v.msg.reason in ANSWER_REASONS
                    and v.msg.stamp_ns >= first_scores_ns
                ):
                    watch.engage(t)
            if fresh_truth:
                trajectory.append((t, last.x_m, last.y_m, last.yaw_rad))
                if self.on_truth is not None:
                    try:
                        self.on_truth(last)
                    except Exception as exc:  # a viewer must not end the run
                        log.warning("live view failed, closing it: %s", exc)
                        self.on_truth = None
            end = watch.update(t, (last.x_m, last.y_m, last.yaw_rad), last.collided)
        final = ((last.x_m - step.target[0]) ** 2 + (last.y_m - step.target[1]) ** 2) ** 0.5
        start_error = ((start.x_m - step.target[0]) ** 2 + (start.y_m - step.target[1]) ** 2) ** 0.5
        return StepResult(
            instruction=step.instruction, mode=run.mode, trial=run.trial, step=index, start_error_m=start_error,
            final_error_m=final, success=final <= step.success_radius and not last.collided, collided=last.collided,
            time_s=watch.time_s, path_m=max(0.0, last.path_m - start.path_m), end=end, task=step.task, target=step.target,
            success_radius=step.success_radius, trajectory=trajectory,
        )  # fmt: skip

    async def run_all(self, runs: Sequence[Run], progress: Any = None) -> list[StepResult]:
        await self.start_services()
        out: list[StepResult] = []
        for i, r in enumerate(runs):
            out.extend(await self.run(r))
            if progress is not None:
                progress(i + 1, len(runs), out[-len(r.steps) :])
        return out
