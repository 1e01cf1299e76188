"""The e-stop survives a restart of the whole robot: the base keeps its latch in a file.

Pure: what :class:`common.estop.EStopFile` restores from each kind of file.
Subprocess: the base over real zenoh engaged, then the router and the base
both gone at once (no holder left to answer), then back: the robot gets
nothing but zeros until the operator releases; and a place the base cannot
write stops it with one line and exit status 2.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

from common.bus import Traffic
from common.estop import STATE_VERSION, EStopFile, EStopStateError, LatchedEStop, default_state_path
from common.messages import EStop, Velocity
from tests.helpers import Proc, RosSide, free_port, router_bus, wait_alive, wait_for

TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES = "67656f6d657472795f6d7367732f5477697374/9f195f881246fdfa2798d1d3eebca84a/*/cmd_vel"


def test_default_place_follows_xdg_and_the_namespace():
    env = {"XDG_STATE_HOME": "/var/lib/x"}
    assert default_state_path("", env) == Path("/var/lib/x/reflexnav/estop.json")
    assert default_state_path("fleet/fetch1", env) == Path("/var/lib/x/reflexnav/estop-fleet_fetch1.json")
    assert default_state_path("", {}) == Path.home() / ".local" / "state" / "reflexnav" / "estop.json"


def test_restore_engaged_when_the_file_says_so_or_cannot_be_read(tmp_path: Path):
    now = time.time_ns()
    f = EStopFile(tmp_path / "estop.json")
    assert f.restore(now)[0] is None  # no file: a first start, released
    f.save(EStop(now - 10**9, True, "operator"))
    state, why = f.restore(now)
    assert state is not None and state.engaged and state.stamp_ns == now and "operator" in state.reason, why
    f.save(EStop(now, False, "released"))
    assert f.restore(now)[0] is None
    assert json.loads(f.path.read_text()) == {"v": STATE_VERSION, "engaged": False, "stamp_ns": now, "reason": "released"}
    for garbled in (b"", b"{", b"[]", b'{"v": 1}', b'{"v": 1, "engaged": "no"}', b'{"v": 99, "engaged": false}', b"\xff" * 9):
        f.path.write_bytes(garbled)
        state, why = f.restore(now)
        assert state is not None and state.engaged, (garbled, why)
    f.path.unlink()
    f.path.mkdir()  # a folder in its place: unreadable as a file
    state, why = f.restore(now)
    assert state is not None and state.engaged and "unreadable" in why


def test_an_unwritable_place_is_refused(tmp_path: Path):
    with pytest.raises(EStopStateError, match="/proc/reflexnav/estop.json: cannot write there \\(No such file"):
        EStopFile("/proc/reflexnav/estop.json").check_writable()
    EStopFile(tmp_path / "a" / "b" / "estop.json").check_writable()  # folders are made


def test_the_base_says_so_in_one_line_when_it_cannot_keep_its_latch():
    port = free_port()
    base = Proc.service("base", port, "--estop-state", "/proc/reflexnav/estop.json")
    assert base.wait(30.0) == 2
    out = base.output()
    assert "Traceback" not in out and "estop_state: /proc/reflexnav/estop.json: cannot write there" in out, out


@pytest.mark.zenoh
@pytest.mark.slow
async def test_an_engaged_estop_survives_a_restart_of_router_and_base(tmp_path: Path):
    state = tmp_path / "estop.json"
    port = free_port()
    ros = RosSide()
    cmd = Velocity(time.time_ns(), 0.2, 0.0, 0.1, reason="track")

    def start_base() -> Proc:
        return Proc.service("base", port, "--base", "ros1", "--estop-state", str(state),
                            "--max-linear-accel-mps2", "100", "--max-angular-accel-radps2", "100")  # fmt: skip

    async def moving(bus, after: float, what: str):
        t0 = time.monotonic()
        while True:  # fusion's command, until the robot moves
            bus.put(bus.keys.cmd_velocity, Velocity(time.time_ns(), 0.2, 0.0, 0.1, reason="track"), Traffic.CONTROL)
            try:
                return await ros.first(after, lambda s: not s.zero, what, timeout=0.1)
            except TimeoutError:
                assert time.monotonic() - t0 < 15.0, f"never: {what}"

    # The robot before: the base drives, then the operator engages and the base writes it down.
    async with router_bus(port) as bus:
        holder = LatchedEStop(bus)  # the router's own holder, as `reflexnav up` keeps it
        bus.tap(TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES, ros.on_payload)
        base = start_base()
        try:
            await wait_alive(bus, "base", base)
            await moving(bus, 0.0, "driving before the e-stop")
            engage = EStop(time.time_ns(), True, "operator")
            bus.put(bus.keys.cmd_estop, engage, Traffic.CONTROL)
            await wait_for(lambda: state.exists() and json.loads(state.read_text())["engaged"], 10.0, "the latch on disk")
            assert holder.engaged
        finally:
            base.stop()  # the whole robot goes down: router (below), base; no holder is left anywhere
    # The robot after: a new router with no holder, a new base; fusion commands at once.
    async with router_bus(port) as bus:
        bus.tap(TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES, ros.on_payload)
        base = start_base()
        try:
            await wait_alive(bus, "base", base)
            t_back = time.monotonic()
            await ros.first(t_back, lambda s: s.zero, "the base holding zero after the restart")
            t_cmd = time.monotonic()
            while time.monotonic() - t_cmd < 1.5:  # an observed window: commands flow, the base is live
                bus.put(bus.keys.cmd_velocity, cmd, Traffic.CONTROL)
                await asyncio.sleep(0.05)
            after = ros.since(t_back)
            assert len(after) >= 10 and all(s.zero for s in after), after
            confirmed = await bus.query(bus.keys.held_by("base", "estop"), EStop.decode, 1.0)
            assert [c.msg.engaged for c in confirmed] == [True], confirmed
            release = EStop(time.time_ns(), False, "operator")
            bus.put(bus.keys.cmd_estop, release, Traffic.CONTROL)
            t_release = time.monotonic()
            await moving(bus, t_release, "driving after the operator's release")
            await wait_for(lambda: not json.loads(state.read_text())["engaged"], 5.0, "the release on disk")
        finally:
            base.stop()
    out = base.output()
    assert "Traceback" not in out and "still engaged" in out, out
