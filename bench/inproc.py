"""Lockstep in-process mode speed: `python -m bench.inproc --vehicles N [--duration S] [--json]`.

Runs the real `formation launch --inproc` machinery (InProcFleet + Sequencer: take-off, the formation phase,
landing) on a generated N-vehicle scenario at 1 kHz physics and reports simulated seconds over wall seconds.
`--workers K` splits the vehicles over K processes (launcher/inproc_workers.py; starting them is not timed);
"workers" in the JSON is the number actually used (at most one per vehicle); with more than one,
"worker_round_ms" is each worker's mean round (the coordinator's own block first) and "coordinator_wait_ms" the
mean wait for the children after its own round: the cost of an uneven split and of the pipe.

The simulator's inner loop (sim.kernel) runs numba-compiled here when numba is importable, unless
FORMATION_SIM_NUMBA=0 (or --no-numba); the one-off compile / cache load is done before the clock starts and
reported as "kernel_load_s". "kernel": "numba" | "python".
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from agent.scenario import load_scenario
from bench.scenario_gen import write
from launcher.argtypes import at_least, positive
from launcher.inproc import make_fleet
from launcher.launch import MAX_ID
from launcher.sequence import Sequencer
from sim import kernel


def run(n: int, duration_s: float, rate_hz: float, use_numba: bool | None = None, workers: int = 1,
        aot: bool = False) -> dict:
    """aot: the kernel module compiled ahead of time (sim.kernel_aot; built first if missing) instead of numba's
    JIT. Forked workers inherit it."""
    if use_numba is None:
        use_numba = kernel.numba_wanted(default=True) and not aot
    t0 = time.perf_counter()
    if aot:
        from bench.scale import ensure_aot_kernel
        from sim import kernel_aot

        ensure_aot_kernel()
        kernel_aot.enable()
    elif use_numba:
        kernel.enable_numba()
    kernel.warm_up()
    load_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scenario.toml"
        write(path, n, duration_s=duration_s, rate_hz=rate_hz)
        sc = load_scenario(path)
        fleet = make_fleet(sc, path, workers=workers)
        try:
            t0_sim = fleet.now()
            w0 = time.perf_counter()
            Sequencer(sc, fleet, poll_s=0.1).run()
            wall = time.perf_counter() - w0
            sim = fleet.now() - t0_sim
        finally:
            fleet.close()
    res = {"vehicles": n, "sim_seconds": round(sim, 2), "wall_seconds": round(wall, 3),
           "realtime_factor": round(sim / wall, 2), "kernel": kernel.BACKEND,
           "kernel_load_s": round(load_s, 3), "workers": getattr(fleet, "workers", 1)}
    if res["workers"] > 1:  # how evenly the work was split: each worker's rounds, and the coordinator's waits
        res["worker_round_ms"] = [round(1e3 * b / max(1, fleet.rounds), 3) for b in fleet.busy_s]
        res["coordinator_wait_ms"] = round(1e3 * fleet.wait_s / max(1, fleet.rounds), 3)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.inproc")
    ap.add_argument("--vehicles", type=at_least(1, hi=MAX_ID), default=16)
    ap.add_argument("--duration", type=positive(), default=20.0, help="formation phase, s (plus take-off/landing)")
    ap.add_argument("--rate", type=at_least(1.0, float, 1000.0), default=50.0, help="control rate, Hz")
    ap.add_argument("--no-numba", action="store_true", help="plain-Python kernel (default: numba if importable)")
    ap.add_argument("--aot", action="store_true",
                    help="the kernel compiled ahead of time (formation-sim --build-kernel) instead of numba's JIT")
    ap.add_argument("--workers", type=at_least(1), default=1, help="processes the vehicles are split over (default 1)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.aot and args.no_numba:
        ap.error("--aot and --no-numba: choose one kernel")
    res = run(args.vehicles, args.duration, args.rate, False if args.no_numba else None, args.workers, args.aot)
    print(json.dumps(res) if args.json else
          f"{res['vehicles']} vehicles: {res['sim_seconds']} s simulated in {res['wall_seconds']} s wall "
          f"= {res['realtime_factor']}x real time ({res['workers']} worker{'s' if res['workers'] > 1 else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
