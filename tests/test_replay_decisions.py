"""Replaying a recorded camera into live scorers and fusion makes the same decisions.

A simulated run (the simulator, the base bridge, CLIP and fusion, each its
own process over zenoh) is recorded with ``reflexnav record``; then only
``frames/equirect`` is replayed (``reflexnav replay --keys frames/equirect
--restamp``) into a fresh CLIP scorer and a fresh fusion on another router,
and fusion's chosen heading for every frame that produced a command in both
runs is compared.

What makes the decision a function of the frames alone:

* **the scorer**: a tiny randomly initialised open_clip model saved to disk
  (``tiny_clip``), with ``--fusion-mode clip``: its scores depend only on the
  pixels (the stand-ins would look up ``sim/truth``), and one modality means
  the command for a frame depends on that frame's scores only (in mode
  ``all`` it would also depend on which detic frame happened to be newest);
  ``--threads 1`` in both runs, so the float reductions run in the same order;
* **the instruction**: the replay gives the same text (a new id, as any
  operator would);
* **the stamps**: ``--restamp``, or every replayed score is older than
  fusion's ``stale_after_ms`` and every command is ``stale``;
* **the scan**: not replayed. Fusion computes the heading before its
  obstacle gate, and the gate only zeroes the linear part (rule 5 of
  services.fusion.controller): without a scan every moving command becomes
  ``blocked``, with the same ``heading_rad`` and ``angular_z_radps``. So the
  comparison is the heading and the turn rate, not the forward speed.

Tolerance: every matched frame must give the same heading to 1e-6 rad
(``AGREEMENT``, 100 %: the computation is deterministic given the pixels;
a mismatch means the replay changed the frame, the instruction or the
scores). Only frames scored in both runs count: a scorer takes the newest
frame when it is free, so on a loaded machine each run skips a few
different ones; at least ``MIN_MATCHED`` must match.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time

import pytest

from common.bus import Traffic
from common.instruction import CurrentInstruction
from common.messages import ANSWER_REASONS, Frame, Instruction, Scores, Velocity
from services.recorder.mcapio import read, summary
from tests.helpers import LineReader, Proc, endpoint, free_port, reflexnav_cli, router_bus, wait_for

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.models]

INSTRUCTION = "Go to the kitchen"
RECORD_S = 10.0
#: The share of matched frames whose heading must agree, and how close (rad).
AGREEMENT = 1.0
HEADING_TOL_RAD = 1e-6
MIN_MATCHED = 30
#: Warm-up frames the test sends itself before the replay: seqs no recorded frame has.
WARM_SEQ = 10**12


def decisions(velocities) -> dict[int, tuple[float, float]]:
    """frame_seq -> (heading_rad, angular_z_radps) of the first command fusion sent for that frame.

    A command at rest (``arrived``: the run's laser saw the goal in front, which the replay of frames alone
    does not carry) turns nothing, so its turn is the method's k·θ, what the replayed frame commands.
    """
    out: dict[int, tuple[float, float]] = {}
    for v in velocities:
        if v.reason in ANSWER_REASONS and v.frame_seq < WARM_SEQ:
            turn = v.angular_z_radps if v.reason != "arrived" else None
            out.setdefault(v.frame_seq, (v.heading_rad, turn))
    return out


async def drain(sub) -> list[Velocity]:
    """What a queued subscription holds now, without waiting for more."""
    out = []
    while True:
        try:
            out.append((await sub.next(timeout=0)).msg)
        except TimeoutError:
            return out


def start(name: str, port: int, *args: str) -> tuple[Proc, LineReader]:
    proc = Proc.service(name, port, *args)
    return proc, LineReader(proc)


async def test_replaying_the_camera_into_live_scorers_and_fusion_gives_the_same_headings(tmp_path, tiny_clip):
    clip_args = ("--clip-model", tiny_clip.name, "--clip-model-config", str(tiny_clip.config),
                 "--clip-pretrained", str(tiny_clip.checkpoint), "--threads", "1")  # fmt: skip
    # The method's per-frame heading (no heading filter): its decision is a function of the frame's scores alone,
    # so a replay must give it again whatever the ticks' timing; the filter's history would not.
    fusion_args = ("--fusion-mode", "clip", "--heading-smoothing", "0")
    run_port, replay_port = free_port(), free_port()
    out = tmp_path / "run.mcap"
    procs: list[tuple[Proc, LineReader]] = []
    try:
        async with router_bus(run_port) as bus, router_bus(replay_port) as bus2:
            # The routers hold the instruction, as reflexnav up does: a service that starts later asks for it.
            holders = (CurrentInstruction(bus), CurrentInstruction(bus2))
            # The replay's scorer and fusion load meanwhile, on their own router.
            procs += [start("clip", replay_port, *clip_args), start("fusion", replay_port, *fusion_args)]
            # The run: JPEG frames keep the recording small (the replay sends the very same bytes).
            procs += [
                start("sim", run_port, "--scene", "basic", "--encoding", "jpeg"),
                start("base", run_port, "--base", "ros1"),
                start("clip", run_port, *clip_args),
                start("fusion", run_port, *fusion_args),
            ]
            scores = bus.subscribe_latest(bus.keys.scores_clip, Scores.decode)
            ins = Instruction(id=time.time_ns() // 1_000_000, text=INSTRUCTION, stamp_ns=time.time_ns())
            bus.put(bus.keys.cmd_instruction, ins, Traffic.CONTROL)
            await wait_for(lambda: holders[0].current() == ins, 10.0, "the router holds the instruction")
            await wait_for(lambda: (got := scores.latest()) is not None and got.msg.instruction_id == ins.id, 90.0,
                           "the run's CLIP scores the instruction")  # fmt: skip
            rc, text, err = await reflexnav_cli("record", "--out", str(out), "--duration-s", str(RECORD_S),
                                      "--connect", endpoint(run_port))  # fmt: skip
            assert rc == 0, err
            for proc, _ in procs[2:]:
                proc.stop()
            recorded = summary(out)
            assert {"frames/equirect", "cmd/velocity", "scores/clip", "sensors/scan"} <= set(recorded), recorded
            original = decisions(Velocity.decode(r.payload) for r in read(out, "cmd/velocity"))

            # The replay: the same instruction text, then warm-up frames until fusion commands from a score.
            velocity = bus2.subscribe_queued(bus2.keys.cmd_velocity, Velocity.decode, depth=4096)
            ins2 = Instruction(id=ins.id + 1, text=INSTRUCTION, stamp_ns=time.time_ns())
            bus2.put(bus2.keys.cmd_instruction, ins2, Traffic.CONTROL)
            await wait_for(lambda: holders[1].current() == ins2, 10.0, "the replay's router holds the instruction")
            first = Frame.decode(next(r.payload for r in read(out, "frames/equirect")))
            warm = first.image()
            deadline = time.monotonic() + 60.0
            seq = WARM_SEQ
            while not any(v.reason in ANSWER_REASONS and v.frame_seq >= WARM_SEQ for v in await drain(velocity)):
                assert time.monotonic() < deadline, "the replay's CLIP and fusion never answered a warm-up frame"
                bus2.put(bus2.keys.frames_equirect, Frame.from_image(warm, seq=seq, stamp_ns=time.time_ns()))
                seq += 1
                await asyncio.sleep(0.2)
            rc, text, err = await reflexnav_cli("replay", str(out), "--keys", "frames/equirect", "--restamp",
                                      "--connect", endpoint(replay_port))  # fmt: skip
            assert rc == 0, err
            assert f"replayed {recorded['frames/equirect'][1]} messages on 1 keys" in text, text
            await asyncio.sleep(0.5)  # the last frame's score and command
            again = decisions(await drain(velocity))
    finally:
        for proc, _ in procs:
            proc.stop()
    matched = sorted(set(original) & set(again))
    same = [s for s in matched if abs(math.remainder(original[s][0] - again[s][0], math.tau)) <= HEADING_TOL_RAD
            and (None in (original[s][1], again[s][1]) or abs(original[s][1] - again[s][1]) <= HEADING_TOL_RAD)]  # fmt: skip
    headings = collections.Counter(round(original[s][0], 3) for s in matched)
    print(f"frames with a command: {len(original)} recorded, {len(again)} replayed, {len(matched)} in both; "
          f"same heading: {len(same)} ({len(same) / max(len(matched), 1):.1%}); distinct headings: {len(headings)}")  # fmt: skip
    assert len(matched) >= MIN_MATCHED, (len(original), len(again))
    assert len(headings) >= 2, "the run never changed its heading: a test of nothing"
    assert len(same) >= AGREEMENT * len(matched), [(s, original[s], again[s]) for s in matched if s not in same][:10]
