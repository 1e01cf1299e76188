"""The secured link for real on loopback: TLS, mutual TLS and the robot router's access-control list.

Certificates come from ``scripts/gen-certs.sh`` (into tmp_path), the router is
``reflexnav router`` with the shipped ``deploy/zenoh/robot-router.json5``, and
every session uses its shipped client config from ``deploy/zenoh/``; only the
endpoints and the certificate paths are overridden (``--connect``, ``--cfg``).
What is checked:

* two sessions exchange messages over mTLS through the ACL router;
* a session without a valid certificate (none, one from another CA, a key
  that does not match, plain TCP) cannot connect;
* nobody but fusion moves the robot: the real base bridge (``--base ros1``,
  its own certificate) runs as a subprocess, a stand-in zenoh-bridge-ros1
  (CN ``ros-bridge``) reads the robot's ``cmd_vel`` key, and while only rogues
  command (``camera``, the operator and a valid-CA ``rogue`` on
  ``cmd/velocity``; everyone but the base with a raw Twist on the ``cmd_vel``
  key) the robot side sees nothing but zeros; then fusion's commands, and
  only those, get through;
* only the operator's e-stop counts: a release from anyone else is ignored
  (the base stays engaged), the operator's engage holds the robot still and
  its release frees it; only the operator's instruction is taken; strangers
  cannot answer the late joiners' queries on either key;
* an oversize payload (200 MB) is dropped by the router, 3 MB bands and
  13.5 MB raw fisheye frames pass, and the sender's link survives.

Denials are silent in zenoh (a denied put vanishes), so every "nothing
arrives" is bounded by a later message that does arrive, or by an observed
window on a robot side that is shown to be live.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.bus import BusUnavailable, Traffic, ZenohBus
from common.keys import Keys
from common.messages import EStop, Instruction, Scan, Velocity
from common.zconfig import BusOptions, zenoh_config
from tests.helpers import REPO, LineReader, Proc, RosSide, free_port, reflexnav_cli, wait_alive, wait_for

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

if shutil.which("openssl") is None:
    pytest.skip("openssl is not installed: scripts/gen-certs.sh needs it to make the test certificates", allow_module_level=True)

DEPLOY = REPO / "deploy" / "zenoh"
GEN_CERTS = REPO / "scripts" / "gen-certs.sh"
IDENTITIES = ("router", "camera", "fusion", "base", "clip", "detic", "operator", "ros-bridge")
#: The shipped client config of each identity; a rogue borrows the camera's file with its own certificate.
CONFIG_OF = {
    "camera": "robot-camera.json5",
    "fusion": "robot-fusion.json5",
    "base": "robot-base.json5",
    "ros-bridge": "robot-ros-bridge.json5",
    "clip": "gpu-clip.json5",
    "detic": "gpu-detic.json5",
    "operator": "operator-client.json5",
    "rogue": "robot-camera.json5",
    "health": "health-client.json5",
}
MAX_MESSAGE_BYTES = 16 * 1024 * 1024

TWIST = "67656f6d657472795f6d7367732f5477697374/9f195f881246fdfa2798d1d3eebca84a"
#: The robot's /cmd_vel as zenoh-bridge-ros1 subscribes it, in both of its key forms.
CMD_VEL_KEYS_AS_THE_BRIDGE_SUBSCRIBES = (f"{TWIST}/cmd_vel", f"{TWIST}/*/cmd_vel")
#: Where a rogue would put a raw Twist: both forms, the second as the base publishes it (--ros1-bridge-namespace '*').
CMD_VEL_KEYS = (f"{TWIST}/cmd_vel", f"{TWIST}/reflexnav/cmd_vel")
#: The robot's /base_scan as zenoh-bridge-ros1 1.0.0-rc.1 publishes it (sensor_msgs/LaserScan).
SCAN_KEY_AS_THE_BRIDGE_PUBLISHES = "73656e736f725f6d7367732f4c617365725363616e/90c7ef2dc6895d81024acba2ac42f369/base_scan"
CMD_TIMEOUT_S = 0.4


# -- certificates and configs --------------------------------------------------------------------


@dataclass(frozen=True)
class Certs:
    good: Path  # the deployment's CA: every identity, and a valid-CA "rogue"
    other: Path  # another CA, with its own "fusion" and "operator"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    root = tmp_path_factory.mktemp("certs")
    good, other = root / "good", root / "other"
    for args in (["--out", str(good)], ["--out", str(good), "--identity", "rogue", "--identity", "health"],
                 ["--out", str(other), "--identity", "fusion", "--identity", "operator"]):  # fmt: skip
        done = subprocess.run(["bash", str(GEN_CERTS), *args], capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 0, done.stdout + done.stderr
    return Certs(good, other)


def tls_cfg(ca_dir: Path, cert_dir: Path | None, cn: str | None, *, listen: bool = False) -> tuple[str, ...]:
    """``--cfg`` overrides pointing the TLS paths at the test's certificates (``cn=None``: no certificate)."""
    side = "listen" if listen else "connect"
    items = [f'transport/link/tls/root_ca_certificate:"{ca_dir / "ca.pem"}"']
    if cn is None:
        items += [f"transport/link/tls/{side}_certificate:null", f"transport/link/tls/{side}_private_key:null"]
    else:
        assert cert_dir is not None
        items += [
            f'transport/link/tls/{side}_certificate:"{cert_dir / f"{cn}.pem"}"',
            f'transport/link/tls/{side}_private_key:"{cert_dir / f"{cn}.key"}"',
        ]
    return tuple(items)


