"""Pure pieces of common/: keys, settings, bus options, clock, log limiting."""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass

import pytest
import zenoh

from common.clock import Backoff, FakeClock, RateCap, ticks
from common.keys import Keys, key_matches
from common.log import RateLimitedLog
from common.settings import Settings, SettingsError, setting
from common.zconfig import DEFAULT_ENDPOINT, BusConfigError, BusOptions, add_bus_arguments, bus_options_from_args, zenoh_config


def test_keys_default_namespace_is_exactly_the_design():
    k = Keys()
    assert (k.frames_equirect, k.scores_clip, k.scores_detic, k.cmd_velocity) == (
        "frames/equirect", "scores/clip", "scores/detic", "cmd/velocity",
    )
    assert k.health("clip", "gpu-1") == "health/clip/gpu-1"
    assert Keys("/fetch1/").cmd_velocity == "fetch1/cmd/velocity"
    fleet = Keys("*")
    assert fleet.frames_equirect == "**/frames/equirect"  # robots of any namespace depth, and none
    assert fleet.namespace_of("fetch1/frames/equirect", "frames/equirect") == "fetch1"
    assert fleet.namespace_of("lab/fetch1/frames/equirect", "frames/equirect") == "lab/fetch1"
    assert fleet.namespace_of("frames/equirect", "frames/equirect") == ""
    assert fleet.health("clip", "gpu-1") == "health/clip/gpu-1"  # a fleet scorer belongs to no robot
    assert fleet.replicas("clip") == "health/clip/*" and Keys("fetch1").replicas("clip") == "fetch1/health/clip/*"
    with pytest.raises(ValueError, match="chunk"):
        Keys("bad ns")
    with pytest.raises(ValueError):
        Keys().health("clip", "a/b")


@pytest.mark.parametrize(
    "pattern,key",
    [
        ("a/b", "a/b"), ("a/*", "a/b"), ("*/b", "a/b"), ("a/**", "a"), ("a/**", "a/b/c"), ("**", "x/y"),
        ("**/c", "a/b/c"), ("a/*", "a/b/c"), ("a/b", "a/c"), ("*/frames/equirect", "frames/equirect"),
        ("health/**", "health/fusion/x"), ("a/**/d", "a/d"), ("a/**/d", "a/b/c/d"), ("a/**/d", "a/b/c"),
    ],
)
def test_key_matches_agrees_with_zenoh(pattern, key):
    assert key_matches(pattern, key) == zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key))


@dataclass(frozen=True)
class Demo(Settings):
    rate_hz: float = setting(10.0, "loop rate", min=0.1, max=100.0)
    mode: str = setting("all", "fusion mode", choices=("all", "clip", "detic"))
    require_scan: bool = setting(True, "need a fresh scan to move")
    n_split: int = setting(8, "sectors", min=1, max=64)


def parse(argv, env=None):
    p = argparse.ArgumentParser()
    Demo.add_arguments(p)
    return Demo.from_args(p.parse_args(argv), env=env or {}, env_prefix="RX_")


def test_settings_flags_over_env_over_defaults():
    assert parse([]) == Demo()
    assert parse([], {"RX_RATE_HZ": "5", "RX_REQUIRE_SCAN": "off"}) == Demo(rate_hz=5.0, require_scan=False)
    assert parse(["--rate-hz", "20", "--no-require-scan"], {"RX_RATE_HZ": "5"}) == Demo(rate_hz=20.0, require_scan=False)


def test_settings_env_errors_name_the_variable_and_what_it_accepts():
    with pytest.raises(SettingsError, match="environment variable RX_REQUIRE_SCAN='maybe': expected true or false"):
        parse([], {"RX_REQUIRE_SCAN": "maybe"})
    with pytest.raises(SettingsError, match="environment variable RX_RATE_HZ='fast': expected a number"):
        parse([], {"RX_RATE_HZ": "fast"})
    with pytest.raises(SettingsError, match="RX_MODE='fast': expected one of all, clip, detic"):
        parse([], {"RX_MODE": "fast"})


def test_settings_errors_name_the_field_and_range():
    with pytest.raises(SettingsError, match=r"rate_hz: 0.0 is below the minimum 0.1 \(accepted: 0.1 .. 100.0\)"):
        Demo(rate_hz=0.0)
    with pytest.raises(SettingsError, match="mode: 'fast' is not one of all, clip, detic"):
        Demo(mode="fast")
    with pytest.raises(SettingsError, match="n_split: expected int"):
        Demo(n_split=2.5)
    with pytest.raises(SettingsError, match="finite"):
        Demo(rate_hz=float("nan"))


def bus_args(argv):
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(argv)


