"""A short run of benchmarks/soak.py: connections churning, some cut in the middle of a call,
a flood, a client that never reads. At the end no brain, task, open file or connection is
left over, and every acknowledged transition is counted in its brain's Step (the script
checks them all and exits 1 otherwise). The long run, with an engine restart and the memory
check, is ``python benchmarks/soak.py --connections 200 --seconds 60 --restart``."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_churn_leaves_nothing_behind_and_loses_no_acknowledged_transition() -> None:
    done = subprocess.run(
        [sys.executable, "benchmarks/soak.py", "--connections", "20", "--seconds", "8"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    out = done.stdout
    assert done.returncode == 0, out[-3000:] + done.stderr[-3000:]
    assert "verdict: no leaks; acked transitions missing from Step: none" in out, out
    assert "deaf client cut off: True" in out and "connections left 0" in out, out


def soak_case(*args: str) -> str:
    done = subprocess.run(
        [sys.executable, "benchmarks/soak.py", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


def test_eviction_churn_keeps_the_state_folder_within_its_disk_budget() -> None:
    out = soak_case("--case", "disk-churn", "--brains", "40", "--max-state-bytes", "500KB")
    at_most = float(re.search(r"state folder at most ([\d.]+) MiB", out).group(1))
    assert at_most * 2**20 <= 500_000 + 0.01 * 2**20, out  # the figure is rounded to 0.01 MiB
    removed = int(re.search(r"saved brains removed: (\d+)", out).group(1))
    assert removed > 0, out  # 40 brains of ~70 kB do not fit: the oldest made room


def test_a_deaf_client_asking_for_status_is_cut_by_the_bytes_it_left_unread() -> None:
    out = soak_case(
        "--case",
        "deaf-status",
        "--brains",
        "16",
        "--seconds",
        "30",
        "--engine-args",
        "--max-queued-bytes 64KiB --max-status-brains-per-second 1000000",
    )
    assert "cut:" in out and "(MaxQueuedBytes): disconnecting it" in out, out


def test_the_status_flood_case_prints_the_answer_latency_with_and_without_it() -> None:
    out = soak_case("--case", "status-flood", "--brains", "32", "--seconds", "1")
    assert "no flood): a game's answer p50" in out, out
    assert "one connection flooding GetStatus): a game's answer p50" in out, out
    assert "GetStatus answered" in out, out