def tls_endpoint(port: int) -> str:
    return f"tls/127.0.0.1:{port}"


def client_options(port: int, cfg: tuple[str, ...], config: str = "robot-camera.json5", endpoint: str | None = None) -> BusOptions:
    return BusOptions(mode="client", connect=(endpoint or tls_endpoint(port),), config_file=str(DEPLOY / config), cfg=cfg)


def bus_as(certs: Certs, port: int, cn: str, *, cert_dir: Path | None = None, ca_dir: Path | None = None) -> ZenohBus:
    """A client session with ``cn``'s shipped config and certificate (from ``cert_dir``, default the good CA)."""
    cert_dir = cert_dir or certs.good
    opts = client_options(port, tls_cfg(ca_dir or certs.good, cert_dir, cn), CONFIG_OF[cn])
    return ZenohBus(zenoh_config(opts), keys=Keys(), describe=f"{cn}@{tls_endpoint(port)}")


def cli_flags(certs: Certs, port: int, cn: str) -> list[str]:
    flags = ["--zenoh-config", str(DEPLOY / CONFIG_OF[cn]), "--connect", tls_endpoint(port)]
    for item in tls_cfg(certs.good, certs.good, cn):
        flags += ["--cfg", item]
    return flags


async def reflexnav_as(certs: Certs, port: int, cn: str, *args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "common.cli", *args, *cli_flags(certs, port, cn), cwd=REPO,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )  # fmt: skip
    out, _ = await asyncio.wait_for(proc.communicate(), 30.0)
    return proc.returncode, out.decode(errors="replace")


# -- the robot's router ---------------------------------------------------------------------------


@dataclass
class Router:
    port: int
    proc: Proc
    out: LineReader


def start_router(certs: Certs, cn: str = "router") -> Router:
    """``reflexnav router`` with the shipped robot-router.json5 on a free loopback port, presenting ``cn``'s certificate."""
    port = free_port()
    cfg = [a for item in tls_cfg(certs.good, certs.good, cn, listen=True) for a in ("--cfg", item)]
    proc = Proc([sys.executable, "-m", "common.cli", "router", "--zenoh-config", str(DEPLOY / "robot-router.json5"),
                 "--listen", tls_endpoint(port), *cfg])  # fmt: skip
    out = LineReader(proc)
    deadline = time.monotonic() + 20.0
    while not out.has("router up"):
        assert proc.alive(), f"the router exited:\n{out.text()}"
        assert time.monotonic() < deadline, f"the router never came up:\n{out.text()}"
        time.sleep(0.02)
    return Router(port, proc, out)


