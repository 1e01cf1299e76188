"""The CLIP service as a subprocess over real zenoh (loopback), with real model code.

``python -m services.clip`` runs against an in-test router with a tiny random
open_clip model written to disk by the test (``--clip-model-config`` +
``--clip-pretrained FILE``, the path users take with their own weights):
frames in, scores out for the current instruction, a new instruction used
from the next frame on, frames it cannot use survived; with ``--namespace
'*'`` two robots answered under their own namespaces; and weights that are
not there end it at start with status 2 and a message saying how to
provide them.
"""

from __future__ import annotations

import asyncio
import time

import msgpack
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("open_clip")

from common.bus import Traffic  # noqa: E402
from common.keys import Keys  # noqa: E402
from common.messages import Frame, Instruction, Scores  # noqa: E402
from common.sectors import sector_yaws  # noqa: E402
from services.clip.offline import SavedClip  # noqa: E402
from tests.helpers import (  # noqa: E402
    LineReader,
    Proc,
    band_frame,
    free_port,
    hold_instruction,
    put_until,
    router_bus,
    score_from,
    stop_and_check,
    wait_for,
)

pytestmark = [pytest.mark.zenoh, pytest.mark.models, pytest.mark.slow]

W, H, N = 2000, 500, 8
START_TIMEOUT_S = 90.0  # torch import and model load on a shared 2-core machine
OFFLINE = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}


def clip_service(port: int, tiny_clip: SavedClip, *extra: str) -> Proc:
    return Proc.service(
        "clip",
        port,
        "--clip-model", tiny_clip.name,
        "--clip-model-config", str(tiny_clip.config),
        "--clip-pretrained", str(tiny_clip.checkpoint),
        "--device", "cpu",
        "--threads", "1",
        "--max-rate-hz", "50",
        *extra,
        env=OFFLINE,
    )  # fmt: skip


@pytest.mark.timeout(240)
async def test_frames_in_scores_out_new_instruction_and_bad_frames(tiny_clip):
    port = free_port()
    async with router_bus(port) as bus:
        keys = bus.keys
        scores = bus.subscribe_queued(keys.scores_clip, Scores.decode, depth=256)
        proc = clip_service(port, tiny_clip)
        out = LineReader(proc)
        try:
            seq = 0

            def next_frame(**kw) -> Frame:
                nonlocal seq
                seq += 1
                return band_frame(seq, **kw)

            # 1. Instruction 1, then frames until the first score: it names that frame and instruction.
            first = Instruction(id=1, text="Go to the kitchen", stamp_ns=time.time_ns())
            sent: set[int] = set()

            def put_instruction_and_frame() -> None:
                bus.put(keys.cmd_instruction, first, Traffic.CONTROL)
                f = next_frame()
                sent.add(f.seq)
                bus.put(keys.frames_equirect, f)

            got = await put_until(put_instruction_and_frame, lambda: scores.next(), timeout=START_TIMEOUT_S)
            s = got.msg
            assert s.frame_seq in sent and s.instruction_id == 1
            assert s.model == "open_clip:tiny-clip/tiny-clip.pt" and s.n == N and s.sentences == ()
            assert np.allclose(s.sector_yaw_rad, sector_yaws(N))
            assert all(0.1 - 1e-9 <= a <= 1.0 for a in s.normalized) and max(s.normalized) == 1.0, (s.similarity, s.normalized)
            assert all(-1.0 <= x <= 1.0 for x in s.similarity) and s.compute_ms > 0
            assert out.has("model loaded") and out.has("input=32x32")

            # 2. Instruction 2: once the service holds it, every frame after is scored for it.
            await hold_instruction(bus, Instruction(id=2, text="Find the red sofa", stamp_ns=time.time_ns()), "clip")
            boundary = seq + 1

            async def score_after_boundary() -> Scores:
                while True:
                    got = await scores.next()
                    if got.msg.frame_seq >= boundary:
                        return got.msg
                    assert got.msg.instruction_id in (1, 2)

            s = await put_until(lambda: bus.put(keys.frames_equirect, next_frame()), score_after_boundary, 30.0)
            assert s.instruction_id == 2

            # 3. Garbage and frames it cannot use: dropped or skipped, the service lives on.
            bus.put(keys.frames_equirect, b"\xff not msgpack")
            bus.put(keys.frames_equirect, msgpack.packb({"v": 1, "seq": 999, "stamp_ns": 1, "width": W, "height": H,
                                                        "encoding": "rgb8", "data": b"short"}))  # fmt: skip
            await wait_for(lambda: out.has("dropped invalid payload"), 30.0, "the garbage dropped")
            bus.put(keys.frames_equirect, next_frame(width=4, height=2))  # narrower than n_split columns
            await wait_for(lambda: out.has("narrower than n_split"), 30.0, "the too-narrow frame skipped")
            liar = next_frame(width=64, height=16, encoding="jpeg")  # a JPEG whose header claims another size
            bus.put(keys.frames_equirect, Frame(seq=liar.seq, stamp_ns=liar.stamp_ns, width=W, height=H,
                                                encoding="jpeg", data=liar.data))  # fmt: skip
            await wait_for(lambda: out.has("does not decode"), 30.0, "the lying JPEG skipped")
            other = next_frame(width=640, height=160, encoding="jpeg")  # another size, still a band: scored
            bus.put(keys.frames_equirect, other)
            s = await asyncio.wait_for(score_from(scores, other.seq), 30.0)
            assert s.frame_seq == other.seq and s.instruction_id == 2
            last = await put_until(
                lambda: bus.put(keys.frames_equirect, next_frame()), lambda: score_from(scores, other.seq + 1), 30.0
            )
            assert last.instruction_id == 2 and proc.alive()
        finally:
            await stop_and_check(proc, out)


