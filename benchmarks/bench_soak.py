"""Soak: the whole simulated system, as processes over zenoh, for 10 minutes.

    python -m benchmarks soak                      # 600 s (``--quick``: 60 s)
    python -m benchmarks.bench_soak --duration-s 60 [--scene advanced] [--out DIR]

The simulator and clip, detic (the stand-ins), fusion and base, each its
own process as a zenoh client of a router this process holds (the start-up
of ``reflexnav eval --realtime``: services.sim.realtime.RealtimeSystem),
warmed up, then given the scene's instructions in turn (``advanced``: the
paper's three, from wherever the last one ended, over and over; a step ends
when the robot has stood still for 2 s, after 30 s, or at a collision,
after which the simulator is restarted at the start). Meanwhile, every
:data:`SAMPLE_S` seconds, each service's resident memory (``VmRSS`` in
``/proc/<pid>/status``) and CPU use (utime + stime of ``/proc/<pid>/stat``,
in % of one core), and every key's arrivals at the router (a subscriber on
``**`` that counts samples without copying them).

Reported (table and ``results/soak.json``):

* per service: RSS after warm-up (median of the first three samples once
  :func:`settle_s` has passed) and at the end (median of the last three),
  the growth as the least-squares slope over every sample after the settle
  time, in MB/min, and whether it stayed within :data:`BOUND_MB_PER_MIN`;
  CPU % median and max over the samples;
* per key: the rate in each :data:`WINDOW_S` window, min and median
  (windows during a simulator restart left out);
* stalls: a key of :data:`FLOWING` silent for more than :data:`STALL_S`
  while it should flow (outside simulator restarts), with when and for how
  long; crashes: a service that exited (the soak ends there, with its log).

``router + monitor`` is this process: the zenoh router every sample passes
through, plus the bookkeeping.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.common import Row

DEFAULT_S = 600.0
QUICK_S = 60.0
SAMPLE_S = 5.0
WINDOW_S = 10.0
STALL_S = 1.0
#: Keys that flow all the time while the system runs (by the end of the key: any namespace).
FLOWING = (
    "frames/equirect", "sim/truth", "scores/clip", "scores/detic", "detections/detic", "cmd/velocity",
    "sensors/scan", "state/odom", "/cmd_vel", "/base_scan", "/odom",
)  # fmt: skip
#: The bound on RSS growth after warm-up, MB per minute, per service (and this process). From the figures of
#: the 10-minute soak in docs/eval.md ("Soak"): the simulator grew by 1.0 MB/min, every other process by
#: 0.3 MB/min or less; the bound leaves room for allocator drift and still catches a leak of one raw frame
#: (3 MB) every 90 s.
BOUND_MB_PER_MIN = 2.0
#: After a simulator restart, how long its keys may take to flow again (s).
RESTART_GRACE_S = 3.0


def settle_s(duration_s: float) -> float:
    """How long after warm-up before RSS counts as 'at start': caches and pools fill in the first minute."""
    return min(60.0, duration_s / 4)


def key_name(key: str) -> str:
    """A readable key: ``ros1 /cmd_vel`` for a zenoh-bridge-ros1 key (hex type / md5 / topic)."""
    from services.recorder.mcapio import ros1_type

    if ros1_type(key):
        return f"ros1 /{key.split('/', 2)[2]}"
    return key


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _proc_sample(pid: int) -> tuple[float, float] | None:
    """(RSS MB, CPU seconds so far) of ``pid``, or None when it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), 0)
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
    ticks = int(fields[11]) + int(fields[12])  # utime, stime
    return rss_kb / 1024.0, ticks / os.sysconf("SC_CLK_TCK")


@dataclass
class Series:
    """One process's samples: (t s since the soak's start, RSS MB, CPU % since the previous sample)."""

    pid: int
    samples: list[tuple[float, float, float]] = field(default_factory=list)
    _last: tuple[float, float] | None = None

    def add(self, t: float, rss_mb: float, cpu_s: float) -> None:
        cpu = math.nan
        if self._last is not None and t > self._last[0]:
            cpu = 100.0 * (cpu_s - self._last[1]) / (t - self._last[0])
        self._last = (t, cpu_s)
        self.samples.append((t, rss_mb, cpu))