@pytest.fixture(scope="module")
def router(certs: Certs):
    router = start_router(certs)
    yield router
    router.proc.stop()
    assert "Traceback" not in router.out.text(), router.out.text()


# -- the robot side of the ROS bridge -------------------------------------------------------------


def laser_scan_payload(ranges_m: float) -> bytes:
    from services.base.ros import LASER_SCAN, Ros1Codec

    codec = Ros1Codec()
    t = codec.types.types
    now = time.time_ns()
    msg = t[LASER_SCAN](
        header=t["std_msgs/msg/Header"](seq=0, stamp=t["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9),
                                        frame_id="laser_link"),
        angle_min=-1.9, angle_max=1.9, angle_increment=1.9, time_increment=0.0, scan_time=1 / 15, range_min=0.05,
        range_max=25.0, ranges=np.full(3, ranges_m, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32),
    )  # fmt: skip
    return codec.serialize(msg, LASER_SCAN)


def raw_twist(vx: float) -> bytes:
    from services.base.ros import Ros1Codec
    from services.base.safety import Twist

    return Ros1Codec().encode_twist(Twist(vx, 0.0, 0.0))


async def repeat(every_s: float, *actions) -> None:
    """Run every action each ``every_s`` until cancelled (the commanders)."""
    while True:
        for action in actions:
            action()
        await asyncio.sleep(every_s)


@contextlib.asynccontextmanager
async def running(*coros):
    tasks = [asyncio.create_task(c) for c in coros]
    try:
        yield
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task


# -- tests -----------------------------------------------------------------------------------------


def openssl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30, check=False)


def test_gen_certs_makes_one_certificate_per_identity(certs: Certs):
    for cn in IDENTITIES:
        pem = certs.good / f"{cn}.pem"
        text = openssl("x509", "-in", str(pem), "-noout", "-text").stdout
        assert f"CN = {cn}" in text and "NIST CURVE: P-256" in text, text
        if cn == "router":  # the one server certificate, with the robot's names
            assert "DNS:localhost" in text and "IP Address:127.0.0.1" in text, text
            assert re.search(r"Extended Key Usage: *\n *TLS Web Server Authentication\n", text), text
        else:  # client-only, no names: no client's key can pose as the router
            assert "Subject Alternative Name" not in text, text
            assert re.search(r"Extended Key Usage: *\n *TLS Web Client Authentication\n", text), text
        assert (certs.good / f"{cn}.key").stat().st_mode & 0o077 == 0  # private keys are the owner's only
    assert certs.good.stat().st_mode & 0o077 == 0  # and so is their folder
    verify = openssl("verify", "-CAfile", str(certs.good / "ca.pem"), *(str(certs.good / f"{cn}.pem") for cn in IDENTITIES))
    assert verify.returncode == 0, verify.stdout + verify.stderr
    other = openssl("verify", "-CAfile", str(certs.good / "ca.pem"), str(certs.other / "fusion.pem"))
    assert other.returncode != 0  # another CA's certificate is not ours
    if (REPO / ".git").exists() and shutil.which("git"):
        ignored = subprocess.run(["git", "check-ignore", "-q", "deploy/certs/ca.key"], cwd=REPO, check=False)
        assert ignored.returncode == 0, "deploy/certs/ must be git-ignored"


