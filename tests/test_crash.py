"""A short run of benchmarks/crash.py: two cycles of an engine killed with SIGKILL in its
first seconds (alone, and with its training process), restarted on the same state folder,
and two engines started on one folder. It checks that the script ran to its tables and that
every killed engine came back on its folder and answered for its brains; the losses it
prints are the benchmark's figures, not asserted here. The long run is
``python benchmarks/crash.py --cycles 50 --seed 1``."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_engine_killed_in_a_quick_crash_run_restarts_and_answers() -> None:
    done = subprocess.run(
        [sys.executable, "benchmarks/crash.py", "--quick", "--seed", "3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    out = done.stdout
    assert done.returncode == 0, out[-3000:] + done.stderr[-3000:]
    assert "restarted and answered: 2/2" in out, out
    row = r"^\| (engine/start|both/start) \| 1 \| (\d+) \|.* \| 1/1 \| \d+ \|$"
    rows = re.findall(row, out, re.M)
    assert [kind for kind, _ in rows] == ["engine/start", "both/start"], out
    assert all(int(acked) > 0 for _, acked in rows), out  # the games were acked before the kill
    assert re.search(r"^\| two engines, one dir \| .+ \|$", out, re.M), out