@pytest.mark.timeout(240)
async def test_one_process_answers_every_robot_under_its_own_namespace(tiny_clip):
    port = free_port()
    robots = {"r1": Instruction(id=11, text="Go to the kitchen", stamp_ns=time.time_ns()),
              "r2": Instruction(id=22, text="Find the sofa", stamp_ns=time.time_ns())}  # fmt: skip
    async with router_bus(port) as bus:
        subs = {ns: bus.subscribe_queued(Keys(ns).scores_clip, Scores.decode, depth=256) for ns in robots}
        proc = clip_service(port, tiny_clip, "--namespace", "*")
        out = LineReader(proc)
        try:
            sent: dict[str, set[int]] = {ns: set() for ns in robots}
            seq = 0

            def put_both() -> None:
                nonlocal seq
                for ns, ins in robots.items():
                    seq += 1
                    bus.put(Keys(ns).cmd_instruction, ins, Traffic.CONTROL)
                    bus.put(Keys(ns).frames_equirect, band_frame(seq))
                    sent[ns].add(seq)

            async def both_answered() -> dict[str, Scores]:
                return {ns: (await subs[ns].next()).msg for ns in robots}

            got = await put_until(put_both, both_answered, timeout=START_TIMEOUT_S)
            for ns, s in got.items():
                assert s.instruction_id == robots[ns].id and s.frame_seq in sent[ns], ns
            # and again, now that both are running: still each under its own namespace
            boundary = seq + 1
            put_both()
            for ns, sub in subs.items():
                s = await asyncio.wait_for(score_from(sub, boundary), 30.0)
                assert s.instruction_id == robots[ns].id and s.frame_seq in sent[ns], ns
        finally:
            await stop_and_check(proc, out)


@pytest.mark.timeout(180)
async def test_weights_that_are_not_there_end_the_service_with_status_2_and_how_to_provide_them(tiny_clip, tmp_path):
    # A local file that does not exist: refused while parsing the settings, before anything loads.
    missing = Proc.service("clip", free_port(), "--clip-pretrained", str(tmp_path / "ViT-B-32.bin"), env=OFFLINE)
    assert missing.wait(60) == 2
    text = missing.output()
    assert "no such file or folder" in text and str(tmp_path / "ViT-B-32.bin") in text
    assert "--clip-pretrained /path/to" in text and "HF_HUB_OFFLINE=1" in text

    # A hub tag with nothing cached and no network: found out when the model loads.
    port = free_port()
    async with router_bus(port):
        offline = Proc.service(
            "clip", port, "--clip-pretrained", "openai", "--clip-cache-dir", str(tmp_path / "empty-cache"),
            "--device", "cpu", env=OFFLINE,
        )  # fmt: skip
        try:
            assert offline.wait(START_TIMEOUT_S) == 2
        finally:
            offline.stop()
        text = offline.output()
    assert "cannot load the CLIP model" in text and "without network access" in text
    assert "timm/vit_base_patch32_clip_224.openai" in text and "Traceback" not in text


async def test_an_unreachable_hub_is_asked_once_not_retried_for_a_minute(tmp_path):
    """No network and weights named by hub tag, not cached: one quick probe, then the hint and exit 2 (no retries)."""
    closed = free_port()  # nothing listens: the probe is refused at once
    port = free_port()
    env = {"HF_HUB_OFFLINE": "0", "TRANSFORMERS_OFFLINE": "0", "HF_ENDPOINT": f"http://127.0.0.1:{closed}",
           "HF_HOME": str(tmp_path / "hf")}  # fmt: skip
    async with router_bus(port):
        t0 = time.monotonic()
        proc = Proc.service("clip", port, "--clip-pretrained", "openai", env=env)
        rc = await asyncio.to_thread(proc.wait, 120.0)
        took = time.monotonic() - t0
    out = proc.output()
    assert rc == 2, out
    assert "the model hub cannot be reached: loading weights from the local cache only" in out, out
    assert "cannot load the CLIP model" in out and "Traceback" not in out, out
    print(f"\nunreachable hub to exit 2: {took:.1f} s")
