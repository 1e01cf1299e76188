"""The launcher's log pump against a real child process: any line length, nothing lost after it."""

from __future__ import annotations

import asyncio
import sys
from dataclasses import dataclass

from common.launcher import LaunchPlan, Launcher

LONG = 1_000_000  # 1 MB on one line: far past asyncio's 64 KiB readline() limit


@dataclass(frozen=True)
class ScriptPlan(LaunchPlan):
    """A plan whose one "service" is a small script (the pump does not care what the child is)."""

    script: str = ""

    def command(self, name: str) -> list[str]:
        return [sys.executable, "-c", self.script]


CHILD = f"""
import sys, time
sys.stdout.write("before\\n")
sys.stdout.write("x" * {LONG} + "\\n")
sys.stdout.flush()
time.sleep(0.2)
sys.stdout.write("after the long line\\n")
sys.stdout.write("no newline at the end")
"""


async def test_a_child_printing_a_1_mb_line_keeps_being_relayed(capfd):
    plan = ScriptPlan(services=("camera",), script=CHILD)
    status = await asyncio.wait_for(Launcher(plan).run(bus=None, stop=asyncio.Event()), 30.0)  # type: ignore[arg-type]
    assert status == 1  # the child ended on its own: the launcher reports it
    lines = capfd.readouterr().out.splitlines()
    prefix = "camera | "
    assert lines[0] == prefix + "before"
    assert lines[1] == prefix + "x" * LONG  # one line, one prefix, every byte
    assert lines[2] == prefix + "after the long line"
    assert lines[3] == prefix + "no newline at the end"
