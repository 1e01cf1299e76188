"""Pipeline latency: from a frame's capture stamp to the robot command it caused, stage by stage, over zenoh.

The simulated system runs as processes over zenoh, exactly as ``reflexnav eval
--realtime`` starts it (:class:`services.sim.realtime.RealtimeSystem`,
:func:`services.sim.experiment.system_setup` on the ``basic`` scene): this
process holds the router; the simulator (frames, scan, the robot behind the
Fetch's ROS 1 bridge keys), clip, detic, fusion and base (``--base ros1``)
are its clients. Two perception variants, one after the other in the same
run:

* ``oracle``: the simulator's stand-ins (``--clip-backend oracle``, ``--detector oracle``);
* ``vit-s-32``: CLIP on open_clip's smallest architecture with random weights
  (``--clip-backend open_clip --clip-model ViT-S-32 --clip-pretrained random``,
  ``--device`` from ``REFLEXNAV_BENCH_DEVICE``, default ``cpu``;
  ``benchmarks/gpu.sh`` sets ``cuda``), with the oracle detector. On the
  CPU the scorer gets ``--threads 1``: with six processes on a small
  machine, torch's default (one thread per core) spins at its thread
  barriers while the other processes hold the cores: on the 2-core machine
  these figures come from, one ``score()`` (about 0.1 s alone) took up to
  4.6 s there, where one thread takes 0.17-0.25 s and leaves a core to the rest.

Each variant: the scorers are warmed up with the e-stop engaged
(:meth:`RealtimeSystem.warm_up`, which then releases it), the robot is told
"Go to the kitchen" and the window (25 s; ``--quick`` 8 s) starts 1 s later.

How it is observed. Every process is on this host, so every stamp is
``time.time_ns()`` on one clock. This process subscribes to ``**`` on the
router session and keeps, per sample, the *router's arrival time*: the
zenoh router puts an HLC timestamp (its system clock, taken in Rust as the
sample comes in, before any Python code runs) on every sample that has none,
and no process here sets its own. (This process copies each frame to read
its header; that counts in its CPU, not in any hop: a callback of the
router's own session does not hold up its forwarding, a 50 ms one left the
hop to a client at 0.2-0.6 ms.) A probe (this module with ``--probe``, a
zenoh client with shared memory on, as the services are) subscribes to
``**`` too and stamps each sample at the entry of its zenoh callback; the
sample carries the router's timestamp, so the probe's copy of a message is
matched to the router's exactly, and ``probe entry - router arrival`` is one
measured router -> subscriber hop for that very message. The probe measures
the hop a service's callback sees (its own Python takes the GIL there; a busy
service may take longer, which then counts in that service's wait).

A chain goes through one scorer, and there is one per ``Scores`` message of
the current instruction in the window: its frame (by ``frame_seq``), the
scores, fusion's first command after the scores reached it (its reason
``track`` or ``blocked``, its mode using that scorer; scores that newer ones
of the same scorer replaced before that tick are counted as superseded), and
the first message on the robot's ``cmd_vel`` key to reach the router after
the base received that command. (Per scorer, because a command carries only
the newest ``frame_seq`` of the scores it used, services/fusion/controller.py:
with CLIP slower than the detector, following commands by their
``frame_seq`` would only ever find the detector's chains. "Frame age at every
command" follows that ``frame_seq``: command stamp - capture of that frame.)
With t_r(x) the router's arrival time of message x and h(x) the probe's hop
for it, the stages are consecutive and add up to the end-to-end figure:

1. ``capture -> router`` = t_r(frame) - Frame.stamp_ns: the simulator's
   render (it stamps, then renders), the Frame (a copy of the image), the put
   (the copy into shared memory) and the hop to the router. The frame carries
   no publish stamp, so render and put are not split here; the direct chain
   times render and Frame alone.
2. ``frame router -> scorer`` = h(frame): the router -> subscriber hop of that frame (probe).
3. ``scorer wait`` = (Scores.stamp_ns - compute_ms) - (t_r(frame) + h(frame)):
   from the frame reaching the scorer to the scorer taking it: the
   callback's decode, the hand-off to the event loop, the rate cap
   (``max_rate_hz``), the previous frame still being scored.
4. ``scorer compute`` = Scores.compute_ms: decode (a view), the model, as the loop times it.
5. ``scores publish -> router`` = t_r(scores) - Scores.stamp_ns.
6. ``scores router -> fusion`` = h(scores).
7. ``fusion wait`` = Velocity.stamp_ns - (t_r(scores) + h(scores)): fusion
   ticks at 10 Hz and samples the newest scores; Velocity.stamp_ns is taken
   as the tick starts. (Scores published -> command is 5 + 6 + 7.)
8. ``velocity publish -> router`` = t_r(velocity) - Velocity.stamp_ns:
   fusion's controller step, the encode, the put and the hop.
9. ``velocity router -> base`` = h(velocity).
10. ``base -> robot cmd_vel at router`` = t_r(cmd_vel) - (t_r(velocity) +
    h(velocity)): the base's wait for its own 20 Hz tick, the gate, the ROS 1
    encode, the put and the hop back to the router.

The waits of 3, 7 and 10 are set by fixed-rate loops that run on their own
grids (the simulator's 10 Hz frames, fusion's 10 Hz ticks, the base's 20 Hz
ticks, each started by its own process): within a run their phases barely
move, so a run's p50 of such a wait is wherever that run's phase fell, from
0 to the period, and only the mean over runs is period / 2 (fusion 50 ms,
base 25 ms). Compare runs on the end-to-end figure and on the stages that
are not waits.

End-to-end = t_r(cmd_vel) - Frame.stamp_ns (the sum of 1-10); also capture ->
``cmd/velocity`` stamp (1-7). Transport = the hops: 2, 5, 6, 8, 9 (measured)
plus the two hops into the router that no stamp separates (the frame's, in
1, and the robot command's, in 10), each estimated by the probe's hop of the
same message in the other direction (same payload, same kind of link). The
bus's share = transport / end-to-end, per command, median.

The same chain with the bus replaced by direct calls, in this process
(as services/sim/fast.py builds the pieces): render the band
(``Renderer.render``, pixels and truth) -> ``Frame.from_image`` and its
``image()`` view -> each scorer's model side (``SectorModel.score``; the
stand-ins get the truth handed over, :class:`services.sim.truth.LocalTruth`)
-> the scorer loop's result-to-``Scores`` code (``_scores_message``) ->
fusion's :class:`ReflexController` -> the base's :class:`CommandGate`
(``on_command`` + ``tick``) and the ROS 1 Twist encode; each stage timed with
``perf_counter``. Its end-to-end figure, through clip and through detic, is
the sum of render, frame, that scorer's model and scores, fusion and base per
iteration; bus / direct is the bus chain's end-to-end p50 over the direct
chain's p50, through the same scorer. The direct chains run after both variants'
services have stopped, so they have the CPU to themselves: the ratio includes the
contention of six processes on one machine, which is part of what the bus
design costs here.

Also: CPU% (utime + stime from /proc/<pid>/stat over the window) and RSS
(VmRSS from /proc/<pid>/status, sampled every second, the largest) of each
service process, the router (this process) and the probe; the rate of every
key seen at the router (messages/s over the window); the probe's copy of a
frame out of zenoh (``to_bytes``).
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import Row

INSTRUCTION = "Go to the kitchen"
SCENE = "basic"
FRAMES = "frames/equirect"
VELOCITY = "cmd/velocity"
SCORES = ("scores/clip", "scores/detic")
SETTLE_S = 1.0
TAIL_S = 0.6


def _bench_device() -> str:
    return os.environ.get("REFLEXNAV_BENCH_DEVICE", "cpu") or "cpu"


def variants() -> dict[str, Any]:
    """The two perception variants as Setups (the services' own command lines)."""
    from services.sim.experiment import system_setup

    device = _bench_device()
    clip = ("--clip-backend", "open_clip", "--clip-model", "ViT-S-32", "--clip-pretrained", "random", "--device", device)
    if device == "cpu":  # one torch thread: see the module docstring
        clip += ("--threads", "1")
    return {
        "oracle": system_setup(SCENE, perception="oracle"),
        "vit-s-32": system_setup(SCENE, perception="models", extra={"clip": clip, "detic": ("--detector", "oracle")}),
    }


def _short_key(key: str) -> str:
    """A ROS 1 bridge key ``{hex}/{md5}/[chunk/]topic`` as ``ros1:[chunk/]topic``; others as they are."""
    parts = key.split("/")
    if len(parts) >= 3 and len(parts[1]) == 32 and all(c in "0123456789abcdef" for c in parts[0] + parts[1]):
        return "ros1:" + "/".join(parts[2:])
    return key


def _hlc_ns(sample: Any) -> int | None:
    ts = sample.timestamp
    return None if ts is None else int(ts.get_time_as_ntp64().as_nanos())


# -- the probe: a zenoh client beside the services --------------------------------------------
def role_probe(endpoint: str, out: str) -> None:
    """Stamp every sample at callback entry; on stdin's end write (key, router ns, entry ns, copied ns)."""
    import zenoh

    from common.zconfig import BusOptions, zenoh_config

    records: list[tuple[str, int, int, int]] = []
    lock = threading.Lock()

    def callback(sample: Any) -> None:
        entry = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload
        copied = 0
        if key.endswith(FRAMES):
            payload.to_bytes()  # what every subscriber does with a frame: the one copy out of zenoh
            copied = time.time_ns()
        hlc = _hlc_ns(sample)
        if hlc is not None:
            with lock:
                records.append((key, hlc, entry, copied))

    with zenoh.open(zenoh_config(BusOptions(mode="client", connect=(endpoint,), shm=True))) as session:
        session.declare_subscriber("**", callback)
        print("ready", flush=True)
        sys.stdin.read()
        with lock:
            Path(out).write_text(json.dumps(records))


class _Probe:
    def __init__(self, endpoint: str, out: Path) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_pipeline", "--probe", endpoint, "--out", str(out)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )  # fmt: skip

    async def ready(self) -> None:
        assert self.proc.stdout is not None
        line = await asyncio.to_thread(self.proc.stdout.readline)
        if line.strip() != b"ready":
            raise RuntimeError("the probe did not start")

    async def close(self) -> list[tuple[str, int, int, int]]:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        try:
            await asyncio.to_thread(self.proc.wait, 15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return []
        return [tuple(r) for r in json.loads(self.out.read_text())] if self.out.exists() else []


# -- the router side ---------------------------------------------------------------------------
@dataclass
class _Recorder:
    """What this process (the router) sees: every sample with its router arrival time, decoded later."""

    samples: list[tuple[str, int, int, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, sample: Any) -> None:
        entry = time.time_ns()
        key = str(sample.key_expr)
        hlc = _hlc_ns(sample)
        payload = sample.payload
        if key.endswith(FRAMES):
            from common.messages import peek_header

            body: Any = peek_header(payload.to_bytes())
        elif key.endswith(SCORES) or key.endswith(VELOCITY):
            body = payload.to_bytes()
        else:
            body = None
        with self.lock:
            self.samples.append((key, hlc if hlc is not None else entry, entry, body))


def _proc_cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def _proc_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


@dataclass
class BusRun:
    label: str
    window_s: float
    t_start: int
    t_end: int
    instruction_id: int
    samples: list[tuple[str, int, int, Any]]
    probe: list[tuple[str, int, int, int]]
    cpu_pct: dict[str, float]
    rss_mb: dict[str, float]
    start_s: float


async def bus_run(label: str, setup: Any, window_s: float, say: Any, log_dir: Path | None = None) -> BusRun:
    """The system of ``setup`` as processes, watched for ``window_s`` (services' logs under ``log_dir``, or dropped)."""
    from services.sim.evaluate import free_endpoint
    from services.sim.realtime import RealtimeSystem

    listen = free_endpoint()
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        logs = log_dir if log_dir is not None else Path(tmp) / "logs"
        async with RealtimeSystem(setup, listen=listen, log_dir=logs, say=say) as system:
            t0 = time.monotonic()
            await system.start_services()
            await system.start_sim(seed=0)
            probe = _Probe(listen, Path(tmp) / "probe.json")
            await probe.ready()
            warm = await system.warm_up(INSTRUCTION)
            start_s = time.monotonic() - t0
            say(f"{label}: services up in {start_s:.1f} s (scorers warm after {warm:.1f} s)")
            recorder = _Recorder()
            assert system.bus is not None
            sub = system.bus.session.declare_subscriber("**", recorder.callback)
            ins = system._instruct(INSTRUCTION)
            await asyncio.sleep(SETTLE_S)
            pids = {name: proc.pid for name, proc in system.procs.children.items()}
            pids["router (bench)"] = os.getpid()
            pids["probe"] = probe.proc.pid
            cpu0 = {n: _proc_cpu_s(p) for n, p in pids.items()}
            rss: dict[str, list[float]] = {n: [] for n in pids}
            t_start, w0 = time.time_ns(), time.monotonic()
            while time.monotonic() - w0 < window_s:
                system.procs.check()
                for n, p in pids.items():
                    r = _proc_rss_mb(p)
                    if r is not None:
                        rss[n].append(r)
                await RealtimeSystem._drain(system.truth)  # keep its queue from overflowing while we watch
                await RealtimeSystem._drain(system.velocity)
                await asyncio.sleep(min(1.0, max(0.05, window_s - (time.monotonic() - w0))))
            wall = time.monotonic() - w0
            t_end = time.time_ns()
            cpu1 = {n: _proc_cpu_s(p) for n, p in pids.items()}
            await asyncio.sleep(TAIL_S)  # the last commands' robot messages
            sub.undeclare()
            records = await probe.close()
            system._instruct("")
            cpu = {n: 100.0 * (cpu1[n] - cpu0[n]) / wall for n in pids if cpu0[n] is not None and cpu1[n] is not None}
    with recorder.lock:
        samples = list(recorder.samples)
    return BusRun(label, wall, t_start, t_end, ins.id, samples, records, cpu,
                  {n: max(v) for n, v in rss.items() if v}, start_s)  # fmt: skip


# -- analysis ----------------------------------------------------------------------------------
def _pct(values: list[float]) -> tuple[float, float, float, int]:
    if not values:
        return (float("nan"),) * 3 + (0,)  # type: ignore[return-value]
    a = np.asarray(values, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return float(p50), float(p90), float(p99), len(values)


STAGES = (
    ("capture -> router", "render, Frame, put (shm copy) and the hop: the frame has no publish stamp"),
    ("frame router -> scorer", "probe's hop of the same frame"),
    ("scorer wait", "frame at scorer -> scorer takes it (decode, loop hand-off, rate cap, busy)"),
    ("scorer compute", "Scores.compute_ms"),
    ("scores publish -> router", "t_router(scores) - Scores.stamp_ns"),
    ("scores router -> fusion", "probe's hop of the same scores"),
    ("fusion wait", "scores at fusion -> Velocity.stamp_ns (10 Hz tick)"),
    ("velocity publish -> router", "controller step, encode, put, hop"),
    ("velocity router -> base", "probe's hop of the same command"),
    ("base -> robot cmd_vel at router", "base's 20 Hz tick, gate, ROS 1 encode, put, hop"),
)


@dataclass
class Chain:
    """The chains through one scorer: per stage, and the figures derived from them (ms)."""

    stages: dict[str, list[float]] = field(default_factory=lambda: {name: [] for name, _ in STAGES})
    e2e: list[float] = field(default_factory=list)
    to_velocity: list[float] = field(default_factory=list)
    transport_measured: list[float] = field(default_factory=list)
    transport: list[float] = field(default_factory=list)
    share: list[float] = field(default_factory=list)
    #: Scores of the window not followed: superseded before fusion's next tick, unused (stale, fallback), unmatched.
    skipped: dict[str, int] = field(default_factory=lambda: {"superseded": 0, "unused": 0, "unmatched": 0})
    #: Every scores message of the window, followed or not: its compute_ms, and capture -> published (ms).
    compute_all: list[float] = field(default_factory=list)
    age_at_publish: list[float] = field(default_factory=list)


@dataclass
class Analysis:
    chains: dict[str, Chain]
    every_command_age: list[float]
    commands: int
    rates: dict[str, float]
    frame_copy_ms: list[float]
    #: The probe's router -> subscriber hop of every message of each key in the window (ms).
    hops: dict[str, list[float]]


def analyse(run: BusRun) -> Analysis:
    """The chains of the window (module docstring): one per scores message, through its scorer."""
    from common.messages import ANSWER_REASONS, Scores, Velocity

    probe_hop: dict[tuple[str, int], float] = {}
    hops_by_key: dict[str, list[float]] = {}
    frame_copy: list[float] = []
    for key, hlc, entry, copied in run.probe:
        probe_hop[(key, hlc)] = (entry - hlc) / 1e6
        if run.t_start <= hlc <= run.t_end:
            hops_by_key.setdefault(_short_key(key), []).append((entry - hlc) / 1e6)
            if copied:
                frame_copy.append((copied - entry) / 1e6)
    med = {k: float(np.median(v)) for k, v in hops_by_key.items() if v}

    def hop(key: str, t_r: int) -> float:
        """The probe's hop of this very message (or, if the probe missed it, the key's median)."""
        got = probe_hop.get((key, t_r))
        return got if got is not None else med.get(_short_key(key), 0.0)

    frames: dict[int, tuple[int, int, str]] = {}  # seq -> (capture, router, key)
    scores: dict[str, list[tuple[int, str, Scores]]] = {"clip": [], "detic": []}  # (router, key, msg)
    velocities: list[tuple[int, int, str, Velocity]] = []  # (stamp, router, key, msg)
    cmd_vel: list[tuple[int, str]] = []
    counts: dict[str, int] = {}
    for key, t_r, _entry, body in run.samples:
        if run.t_start <= t_r <= run.t_end:
            counts[_short_key(key)] = counts.get(_short_key(key), 0) + 1
        if key.endswith(FRAMES) and isinstance(body, dict):
            frames[int(body["seq"])] = (int(body["stamp_ns"]), t_r, key)
        elif key.endswith(SCORES) and body is not None:
            msg = Scores.decode(body)
            if msg.instruction_id == run.instruction_id:
                scores[key.rsplit("/", 1)[-1]].append((t_r, key, msg))
        elif key.endswith(VELOCITY) and body is not None:
            v = Velocity.decode(body)
            velocities.append((v.stamp_ns, t_r, key, v))
        elif key.endswith("/cmd_vel"):
            cmd_vel.append((t_r, key))
    velocities.sort(key=lambda x: x[0])
    v_stamps = [x[0] for x in velocities]
    cmd_vel.sort()
    cmd_times = [t for t, _ in cmd_vel]

    ages, commands = [], 0
    for stamp, _t_rv, _vkey, v in velocities:
        if v.reason in ANSWER_REASONS and run.t_start <= stamp <= run.t_end:
            commands += 1
            if v.frame_seq in frames:
                ages.append((stamp - frames[v.frame_seq][0]) / 1e6)

    chains: dict[str, Chain] = {}
    for scorer, got in scores.items():
        chain = chains[scorer] = Chain()
        got.sort(key=lambda x: x[0])
        at_fusion_all = [t_rs + hop(skey, t_rs) * 1e6 for t_rs, skey, _ in got]
        for j, (t_rs, skey, s) in enumerate(got):
            if run.t_start <= t_rs <= run.t_end:
                chain.compute_all.append(s.compute_ms)
                chain.age_at_publish.append((s.stamp_ns - s.frame_stamp_ns) / 1e6)
            frame = frames.get(s.frame_seq)
            if frame is None or not run.t_start <= frame[0] <= run.t_end:
                if frame is None and run.t_start <= t_rs <= run.t_end:
                    chain.skipped["unmatched"] += 1
                continue
            at_fusion = at_fusion_all[j]
            i = bisect.bisect_left(v_stamps, at_fusion)  # fusion's first tick after the scores arrived
            if i >= len(velocities):
                chain.skipped["unmatched"] += 1
                continue
            stamp, t_rv, vkey, v = velocities[i]
            if j + 1 < len(got) and at_fusion_all[j + 1] <= stamp:
                chain.skipped["superseded"] += 1  # newer scores of this scorer came before that tick
                continue
            if v.reason not in ANSWER_REASONS or v.mode not in ("all", scorer, f"all:{scorer}"):
                chain.skipped["unused"] += 1
                continue
            capture, t_rf, fkey = frame
            h_f, h_s, h_v = hop(fkey, t_rf), hop(skey, t_rs), hop(vkey, t_rv)
            at_base = t_rv + h_v * 1e6
            k = bisect.bisect_right(cmd_times, at_base)  # the base's first robot command after it got the velocity
            if k >= len(cmd_vel):
                chain.skipped["unmatched"] += 1
                continue
            t_rc, ckey = cmd_vel[k]
            values = {
                "capture -> router": (t_rf - capture) / 1e6,
                "frame router -> scorer": h_f,
                "scorer wait": (s.stamp_ns - s.compute_ms * 1e6 - (t_rf + h_f * 1e6)) / 1e6,
                "scorer compute": s.compute_ms,
                "scores publish -> router": (t_rs - s.stamp_ns) / 1e6,
                "scores router -> fusion": h_s,
                "fusion wait": (stamp - at_fusion) / 1e6,
                "velocity publish -> router": (t_rv - stamp) / 1e6,
                "velocity router -> base": h_v,
                "base -> robot cmd_vel at router": (t_rc - at_base) / 1e6,
            }
            for name, value in values.items():
                chain.stages[name].append(value)
            total = (t_rc - capture) / 1e6
            measured = h_f + values["scores publish -> router"] + h_s + values["velocity publish -> router"] + h_v
            h_c = hop(ckey, t_rc)  # its router -> probe hop stands for its base -> router hop
            chain.e2e.append(total)
            chain.to_velocity.append((stamp - capture) / 1e6)
            chain.transport_measured.append(measured)
            chain.transport.append(measured + h_f + h_c)  # + the hops into the router of the frame and of cmd_vel
            chain.share.append((measured + h_f + h_c) / total)
    span_s = (run.t_end - run.t_start) / 1e9
    return Analysis(chains, ages, commands, {k: n / span_s for k, n in sorted(counts.items())}, frame_copy, hops_by_key)


# -- the direct chain --------------------------------------------------------------------------
DIRECT_STAGES = ("render", "frame", "clip model", "clip scores", "detic model", "detic scores", "fusion", "base")


def direct_chain(setup: Any, n: int, warmup: int = 3) -> dict[str, list[float]]:
    """The chain in this process, no bus (see the module docstring): ms per stage per iteration."""
    from common.bus import Received
    from common.log import RateLimitedLog
    from common.messages import Frame, Instruction
    from common.scorer import ScorerStats, _scores_message
    from common.sectors import sector_yaws
    from services.base.ros import Ros1Codec, SensorPose
    from services.base.safety import ZERO, CommandGate
    from services.fusion.controller import ReflexController
    from services.sim import render
    from services.sim.fast import Perception
    from services.sim.rosio import encode_scan

    perception = Perception(setup)
    sim, fusion, base = setup.settings("sim"), setup.settings("fusion"), setup.settings("base")
    world = sim.world()
    renderer = render.renderer(world.scene, world.band_width, world.band_height)
    controller = ReflexController(fusion.control())
    gate = CommandGate(base.limits())
    codec = Ros1Codec()
    laser_pose = SensorPose(base.laser_x_m, base.laser_y_m, base.laser_yaw_rad)
    ins = Instruction(id=1, text=INSTRUCTION, stamp_ns=time.time_ns())
    models = {"clip": perception.clip, "detic": perception.detic}
    yaws = {
        "clip": tuple(sector_yaws(perception.clip_settings.n_split).tolist()),
        "detic": tuple(sector_yaws(perception.detic_settings.n_split).tolist()),
    }
    for m in models.values():
        m.prepare(INSTRUCTION)
    warn, stats = RateLimitedLog(logging.getLogger("bench.pipeline")), ScorerStats()
    scan_msg = world.scan()
    x, y, yaw = world.pose
    out: dict[str, list[float]] = {s: [] for s in DIRECT_STAGES}
    clock = time.perf_counter
    for i in range(warmup + n):
        pose = (x, y, yaw + 0.41 * i)
        now = time.time_ns()
        scan = codec.decode_scan(encode_scan(codec, scan_msg, seq=i, stamp_ns=now), now_ns=now, pose=laser_pose,
                                 stamp_from=base.stamp_from)  # fmt: skip
        t: dict[str, float] = {}
        c0 = clock()
        stamp = time.time_ns()
        rgb, truth = renderer.render(pose)
        c1 = clock()
        frame = Frame.from_image(rgb, seq=i, stamp_ns=stamp, encoding=sim.encoding, jpeg_quality=sim.jpeg_quality,
                                 source=f"sim:{world.scene.name}")  # fmt: skip
        band = frame.image()
        c2 = clock()
        t["render"], t["frame"] = (c1 - c0) * 1e3, (c2 - c1) * 1e3
        perception.truth.attach(band, truth)
        got = {}
        for name, model in models.items():
            a = clock()
            result = model.score([band])[0]
            b = clock()
            msg = _scores_message(model.name, frame, ins, yaws[name], result, (b - a) * 1e3, time.time_ns(), warn, stats)
            c = clock()
            assert msg is not None, f"{name} produced no scores"
            got[name] = Received(f"scores/{name}", msg, time.time_ns())
            t[f"{name} model"], t[f"{name} scores"] = (b - a) * 1e3, (c - b) * 1e3
        a = clock()
        decision = controller.step(time.time_ns(), ins, got["clip"], got["detic"], Received("sensors/scan", scan, now), False)
        b = clock()
        gate.on_command(decision.velocity, time.monotonic_ns())
        twist = gate.tick(time.monotonic_ns())
        codec.encode_twist(twist if twist is not None else ZERO)
        c = clock()
        t["fusion"], t["base"] = (b - a) * 1e3, (c - b) * 1e3
        if i >= warmup:
            for s in DIRECT_STAGES:
                out[s].append(t[s])
    return out


def _direct_via(d: dict[str, list[float]], scorer: str) -> list[float]:
    parts = ("render", "frame", f"{scorer} model", f"{scorer} scores", "fusion", "base")
    return [sum(d[p][i] for p in parts) for i in range(len(d["render"]))]


# -- rows --------------------------------------------------------------------------------------
def rows_of(label: str, note: str, run: BusRun, an: Analysis, direct: dict[str, list[float]]) -> list[Row]:
    rows: list[Row] = []

    def triple(pre: str, name: str, values: list[float], what: str) -> None:
        p50, p90, p99, n = _pct(values)
        rows.append(Row(f"{pre} {name} p50", p50, "ms", f"{what}; n={n}"))
        rows.append(Row(f"{pre} {name} p90", p90, "ms", ""))
        rows.append(Row(f"{pre} {name} p99", p99, "ms", ""))

    rows.append(Row(f"[{label}] commands (track/blocked) in the window", an.commands, "cmds", f"{note}; {run.window_s:.0f} s"))
    rows.append(Row(f"[{label}] services started and scorers warm", run.start_s, "s", "RealtimeSystem: start, first truth, warm-up"))
    direct_p50 = {}
    for scorer in ("clip", "detic"):
        ch, pre = an.chains[scorer], f"[{label}/{scorer}]"
        skipped = ", ".join(f"{n} {why}" for why, n in ch.skipped.items())
        rows.append(Row(f"{pre} chains", len(ch.e2e), "chains", f"one per {scorer} scores in the window; not followed: {skipped}"))
        triple(pre, "every scores: compute_ms", ch.compute_all, "all scores of the window, followed or not")
        triple(pre, "every scores: capture -> published", ch.age_at_publish, "Scores.stamp_ns - frame_stamp_ns; fusion drops it at 1000")
        triple(pre, "end-to-end capture -> robot cmd_vel", ch.e2e, "stages 1-10 (module docstring)")
        triple(pre, "capture -> cmd/velocity stamp", ch.to_velocity, "stages 1-7")
        for i, (name, what) in enumerate(STAGES, 1):
            triple(pre, f"{i:2d} {name}", ch.stages[name], what)
        triple(pre, "transport, measured hops", ch.transport_measured, "stages 2, 5, 6, 8, 9")
        triple(pre, "transport incl. estimated hops into the router", ch.transport, "+ the frame's and cmd_vel's hop into the router, estimated")
        rows.append(Row(f"{pre} bus share: transport / end-to-end", _pct(ch.share)[0], "x", "per chain, median"))
        direct_p50[scorer] = _pct(_direct_via(direct, scorer))[0]
        rows.append(Row(f"{pre} direct chain p50", direct_p50[scorer], "ms",
                        f"render + frame + {scorer} model + scores + fusion + base, in-process; n={len(direct['render'])}"))  # fmt: skip
        rows.append(Row(f"{pre} bus / direct chain", _pct(ch.e2e)[0] / direct_p50[scorer], "x", "end-to-end p50 / direct p50; same run"))
    pre = f"[{label}]"
    triple(pre, "frame age at every command", an.every_command_age, "cmd/velocity stamp - capture of the frame_seq it carries")
    for s in DIRECT_STAGES:
        rows.append(Row(f"{pre} direct: {s} p50", _pct(direct[s])[0], "ms", "in-process, perf_counter"))
    for name in sorted(run.cpu_pct):
        rows.append(Row(f"{pre} CPU {name}", run.cpu_pct[name], "%", "of one core, over the window"))
    for name in sorted(run.rss_mb):
        rows.append(Row(f"{pre} RSS {name}", run.rss_mb[name], "MB", "largest VmRSS sampled each second"))
    for key, rate in an.rates.items():
        rows.append(Row(f"{pre} rate {key}", rate, "msg/s", "at the router"))
    for key in sorted(an.hops):
        p = _pct(an.hops[key])
        rows.append(Row(f"{pre} hop router -> subscriber {key} p50", p[0], "ms", f"the probe's; p90 {p[1]:.2f}, p99 {p[2]:.2f}; n={p[3]}"))
    p = _pct(an.frame_copy_ms)
    rows.append(Row(f"{pre} frame to_bytes in a subscriber p50", p[0], "ms", f"the probe's copy out of zenoh; p90 {p[1]:.2f}"))
    return rows


async def _measure(quick: bool, say: Any) -> list[Row]:
    window = 8.0 if quick else 25.0
    n_direct = 8 if quick else 30
    rows: list[Row] = []
    device = _bench_device()
    notes = {"oracle": "stand-in perception (oracle CLIP and detector)",
             "vit-s-32": f"open_clip ViT-S-32 random weights on {device}, oracle detector"}  # fmt: skip
    runs = {}
    for label, setup in variants().items():  # both bus runs first: this process loads no model before them
        runs[label] = run = await bus_run(label, setup, window, say)
        an = analyse(run)
        say(f"{label}: {an.commands} commands, {' and '.join(f'{len(c.e2e)} via {m}' for m, c in an.chains.items())}")
    for label, setup in variants().items():
        say(f"{label}: the direct chain")
        direct = await asyncio.to_thread(direct_chain, setup, n_direct)
        rows += rows_of(label, notes[label], runs[label], analyse(runs[label]), direct)
    return rows


def run(quick: bool = False) -> list[Row]:
    def say(line: str) -> None:
        print(f"pipeline: {line}", file=sys.stderr, flush=True)

    return asyncio.run(_measure(quick, say))


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--probe", metavar="ENDPOINT", help="run as the probe, a client of ENDPOINT")
    parser.add_argument("--out", help="--probe: where to write what it saw")
    args = parser.parse_args()
    if args.probe:
        role_probe(args.probe, args.out)
    else:
        from benchmarks.common import report

        report("pipeline", run(quick=True))
