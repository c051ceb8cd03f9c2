"""A benchmark killed mid-run (by `bench.matrix`'s timeout, or by hand) leaves no simulator or agent running."""

import os
import signal
import subprocess
import sys
from pathlib import Path

from tests.procutil import kill_all, pids_with, wait_for

ROOT = Path(__file__).resolve().parents[1]


def test_killing_bench_agent_mid_run_leaves_no_sim_behind(tmp_path):
    # The start-up measurement flies a real formation-sim on a scenario file named bench8.toml, in a temporary
    # folder of the benchmark's own: only its children have that name on their command line.
    marker = "bench8.toml"
    p = subprocess.Popen([sys.executable, "-m", "bench.agent", "--quick", "--startup-runs", "1",
                          "--flight-seconds", "0", "--json"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         env={**os.environ, "TMPDIR": str(tmp_path)})  # what a killed run leaves: here
    try:
        assert wait_for(lambda: pids_with(marker), 120.0), "the start-up run's sim never started"
        p.send_signal(signal.SIGKILL)  # no cleanup of its own can run: only the kernel's death signal
        p.wait(timeout=10)
        assert wait_for(lambda: not pids_with(marker), 10.0), f"left running: {pids_with(marker)}"
    finally:
        p.kill()
        p.wait()
        kill_all(marker)


def test_sigterm_stops_bench_matrix_and_its_benchmark_with_one_line(tmp_path):
    rows = tmp_path / "rows.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "bench.matrix", "run", "--only", "agent", "--runs", "1", "--out",
                          str(rows)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(tmp_path)})
    child = "bench.agent --startup-runs 3 --json"  # the matrix's benchmark process
    try:
        assert wait_for(lambda: pids_with(child), 60.0), "the matrix never started its benchmark"
        p.send_signal(signal.SIGTERM)
        _, stderr = p.communicate(timeout=30)
        assert p.returncode == 130
        assert stderr == f"python -m bench.matrix: interrupted; the runs finished before it are in {rows}\n"
        assert wait_for(lambda: not pids_with(child), 10.0), f"left running: {pids_with(child)}"
    finally:
        p.kill()
        p.wait()
        kill_all(child)
