"""Lockstep in-process mode speed: `python -m bench.inproc --vehicles N [--duration S] [--json]`.

Runs the real `formation launch --inproc` machinery (InProcFleet + Sequencer: take-off, the formation phase,
landing) on a generated N-vehicle scenario at 1 kHz physics and reports simulated seconds over wall seconds.
`--workers K` splits the vehicles over K processes (launcher/inproc_workers.py; starting them is not timed);
"workers" in the JSON is the number actually used (at most one per vehicle); with more than one,
"worker_round_ms" is each worker's mean round (the coordinator's own block first) and "coordinator_wait_ms" the
mean wait for the children after its own round: the cost of an uneven split and of the pipe.

`--kernel` chooses what runs the simulator's inner loop (sim.kernel): "aot" (the module compiled ahead of time,
sim.kernel_aot, built first if missing: what `formation launch --inproc` runs once it is built; the default from
the twenty-fourth pass when the module is built or numba is there to build it, unless FORMATION_SIM_NUMBA=0),
"numba" (its JIT: the default up to the twenty-third pass; its dispatch costs ~1.4 us a call more) or "python".
`--no-numba` and `--aot` are the older spellings of "python" and "aot". The one-off compile /
load is done before the clock starts and reported as "kernel_load_s"; "kernel" says what ran. "host_speed": how fast
this host ran interpreted Python and compiled code just before and just after the timed run (bench/host_speed.py).

`--mavlink` chooses the agents' and sims' in-memory MAVLink pipes (launcher/inproc.py): "frameless" (the
control-rate messages cross unframed, as `formation launch --inproc` runs them; the default) or "framed" (every
message framed and parsed, as over UDP); "mavlink_pipe" in the JSON says which ran.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

from agent.scenario import load_scenario
from bench.host_speed import SpeedWindow
from bench.scenario_gen import write
from bench.sim_kernel import ensure_aot_kernel
from launcher.argtypes import at_least, positive
from launcher.inproc import make_fleet
from launcher.launch import MAX_ID
from launcher.sequence import Sequencer
from sim import kernel, kernel_aot

KERNELS = ("python", "numba", "aot")
PIPES = ("frameless", "framed")


def default_kernel() -> str:
    """"aot" when the compiled module is built or numba is importable to build it, unless FORMATION_SIM_NUMBA=0 (the
    older switch, which then means plain Python, as it did); "python" otherwise."""
    if not kernel.numba_wanted(default=True):
        return "python"
    if importlib.util.find_spec("numba") is not None or kernel_aot.load(kernel_aot.kernel_dir()) is not None:
        return "aot"
    return "python"


def run(n: int, duration_s: float, rate_hz: float, sim_kernel: str | None = None, workers: int = 1,
        mavlink_pipe: str = "frameless") -> dict:
    """sim_kernel: one of KERNELS, or None for `default_kernel()`. Forked workers inherit the coordinator's kernel."""
    if sim_kernel is None:
        sim_kernel = default_kernel()
    if sim_kernel not in KERNELS:
        raise ValueError(f"unknown sim kernel {sim_kernel!r} (one of {', '.join(KERNELS)})")
    if mavlink_pipe not in PIPES:
        raise ValueError(f"unknown MAVLink pipe {mavlink_pipe!r} (one of {', '.join(PIPES)})")
    t0 = time.perf_counter()
    if sim_kernel == "aot":
        ensure_aot_kernel()
    kernel_aot.use(sim_kernel)
    kernel.warm_up()
    load_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scenario.toml"
        write(path, n, duration_s=duration_s, rate_hz=rate_hz)
        sc = load_scenario(path)
        fleet = make_fleet(sc, path, workers=workers, frameless=mavlink_pipe == "frameless")
        try:
            speed = SpeedWindow()
            t0_sim = fleet.now()
            w0 = time.perf_counter()
            Sequencer(sc, fleet, poll_s=0.1).run()
            wall = time.perf_counter() - w0
            host_speed = speed.result()
            sim = fleet.now() - t0_sim
        finally:
            fleet.close()
    res = {"vehicles": n, "sim_seconds": round(sim, 2), "wall_seconds": round(wall, 3),
           "realtime_factor": round(sim / wall, 2), "kernel": kernel.BACKEND,
           "kernel_load_s": round(load_s, 3), "workers": getattr(fleet, "workers", 1), "mavlink_pipe": mavlink_pipe,
           "host_speed": host_speed}
    if res["workers"] > 1:  # how evenly the work was split: each worker's rounds, and the coordinator's waits
        res["worker_round_ms"] = [round(1e3 * b / max(1, fleet.rounds), 3) for b in fleet.busy_s]
        res["coordinator_wait_ms"] = round(1e3 * fleet.wait_s / max(1, fleet.rounds), 3)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.inproc")
    ap.add_argument("--vehicles", type=at_least(1, hi=MAX_ID), default=16)
    ap.add_argument("--duration", type=positive(), default=20.0, help="formation phase, s (plus take-off/landing)")
    ap.add_argument("--rate", type=at_least(1.0, float, 1000.0), default=50.0, help="control rate, Hz")
    ap.add_argument("--kernel", choices=KERNELS, default=None,
                    help="what runs the sims' inner loop (default: the compiled module, built first if missing, "
                         "when numba or the module is there; else python)")
    ap.add_argument("--no-numba", dest="kernel", action="store_const", const="python", help="= --kernel python")
    ap.add_argument("--aot", dest="kernel", action="store_const", const="aot",
                    help="= --kernel aot (the module of formation-sim --build-kernel, built first if missing)")
    ap.add_argument("--workers", type=at_least(1), default=1, help="processes the vehicles are split over (default 1)")
    ap.add_argument("--mavlink", choices=PIPES, default="frameless",
                    help="the in-memory MAVLink pipes: control-rate messages unframed (default) or all framed")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = run(args.vehicles, args.duration, args.rate, args.kernel, args.workers, args.mavlink)
    print(json.dumps(res) if args.json else
          f"{res['vehicles']} vehicles: {res['sim_seconds']} s simulated in {res['wall_seconds']} s wall "
          f"= {res['realtime_factor']}x real time ({res['workers']} worker{'s' if res['workers'] > 1 else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