def test_bus_options_defaults_env_and_flags():
    assert bus_options_from_args(bus_args([]), env={}) == BusOptions()
    assert BusOptions().connect == (DEFAULT_ENDPOINT,) and BusOptions().multicast_scouting is False
    env = {"REFLEXNAV_CONNECT": "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447", "REFLEXNAV_NAMESPACE": "fetch1", "REFLEXNAV_ZENOH_MODE": "peer"}
    o = bus_options_from_args(bus_args([]), env=env)
    assert o.connect == ("tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447") and o.namespace == "fetch1" and o.mode == "peer"
    o = bus_options_from_args(
        bus_args(["--zenoh-mode", "router", "--listen", "tcp/127.0.0.1:1", "--listen", "tcp/127.0.0.1:2", "--connect", "tcp/127.0.0.1:3",
                  "--multicast-scouting", "--cfg", "transport/shared_memory/enabled:false", "--namespace", "r2"]),
        env=env,
    )
    assert o == BusOptions("router", ("tcp/127.0.0.1:3",), ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), True, None,
                           ("transport/shared_memory/enabled:false",), "r2")
    assert bus_options_from_args(bus_args(["--no-multicast-scouting"]), env={}).multicast_scouting is False


def test_zenoh_config_carries_every_option(tmp_path):
    cfg_file = tmp_path / "z.json5"
    cfg_file.write_text('{ "adminspace": { "enabled": true } }')
    conf = zenoh_config(BusOptions(mode="peer", connect=("tcp/127.0.0.1:9",), listen=("tcp/127.0.0.1:8",),
                                   config_file=str(cfg_file), cfg=("queries_default_timeout:1234",)))
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:9"]'
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:8"]'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("queries_default_timeout") == "1234"
    assert conf.get_json("adminspace/enabled") == "true"
    with pytest.raises(BusConfigError, match="--zenoh-mode"):
        BusOptions(mode="mesh")
    with pytest.raises(BusConfigError, match="--connect 'localhost'"):
        BusOptions(connect=("localhost",))
    with pytest.raises(BusConfigError, match="--namespace"):
        BusOptions(namespace="a b")


def test_zenoh_config_refusals_name_the_flag(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BusConfigError, match=f"--zenoh-config {bad}"):
        zenoh_config(BusOptions(config_file=str(bad)))
    with pytest.raises(BusConfigError, match="--cfg 'mode:\"bogus\"': unknown variant `bogus`"):
        zenoh_config(BusOptions(cfg=('mode:"bogus"',)))
    with pytest.raises(BusConfigError, match="--cfg 'no/such/key:1'"):
        zenoh_config(BusOptions(cfg=("no/such/key:1",)))
    with pytest.raises(BusConfigError, match="--zenoh-config /nothere.json5: no such file"):
        bus_options_from_args(bus_args(["--zenoh-config", "/nothere.json5"]), env={})


async def test_ticks_keep_the_grid_and_skip_missed_periods():
    clock = FakeClock()
    seen = []
    async for i in ticks(10.0, clock):
        seen.append((i, clock.monotonic_ns()))
        if i == 2:
            clock.advance(0.35)  # an iteration that overran by 3.5 periods
        if len(seen) == 5:
            break
    assert [i for i, _ in seen] == [0, 1, 2, 6, 7]
    assert [t for _, t in seen] == [0, 100_000_000, 200_000_000, 600_000_000, 700_000_000]


def test_rate_limited_log_counts_what_it_suppresses(caplog):
    rl = RateLimitedLog(logging.getLogger("t"), interval_s=60)
    with caplog.at_level(logging.WARNING):
        assert rl.warning("k", "bad")
        assert not rl.warning("k", "bad")
        assert rl.warning("other", "bad")
    assert len(caplog.records) == 2


def test_backoff_doubles_to_its_cap_and_resets():
    b = Backoff(0.25, 1.0)
    assert [b.next() for _ in range(5)] == [0.25, 0.5, 1.0, 1.0, 1.0]
    b.reset()
    assert b.next() == 0.25


async def test_rate_cap_sleeps_out_the_period_and_never_waits_when_late():
    clock = FakeClock()
    cap = RateCap(10.0, clock)
    starts = []
    for work_s in (0.0, 0.03, 0.25, 0.0):
        await cap.wait()
        starts.append(clock.monotonic_ns() / 1e9)
        clock.advance(work_s)
    # 0.1 s apart while early; after the 0.25 s pass the next one starts at once
    assert starts == pytest.approx([0.0, 0.1, 0.2, 0.45])


@dataclass(frozen=True)
class Worded(Settings):
    n_split: int = setting(8, "sectors, or auto", min=1, max=64, words={"auto": 0})


def test_a_setting_may_spell_a_special_value_as_a_word():
    p = argparse.ArgumentParser()
    Worded.add_arguments(p)
    assert Worded.from_args(p.parse_args(["--n-split", "auto"]), env={}).n_split == 0
    assert Worded.from_args(p.parse_args([]), env={"RX_N_SPLIT": "AUTO"}, env_prefix="RX_").n_split == 0
    assert Worded.from_args(p.parse_args(["--n-split", "16"]), env={}).n_split == 16
    with pytest.raises(SettingsError, match="below the minimum"):
        Worded(n_split=-1)
    with pytest.raises(SettingsError, match="an integer or auto"):
        Worded.from_args(p.parse_args([]), env={"RX_N_SPLIT": "many"}, env_prefix="RX_")
