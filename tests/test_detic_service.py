"""The Detic service as a subprocess over real zenoh (loopback), with real model code.

``python -m services.detic`` runs against an in-test router with the tiny
random OWL-ViT folder and the real all-MiniLM-L6-v2: frames in, scores and
detections out for the current instruction, a new instruction used from the
next frame on, the empty instruction stopping it, frames it cannot use
(garbage, wrong sizes) survived, and a model it cannot load ending it at
start with a message that says how to provide the model.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import msgpack
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("sentence_transformers")

from common.bus import Traffic  # noqa: E402
from common.messages import Detections, Frame, Instruction, Scores  # noqa: E402
from services.detic.vocabulary import lvis_v1  # noqa: E402
from tests.helpers import (  # noqa: E402
    LineReader,
    Proc,
    band_frame,
    endpoint,
    free_port,
    hold_instruction,
    put_until,
    router_bus,
    score_from,
    stop_and_check,
    wait_for,
)

pytestmark = [pytest.mark.zenoh, pytest.mark.models, pytest.mark.slow]

W, H = 2000, 500
START_TIMEOUT_S = 90.0  # imports and model loads on a shared 2-core machine
STOP_WINDOW_S = 1.5  # how long frames are sent, and no score may come, under the stop instruction


OFFLINE = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}


def detic_service(port: int, *args: str) -> Proc:
    """The detic service on the CPU, offline, at up to 50 Hz, with ``args`` (the detector and its model)."""
    return Proc.service("detic", port, *args, "--device", "cpu", "--max-rate-hz", "50", env=OFFLINE)


@pytest.mark.timeout(240)
async def test_frames_in_scores_out_new_instruction_and_bad_frames(tiny_owlvit):
    port = free_port()
    async with router_bus(port) as bus:
        keys = bus.keys
        scores = bus.subscribe_queued(keys.scores_detic, Scores.decode, depth=256)
        detections = bus.subscribe_queued(keys.detections_detic, Detections.decode, depth=256)
        proc = detic_service(port, "--owlvit-model", str(tiny_owlvit), "--threads", "1")
        out = LineReader(proc)
        try:
            seq = 0

            def next_frame(**size: int) -> Frame:
                nonlocal seq
                seq += 1
                return band_frame(seq, **size)

            # 1. Instruction 1, then frames until the first score: it names that frame and instruction.
            first = Instruction(id=1, text="Please look at the microwave oven", stamp_ns=time.time_ns())
            sent: set[int] = set()

            def put_instruction_and_frame() -> None:
                bus.put(keys.cmd_instruction, first, Traffic.CONTROL)
                f = next_frame()
                sent.add(f.seq)
                bus.put(keys.frames_equirect, f)

            got = await put_until(put_instruction_and_frame, lambda: scores.next(), timeout=START_TIMEOUT_S)
            s = got.msg
            assert s.frame_seq in sent and s.instruction_id == 1 and s.model.startswith("owlvit:")
            assert s.n == 8 and len(s.sentences) == 8 and all(0.0 <= a <= 1.0 for a in s.normalized)
            det = (await detections.next(timeout=10.0)).msg  # published with the score, for the same frame
            assert det.frame_seq == s.frame_seq and len(det.labels) == len(det.boxes_xyxy) == len(det.scores) > 0
            assert set(det.labels) <= set(lvis_v1().names) and all(0.0 <= c <= 1.0 for c in det.scores)
            for x0, y0, x1, y1 in det.boxes_xyxy:  # band pixels: x0 on the circle, x1 past W across the seam
                assert 0.0 <= x0 < W and x0 <= x1 <= x0 + H and 0.0 <= y0 <= y1 <= H

            # 2. Instruction 2: once the service holds it, every frame after is scored for it.
            await hold_instruction(bus, Instruction(id=2, text="Go to the sofa", stamp_ns=time.time_ns()), "detic")
            boundary = seq + 1

            async def score_after_boundary() -> Scores:
                while True:
                    got = await scores.next()
                    if got.msg.frame_seq >= boundary:
                        return got.msg
                    assert got.msg.instruction_id in (1, 2, 4)

            s = await put_until(lambda: bus.put(keys.frames_equirect, next_frame()), score_after_boundary, 30.0)
            assert s.instruction_id == 2

            # 3. The empty instruction means stop: frames that come while it holds are not scored.
            await hold_instruction(bus, Instruction(id=3, text="", stamp_ns=time.time_ns()), "detic")
            stop_from = seq + 1
            window_end = time.monotonic() + STOP_WINDOW_S
            stopped = []
            while time.monotonic() < window_end:  # an absence can only be watched for a while
                bus.put(keys.frames_equirect, next_frame())
                try:
                    stopped.append(await scores.next(timeout=0.05))
                except TimeoutError:
                    pass
            assert all(got.msg.frame_seq < stop_from and got.msg.instruction_id == 2 for got in stopped), [
                (got.msg.frame_seq, got.msg.instruction_id) for got in stopped
            ]

            # ... and the next instruction is scored again, from its first frame on.
            await hold_instruction(bus, Instruction(id=4, text="Find the toilet", stamp_ns=time.time_ns()), "detic")
            boundary = seq + 1
            s = await put_until(lambda: bus.put(keys.frames_equirect, next_frame()), score_after_boundary, 30.0)
            assert s.instruction_id == 4

            # 4. Garbage and frames it cannot use: dropped or declined, the service lives on.
            bus.put(keys.frames_equirect, b"\xff not msgpack")
            bus.put(keys.frames_equirect, msgpack.packb({"v": 1, "seq": 9, "stamp_ns": 1, "width": W, "height": H,
                                                        "encoding": "rgb8", "data": b"short"}))  # fmt: skip
            bus.put(keys.frames_equirect, next_frame(width=8, height=4))
            await wait_for(lambda: out.has("frame skipped by the model"), 30.0, "the too-small frame declined as a skip")
            other = next_frame(width=320, height=80)  # another size, still a band: scored
            bus.put(keys.frames_equirect, other)

            s = await asyncio.wait_for(score_from(scores, other.seq), 30.0)
            assert s.frame_seq == other.seq and s.instruction_id == 4
            last = await put_until(
                lambda: bus.put(keys.frames_equirect, next_frame()), lambda: score_from(scores, other.seq + 1), 30.0
            )
            assert last.instruction_id == 4 and proc.alive()
            assert out.has("dropped invalid payload")
        finally:
            await stop_and_check(proc, out)


@pytest.mark.timeout(180)
async def test_a_model_it_cannot_load_ends_the_service_at_start_with_how_to_provide_it(tmp_path):
    # A local folder that is not there is refused with the settings, before any bus is reached.
    missing = subprocess.run(
        [sys.executable, "-m", "services.detic", "--owlvit-model", str(tmp_path / "no-such-model"), "--connect", endpoint(free_port())],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 2 and "--owlvit-model: no such folder" in missing.stderr
    # A folder without a model: the load fails, and the service says how to provide one.
    empty = tmp_path / "empty-model"
    empty.mkdir()
    port = free_port()
    async with router_bus(port):
        proc = Proc.service(
            "detic",
            port,
            "--owlvit-model", str(empty),
            "--device", "cpu",
            env={"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"},
        )  # fmt: skip
        try:
            await wait_for(lambda: not proc.alive(), START_TIMEOUT_S, "the service gave up")
        finally:
            proc.stop()
    text = proc.output()
    assert proc.popen.returncode == 2, text[-3000:]  # EXIT_NO_MODEL
    assert "cannot start" in text and "--owlvit-model DIR" in text and "HF_HOME" in text