def test_gen_certs_reissues_a_key_owner_only_whatever_the_old_file_mode(tmp_path: Path):
    out = tmp_path / "certs"
    for _ in range(2):
        done = subprocess.run(["bash", str(GEN_CERTS), "--out", str(out), "--identity", "clip"],
                              capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        (out / "clip.key").chmod(0o644)  # as a copy between hosts may leave it
        (out / "ca.key").chmod(0o644)
    done = subprocess.run(["bash", str(GEN_CERTS), "--out", str(out), "--identity", "clip"],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert (out / "clip.key").stat().st_mode & 0o077 == 0
    assert (out / "ca.key").stat().st_mode & 0o077 == 0
    assert out.stat().st_mode & 0o077 == 0


def test_shipped_configs_are_secured():
    import json

    import zenoh

    def get(conf, key):
        return json.loads(conf.get_json(key))

    router = zenoh.Config.from_file(str(DEPLOY / "robot-router.json5"))
    assert get(router, "mode") == "router"
    assert get(router, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert get(router, "transport/link/tls/enable_mtls") is True
    acl = get(router, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert 3000 * 1500 * 3 + 512 <= get(router, "transport/link/rx/max_message_size") <= MAX_MESSAGE_BYTES
    assert get(router, "transport/shared_memory/enabled") is False  # nothing bypasses the cap by reference
    for cn, name in CONFIG_OF.items():
        if cn == "rogue":
            continue
        conf = zenoh.Config.from_file(str(DEPLOY / name))
        assert get(conf, "mode") == "client", name
        assert all(ep.startswith("tls/") for ep in get(conf, "connect/endpoints")), name
        assert get(conf, "transport/link/tls/enable_mtls") is True, name
        assert get(conf, "transport/link/tls/connect_certificate") == f"deploy/certs/{cn}.pem", name
        assert get(conf, "transport/link/rx/max_message_size") <= MAX_MESSAGE_BYTES, name


async def test_no_valid_certificate_no_session(certs: Certs, router: Router):
    port = router.port
    refused = {
        "no certificate": tls_cfg(certs.good, None, None),
        "a certificate from another CA": tls_cfg(certs.good, certs.other, "fusion"),
        "trusting another CA only": tls_cfg(certs.other, certs.other, "fusion"),
        "a key that is not the certificate's": tls_cfg(certs.good, certs.good, "fusion")[:2]
        + (f'transport/link/tls/connect_private_key:"{certs.good / "operator.key"}"',),
    }
    timings = {}
    for what, cfg in refused.items():
        t0 = time.monotonic()
        with pytest.raises(BusUnavailable):
            async with ZenohBus(zenoh_config(client_options(port, cfg, "robot-fusion.json5")), keys=Keys()):
                pass
        timings[what] = time.monotonic() - t0
    # Plain TCP to the TLS listener, with a valid certificate at hand: refused, and the message says why.
    with pytest.raises(BusUnavailable, match="is not a plain tcp zenoh router: a secured router takes only tls/"):
        opts = client_options(port, tls_cfg(certs.good, certs.good, "fusion"), "robot-fusion.json5", f"tcp/127.0.0.1:{port}")
        async with ZenohBus(zenoh_config(opts), keys=Keys()):
            pass
    rc, out, err = await reflexnav_cli("status", "--connect", f"tcp/127.0.0.1:{port}", "--duration-s", "0.1")
    assert rc == 2 and "secured router takes only tls/" in err and "is `reflexnav up`" not in err, err
    # The same config with the right certificate connects (the refusals above were about the certificate).
    async with bus_as(certs, port, "fusion") as bus:
        assert list(bus.session.info.routers_zid())
    print("\nrefused in (s):", {k: round(v, 3) for k, v in timings.items()})
    assert max(timings.values()) < 5.0


async def test_a_client_certificate_cannot_pose_as_the_router(certs: Certs):
    """A router presenting a scorer's key (say behind a redirected name): no client of the robot connects to it."""
    rogue = start_router(certs, "clip")
    try:
        for cn in ("operator", "fusion", "base", "camera"):
            with pytest.raises(BusUnavailable):
                async with bus_as(certs, rogue.port, cn):
                    pass
        rc, out = await reflexnav_as(certs, rogue.port, "operator", "estop", "--timeout-s", "1")
        assert rc == 2 and "held by" not in out, out  # nothing there confirms an e-stop it never delivers
    finally:
        rogue.proc.stop()


async def test_two_sessions_exchange_over_mtls_and_the_router_caps_size(certs: Certs, router: Router):
    port = router.port
    async with bus_as(certs, port, "camera") as camera, bus_as(certs, port, "clip") as clip, \
            bus_as(certs, port, "operator") as operator:  # fmt: skip
        got: list[tuple[str, int]] = []
        seen_by_operator: list[tuple[str, int]] = []
        clip.tap(clip.keys.frames_equirect, lambda k, p: got.append((k, len(p))))
        operator.tap("**/frames/fisheye", lambda k, p: seen_by_operator.append((k, len(p))))
        frames = camera.publisher(camera.keys.frames_equirect)
        fisheye = camera.publisher(camera.keys.frames_fisheye)
        band = bytes(2000 * 500 * 3 + 512)  # a 2000x500 rgb8 band with its header room
        raw_fisheye = bytes(3000 * 1500 * 3 + 512)  # a raw dual-fisheye frame
        t0 = time.monotonic()
        while not got:  # zenoh routes the subscription asynchronously
            frames.put(band)
            await asyncio.sleep(0.05)
            assert time.monotonic() - t0 < 10.0, "no frame reached the scorer over mTLS"
        figures = {"first frame over mTLS (s)": time.monotonic() - t0}
        assert got[-1][1] == len(band)
        t1 = time.monotonic()
        while not seen_by_operator:
            fisheye.put(raw_fisheye)
            await asyncio.sleep(0.1)
            assert time.monotonic() - t1 < 10.0, "the 13.5 MB fisheye frame never arrived"
        assert seen_by_operator[-1] == (camera.keys.frames_fisheye, len(raw_fisheye))

        # 200 MB: never delivered (zenoh drops it in the sender's queue or the router refuses it). Markers
        # after it arrive, and nothing else: a marker put while the sender's queue still holds the big
        # one's fragments may be dropped with it (data traffic drops under congestion), so put them until one arrives.
        got.clear()
        t2 = time.monotonic()
        frames.put(bytes(200_000_000))
        marker = bytes(1000)
        while not got:
            frames.put(marker)
            await asyncio.sleep(0.1)
            assert time.monotonic() - t2 < 10.0, "no marker arrived after the oversize frame"
        figures["200 MB put, then marker delivered (s)"] = time.monotonic() - t2
        await asyncio.sleep(0.3)  # whatever else was on its way
        assert set(got) == {(camera.keys.frames_equirect, len(marker))}, got
        n_markers = len(got)
        frames.put(band)  # the camera's link is still up, and full-size bands still pass
        await wait_for(lambda: len(got) > n_markers, 10.0, "a band after the oversize frame")
        assert got[-1][1] == len(band)
        assert camera.session.info.routers_zid()
    print("\nexchange:", {k: round(v, 3) for k, v in figures.items()})


async def test_only_fusion_moves_the_robot_and_only_the_operator_releases(certs: Certs, router: Router):
    port = router.port
    robot = RosSide(strict=False)  # a hostile peer's Twists may set every field
    figures: dict[str, float] = {}
    counts: dict[str, int] = {"rogue cmd/velocity sent": 0, "rogue raw Twist sent": 0, "rogue releases sent": 0}
    async with contextlib.AsyncExitStack() as stack:
        bridge, operator, fusion, camera, rogue, clip, detic, base_id, health, bridge2 = [
            await stack.enter_async_context(bus_as(certs, port, cn))
            for cn in ("ros-bridge", "operator", "fusion", "camera", "rogue", "clip", "detic", "base", "health", "ros-bridge")
        ]
        #: Every identity but fusion, on cmd/velocity; every one but the base, on the robot's cmd_vel key
        #: (a second ros-bridge session: the bridge's own puts would loop back to its tap).
        not_fusion = (camera, rogue, operator, clip, detic, base_id, health, bridge2)
        not_base = (camera, rogue, fusion, operator, clip, detic, health, bridge2)
        for key in CMD_VEL_KEYS_AS_THE_BRIDGE_SUBSCRIBES:
            bridge.tap(key, robot.on_payload)
        scans = fusion.subscribe_latest(fusion.keys.sensors_scan, Scan.decode)
        base = Proc([
            sys.executable, "-m", "services.base", "--base", "ros1", "--ros1-bridge-namespace", "*",
            "--zenoh-config", str(DEPLOY / "robot-base.json5"), "--connect", tls_endpoint(port),
            *(a for item in tls_cfg(certs.good, certs.good, "base") for a in ("--cfg", item)),
            "--cmd-timeout-ms", str(int(CMD_TIMEOUT_S * 1000)), "--max-linear-accel-mps2", "100",
            "--max-angular-accel-radps2", "100",
        ])  # fmt: skip
        try:
            await wait_alive(operator, "base", base)  # the operator reads health tokens through the ACL

            # The robot's laser reaches fusion through the base; a rogue's scan does not.
            bridge_scan = laser_scan_payload(5.0)
            t0 = time.monotonic()
            while scans.latest() is None:
                bridge.put(SCAN_KEY_AS_THE_BRIDGE_PUBLISHES, bridge_scan)
                rogue.put(rogue.keys.sensors_scan, Scan(time.time_ns(), -1.9, 1.9, 0.05, 25.0, (0.1, 0.1, 0.1)))
                await asyncio.sleep(0.05)
                assert time.monotonic() - t0 < 10.0, "the bridge's scan never reached fusion as sensors/scan"
            assert scans.latest().msg.ranges_m == (5.0, 5.0, 5.0)

            # Fusion's command reaches the robot (the chain is live), then goes stale: one zero.
            fusion_cmd = Velocity(time.time_ns(), 0.2, 0.0, 0.1, reason="track")
            t0 = time.monotonic()
            while not robot.since(t0):
                fusion.put(fusion.keys.cmd_velocity, fusion_cmd, Traffic.CONTROL)
                await asyncio.sleep(0.05)
                assert time.monotonic() - t0 < 10.0, "fusion's command never reached the robot"
            figures["fusion command to robot (s)"] = robot.since(t0)[0].t - t0
            last = robot.since(0.0)[-1]
            assert (last.vx, last.wz) == (0.2, 0.1)
            stale = await robot.first(last.t, lambda s: s.zero, "zero when fusion's command went stale")

            # Only rogues command: camera and a valid-CA rogue on cmd/velocity, everyone but the base
            # with a raw Twist on the robot's cmd_vel key (both forms). The robot side sees no motion.
            def rogue_velocity():
                for bus in not_fusion:
                    bus.put(bus.keys.cmd_velocity, Velocity(time.time_ns(), 0.31, 0.0, 0.0, reason="track"), Traffic.CONTROL)
                    counts["rogue cmd/velocity sent"] += 1

            def rogue_twist():
                for bus in not_base:
                    for key in CMD_VEL_KEYS:
                        bus.put(key, raw_twist(2.0), Traffic.CONTROL)
                        counts["rogue raw Twist sent"] += 1

            async with running(repeat(0.05, rogue_velocity, rogue_twist)):
                await asyncio.sleep(1.0)  # an observed window: the base is live (it just sent its stale zero)
                during = robot.since(stale.t)
            assert all(s.zero for s in during), during
            counts["robot samples while only rogues commanded"] = len(during)  # (0: the base forwarded nothing)
            counts["of them non-zero"] = sum(not s.zero for s in during)
            counts["rogue-only window: cmd/velocity sent"] = counts["rogue cmd/velocity sent"]
            counts["rogue-only window: raw Twist sent"] = counts["rogue raw Twist sent"]

            # Fusion commands again, rogues carry on: the robot gets fusion's command and nothing else.
            def fusion_velocity():
                fusion.put(fusion.keys.cmd_velocity, Velocity(time.time_ns(), 0.2, 0.0, 0.1, reason="track"), Traffic.CONTROL)

            async with running(repeat(0.1, fusion_velocity), repeat(0.05, rogue_velocity, rogue_twist)):
                t1 = time.monotonic()
                moving = await robot.first(t1, lambda s: not s.zero, "fusion's command with rogues about")
                await asyncio.sleep(0.8)
                while_fusion = robot.since(moving.t - 1e-9)
                assert while_fusion and all((s.vx, s.wz) == (0.2, 0.1) for s in while_fusion), while_fusion
                counts["robot samples while fusion commanded (all fusion's)"] = len(while_fusion)

                # The operator's e-stop (the real `reflexnav estop`): zero at once, held whatever fusion says.
                t_stop = time.monotonic()
                rc, out = await reflexnav_as(certs, port, "operator", "estop", "--reason", "secure-link test")
                assert rc == 0 and re.search(r"e-stop engaged \(held by base \S+\)\n", out), out  # the base alone confirms
                zero = await robot.first(t_stop, lambda s: s.zero, "zero after the operator's e-stop")
                figures["operator estop (CLI) to zero (s)"] = zero.t - t_stop

                # Releases from anyone but the operator: ignored, the base stays engaged.
                def rogue_release():
                    for bus in (camera, rogue, fusion, bridge, clip, detic, base_id, health):
                        bus.put(bus.keys.cmd_estop, EStop(time.time_ns(), False, "rogue"), Traffic.CONTROL)
                        counts["rogue releases sent"] += 1

                async with running(repeat(0.05, rogue_release)):
                    await asyncio.sleep(0.8)
                held = robot.since(zero.t)
                assert len(held) >= 8 and all(s.zero for s in held), held
                counts["robot samples while engaged (all zero)"] = len(held)
                # Nor can a stranger answer the late joiners' query with a "released" of its own.
                fake = EStop(time.time_ns(), False, "rogue holder").encode()
                for bus in (camera, rogue, clip, detic):
                    bus.serve(bus.keys.cmd_estop, lambda key=bus.keys.cmd_estop: [(key, fake)])
                answers = await operator.query(operator.keys.cmd_estop, EStop.decode, timeout_s=1.0)
                assert len(answers) == 2 and all(a.msg.engaged for a in answers), answers  # the base and the router
                # Nor confirm on the base's behalf: only the base may answer held/base/*/estop.
                for bus in (camera, rogue, clip, fusion):  # (not the operator: its own query would reach it in-session)
                    forged = bus.keys.held("base", "forged-1", "estop")
                    bus.serve(forged, lambda key=forged: [(key, fake)])
                confirmations = await operator.query(operator.keys.held_by("base", "estop"), EStop.decode, timeout_s=1.0)
                assert [c.msg.engaged for c in confirmations] == [True], confirmations

                # The operator's release frees it: fusion's command gets through again.
                t_release = time.monotonic()
                rc, out = await reflexnav_as(certs, port, "operator", "estop", "--release")
                assert rc == 0 and re.search(r"e-stop released \(held by base \S+\)\n", out), out
                again = await robot.first(t_release, lambda s: not s.zero, "moving after the operator's release")
                figures["operator release (CLI) to moving (s)"] = again.t - t_release
                assert (again.vx, again.wz) == (0.2, 0.1)
        finally:
            base.stop()
    out = base.output()
    assert "Traceback" not in out, out
    print("\nsecure link:", {k: round(v, 3) for k, v in figures.items()}, counts)


async def test_operator_commands_and_status_through_the_acl(certs: Certs, router: Router):
    """`reflexnav say` and `status` as the operator; an instruction from anyone else is not taken, and no scorer
    (nor anyone but fusion) can answer for it."""
    from common.instruction import CurrentInstruction

    port = router.port
    async with bus_as(certs, port, "operator") as operator, bus_as(certs, port, "rogue") as rogue, \
            bus_as(certs, port, "fusion") as fusion, bus_as(certs, port, "camera") as camera, \
            bus_as(certs, port, "detic") as detic, bus_as(certs, port, "clip") as clip, \
            bus_as(certs, port, "health") as health:  # fmt: skip
        driven = CurrentInstruction(fusion)  # as fusion holds and confirms it
        fusion.serve_held(fusion.keys.held("fusion", "test-1", "instruction"), driven.sub)
        rc, out = await reflexnav_as(certs, port, "operator", "say", "--timeout-s", "3", "go to the kitchen")
        assert rc == 0 and "(held by fusion test-1)" in out, out
        said = int(out.split()[1].rstrip(":"))
        heard: list[Instruction] = []
        fusion.tap(fusion.keys.cmd_instruction, lambda k, p: heard.append(Instruction.decode(p)))
        marker = Instruction(id=said + 1, text="go to the kitchen", stamp_ns=time.time_ns())
        t0 = time.monotonic()
        while not any(i.id == marker.id for i in heard):  # every round: the rogues first, then the operator
            for bus in (rogue, camera, detic, clip, health):  # (not fusion: its own puts would loop back to its tap)
                bus.put(bus.keys.cmd_instruction, Instruction(id=said + 2, text="go outside", stamp_ns=time.time_ns()))
            operator.put(operator.keys.cmd_instruction, marker)
            await asyncio.sleep(0.05)
            assert time.monotonic() - t0 < 10.0, "the operator's instruction never reached fusion"
        assert {i.id for i in heard} == {marker.id}, heard
        fake = Instruction(id=said + 3, text="go outside", stamp_ns=time.time_ns()).encode()
        for bus in (rogue, camera, clip, detic):  # a stranger, or a scorer box, answering the late joiners' query
            bus.serve(bus.keys.cmd_instruction, lambda key=bus.keys.cmd_instruction: [(key, fake)])
        held = await operator.query(operator.keys.cmd_instruction, Instruction.decode, timeout_s=1.0)
        assert sorted(r.msg.id for r in held) == [marker.id, marker.id], held  # the router's holder and fusion's
        for bus in (rogue, camera, clip, detic):  # nor confirm on fusion's behalf
            forged = bus.keys.held("fusion", "forged-1", "instruction")
            bus.serve(forged, lambda key=forged: [(key, fake)])
        confirmations = await operator.query(operator.keys.held_by("fusion", "instruction"), Instruction.decode, timeout_s=1.0)
        assert [(c.key, c.msg.id) for c in confirmations] == [(fusion.keys.held("fusion", "test-1", "instruction"), marker.id)]

        # A healthcheck probe (CN health) reads the health tokens, and only them.
        assert await health.alive(health.keys.health_all) == await operator.alive(operator.keys.health_all) != []
        probe: list[str] = []
        health.tap("**", lambda k, p: probe.append(k))

        # `reflexnav status` taps ** and reads the health tokens: it sees the camera's frames and the router.
        async with running(repeat(0.05, lambda: camera.put(camera.keys.frames_equirect, bytes(1000)))):
            rc, out = await reflexnav_as(certs, port, "operator", "status", "--duration-s", "0.5")
        assert probe == []
    assert rc == 0 and "launcher" in out and "frames/equirect" in out, out
    rc, out = await reflexnav_as(certs, port, "health", "status", "--require", "launcher", "--duration-s", "0.1")
    assert rc == 0, out  # a healthcheck with the health certificate
    rc, out = await reflexnav_as(certs, port, "health", "status", "--require", "fusion", "--duration-s", "0.1")
    assert rc == 1, out  # no fusion is running here
    rc, out = await reflexnav_as(certs, port, "base", "status", "--require", "launcher", "--duration-s", "0.1")
    assert rc == 0, out  # a service's healthcheck with its own certificate