class KeyTraffic:
    """Arrivals per key at the router: counts per window, and gaps longer than STALL_S."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.counts: dict[str, dict[int, int]] = {}
        self.last: dict[str, float] = {}
        self.gaps: list[tuple[str, float, float]] = []  # (key, silent from t, for s)

    def start(self) -> None:
        with self.lock:
            self.t0 = time.monotonic()
            self.counts.clear()
            self.last = {k: self.t0 for k in self.last}  # silence before the start is not a stall
            self.gaps.clear()

    def on_sample(self, sample: object) -> None:  # zenoh's thread: no payload copy, nothing slow
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        now = time.monotonic()
        with self.lock:
            t = now - self.t0
            per = self.counts.setdefault(key, {})
            w = int(t // WINDOW_S) if t >= 0 else -1
            per[w] = per.get(w, 0) + 1
            before = self.last.get(key)
            if before is not None and now - before > STALL_S and before >= self.t0:
                self.gaps.append((key, before - self.t0, now - before))
            self.last[key] = now

    def finish(self) -> float:
        """Close the books: trailing silences count as gaps; returns the soak's length (s)."""
        now = time.monotonic()
        with self.lock:
            for key, before in self.last.items():
                if now - before > STALL_S:
                    self.gaps.append((key, before - self.t0, now - before))
            return now - self.t0


@dataclass
class SoakResult:
    duration_s: float
    series: dict[str, list[Series]]
    traffic: KeyTraffic
    restarts: list[tuple[float, float]]
    steps: list[tuple[str, str, float, bool]]  # (instruction, end, time s, success)
    crashes: list[str]
    log_dir: Path
    #: The machine's 1-minute load average at every sample: what else ran beside the soak.
    load: list[float] = field(default_factory=list)


async def soak(duration_s: float, scene: str, log_dir: Path, say=print) -> SoakResult:
    from services.sim.experiment import EndRule, Run, Step, system_setup
    from services.sim.realtime import RealtimeSystem, ServiceFailed
    from services.sim.scene import load_scene

    sc = load_scene(scene)
    steps = [Step(t.instruction, t.target, t.success_radius, i) for i, t in enumerate(sc.tasks)]
    if not steps:
        raise SystemExit(f"soak: scene {scene} has no tasks to give")
    setup = system_setup(scene, perception="oracle")
    listen = free_endpoint()
    traffic = KeyTraffic()
    series: dict[str, list[Series]] = {}
    restarts: list[tuple[float, float]] = []
    results: list[tuple[str, str, float, bool]] = []
    crashes: list[str] = []
    load: list[float] = []
    stop = asyncio.Event()

    async with RealtimeSystem(setup, listen=listen, log_dir=log_dir, rule=EndRule(), startup_timeout_s=180.0) as rt:
        assert rt.bus is not None
        sub = rt.bus.session.declare_subscriber(rt.bus.keys.key("**"), traffic.on_sample)
        say(f"soak: starting the simulator ({scene}), clip, detic (stand-ins), fusion and base on {listen}; logs in {log_dir}")
        await rt.start_services()
        await rt.start_sim(0)
        took = await rt.warm_up(steps[0].instruction)
        say(f"soak: warm after {took:.1f} s; {duration_s:.0f} s of instructions in turn")
        traffic.start()
        t0 = traffic.t0

        def sample() -> None:
            t = time.monotonic() - t0
            procs = {name: p.pid for name, p in rt.procs.children.items() if p.returncode is None}
            procs["router + monitor"] = os.getpid()
            load.append(os.getloadavg()[0])
            for name, pid in procs.items():
                got = _proc_sample(pid)
                if got is None:
                    continue
                runs = series.setdefault(name, [])
                if not runs or runs[-1].pid != pid:
                    runs.append(Series(pid))
                runs[-1].add(t, *got)

        async def sampler() -> None:
            while not stop.is_set():
                sample()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), SAMPLE_S)

        sampling = asyncio.create_task(sampler())
        run = Run("all", 0, 0, tuple(steps))
        deadline = t0 + duration_s
        index = 0
        try:
            while time.monotonic() < deadline:
                step = steps[index % len(steps)]
                try:
                    result = await asyncio.wait_for(rt.step(step, run, index % len(steps)), deadline - time.monotonic())
                except TimeoutError:
                    break  # the soak's time is up mid-step
                results.append((step.instruction, result.end, result.time_s, result.success))
                say(f"soak: {time.monotonic() - t0:6.0f} s  {step.instruction!r}: {result.end} after {result.time_s:.1f} s"
                    + (", success" if result.success else ""))  # fmt: skip
                index += 1
                if result.collided:  # the simulator holds the robot where it touched: start again
                    begin = time.monotonic() - t0
                    await rt.start_sim(index)
                    restarts.append((begin, time.monotonic() - t0 + RESTART_GRACE_S))
                    index = 0
        except ServiceFailed as exc:
            crashes.append(str(exc))
            say(f"soak: a service failed: {exc}")
        finally:
            sample()
            stop.set()
            await sampling
            length = traffic.finish()
            sub.undeclare()
    return SoakResult(length, series, traffic, restarts, results, crashes, log_dir, load)


def _in_restart(t0: float, t1: float, restarts: list[tuple[float, float]]) -> bool:
    return any(t0 < end and t1 > begin for begin, end in restarts)


def analyse(res: SoakResult, bound_mb_per_min: float = BOUND_MB_PER_MIN) -> tuple[list[Row], list[str]]:
    """The figures as Rows, and the lines of the summary printed before the table."""
    import numpy as np

    rows: list[Row] = []
    lines: list[str] = []
    settle = settle_s(res.duration_s)
    held = True
    cores = os.cpu_count() or 0
    load_med = statistics.median(res.load) if res.load else math.nan
    load_max = max(res.load) if res.load else math.nan
    lines.append(f"soak of {res.duration_s:.0f} s on {cores} cores (load average median {load_med:.1f}, max {load_max:.1f}); "
                 f"RSS 'start' after {settle:.0f} s more; bound {bound_mb_per_min:g} MB/min")  # fmt: skip
    lines.append(f"  {'service':<17} {'RSS start':>10} {'RSS end':>9} {'growth':>12} {'bound':>6} {'CPU med':>8} {'CPU max':>8}  restarts")
    for name in sorted(res.series):
        runs = res.series[name]
        longest = max(runs, key=lambda s: len(s.samples))
        after = [(t, r) for t, r, _ in longest.samples if t >= settle]
        if len(after) < 3:
            after = [(t, r) for t, r, _ in longest.samples]
        ts = np.array([t for t, _ in after])
        rss = np.array([r for _, r in after])
        start = float(np.median(rss[:3]))
        end = float(np.median(rss[-3:]))
        slope = float(np.polyfit(ts / 60.0, rss, 1)[0]) if len(ts) >= 3 and np.ptp(ts) > 0 else math.nan
        ok = not (slope > bound_mb_per_min)
        held = held and ok
        cpus = [c for run in runs for _, _, c in run.samples if math.isfinite(c)]
        cpu_med = statistics.median(cpus) if cpus else math.nan
        cpu_max = max(cpus) if cpus else math.nan
        lines.append(f"  {name:<17} {start:8.1f}MB {end:7.1f}MB {slope:+8.2f}MB/min {'ok' if ok else 'OVER':>6} "
                     f"{cpu_med:7.1f}% {cpu_max:7.1f}%  {len(runs) - 1}")  # fmt: skip
        rows += [
            Row(f"{name}: RSS at start", start, "MB", f"median of 3 samples after {settle:.0f} s"),
            Row(f"{name}: RSS at end", end, "MB", "median of the last 3 samples"),
            Row(f"{name}: RSS growth", slope, "MB/min", f"least-squares slope; bound {bound_mb_per_min:g}: {'held' if ok else 'EXCEEDED'}"),
            Row(f"{name}: CPU median", cpu_med, "%", f"of one core, max {cpu_max:.0f}%"),
        ]
    whole = int(res.duration_s // WINDOW_S)
    lines.append(f"  {'key':<30} {'min Hz':>7} {'median Hz':>10}  ({WINDOW_S:g} s windows)")
    for key in sorted(res.traffic.counts, key=key_name):
        per = res.traffic.counts[key]
        rates = [per.get(w, 0) / WINDOW_S for w in range(whole)
                 if not _in_restart(w * WINDOW_S, (w + 1) * WINDOW_S, res.restarts)]  # fmt: skip
        if not rates:
            continue
        lo, med = min(rates), statistics.median(rates)
        lines.append(f"  {key_name(key):<30} {lo:7.1f} {med:10.1f}")
        rows.append(Row(f"rate {key_name(key)}", med, "Hz", f"median of {len(rates)} windows of {WINDOW_S:g} s; min {lo:.1f}"))
    stalls = [(k, t, gap) for k, t, gap in res.traffic.gaps
              if k.endswith(FLOWING) and not _in_restart(t, t + gap, res.restarts)]  # fmt: skip
    lines.append(f"  stalls (a flowing key silent > {STALL_S:g} s): {len(stalls)}")
    for k, t, gap in stalls[:20]:
        lines.append(f"    {key_name(k)} silent for {gap:.2f} s from t = {t:.1f} s")
    lines.append(f"  crashes: {len(res.crashes)}" + "".join(f"\n    {c}" for c in res.crashes))
    ends = [e for _, e, _, _ in res.steps]
    lines.append(f"  steps: {len(res.steps)} ({', '.join(f'{ends.count(e)} {e}' for e in sorted(set(ends)))}), "
                 f"{sum(s for *_, s in res.steps)} successes; simulator restarts after a collision: {len(res.restarts)}")  # fmt: skip
    lines.append(f"  RSS growth bound of {bound_mb_per_min:g} MB/min: {'HELD for every process' if held else 'EXCEEDED'}")
    rows += [
        Row("soak duration", res.duration_s, "s", f"{len(res.steps)} steps, {len(res.restarts)} simulator restarts"),
        Row("machine load average", load_med, "", f"median of the samples, max {load_max:.1f}, {cores} cores"),
        Row("stalls", float(len(stalls)), "count", f"flowing key silent > {STALL_S:g} s"),
        Row("crashes", float(len(res.crashes)), "count"),
        Row("RSS growth bound held", float(held), "bool", f"every process <= {bound_mb_per_min:g} MB/min"),
    ]
    return rows, lines


#: Not in a plain ``python -m benchmarks`` (ten minutes: run it by name).
IN_DEFAULT_RUN = False

def run(quick: bool, duration_s: float | None = None, scene: str = "advanced", out: Path | None = None) -> list[Row]:
    duration = duration_s if duration_s is not None else (QUICK_S if quick else DEFAULT_S)
    log_dir = out or Path(tempfile.mkdtemp(prefix="reflexnav-soak-"))
    res = asyncio.run(soak(duration, scene, log_dir))
    rows, lines = analyse(res)
    print("\n".join(lines))
    return rows


def main() -> int:
    from benchmarks.common import report

    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--duration-s", type=float, default=DEFAULT_S, help=f"how long (default {DEFAULT_S:.0f}; quick: {QUICK_S:.0f})")
    p.add_argument("--scene", default="advanced", help="whose tasks to give in turn (default: advanced)")
    p.add_argument("--out", type=Path, default=None, help="the services' logs (default: a new temporary folder)")
    a = p.parse_args()
    if not a.duration_s > 0:
        p.error("--duration-s must be positive")
    report("soak", run(False, a.duration_s, a.scene, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
