"""How fast this host runs interpreted Python, and compiled code, at the moment of a benchmark run.

    python -m bench.host_speed [--json]

Three fixed pieces of work, timed in this thread's CPU time (so that the host's steal and our own preemption do not
count: what is measured is what one CPU-second buys), each the median of 5 bursts of a few ms:
- "python_loop_ns": ns per iteration of a pure-Python loop shaped like the agents' and the sims' ticks (tuple
  unpacking and building, float arithmetic, a call, a dict lookup, an attribute read), all in the core's caches:
  the interpreter on this core;
- "python_memory_ns": ns per read of a random item of a 32 MB list, in a Python loop: the same interpreter waiting on
  memory. A fleet's working set is far larger than a core's caches, so what else runs on the machine, or on the
  host's cores that share its caches, slows it: on 2026-12-23 a neighbour streaming through 64 MB on the other
  vCPU took this from 128-166 to 246-260 ns, and a 16-vehicle lockstep on the first from 6.45-7.94x to 5.59-6.31x,
  and left python_loop_ns where it was (4 alternated rounds, rows `host_speed_probe_vs_neighbour` of
  bench/results/perf-session21-ab.jsonl);
- "sha256_ns_per_kib": ns per KiB hashed by SHA-256 from a 64 KiB buffer (OpenSSL, compute-bound and cache-resident):
  the speed of compiled code, as the simulators' numba / ahead-of-time kernel is.

Why: on the development VM the same benchmark's figures move by up to 3x between hours (docs/PERFORMANCE.md, "The
machine"), and the host's steal (bench/host_steal.py) does not always show it: on 2026-12-23 the steal was ~0 while
`bench.agent`'s control law took 27.6-30.2 us, against 9.3-19.9 in the twentieth pass. The control law is no yardstick
across passes (it is our code, and changes with it); this loop and this hash do not change. `bench.inproc`,
`bench.scale` and `bench.agent` report the probe, taken before and after the measured window, as `host_speed`, so
that a run can be read against the speed of the host it ran on, and the three tell a slow core from a contended
memory from slow compiled code.

`host_speed` also says which interpreter ran (`interpreter()`), because the build matters as much as the hour: on
2026-12-23 the development VM's two CPython 3.11 builds, pyenv's 3.11.7 (the default `python3`, libpython3.11.so
shared) and Debian's 3.11.2 (/usr/bin/python3.11, libpython linked into the executable), alternated over 6 passes,
ran python_loop_ns at a median of 523 against 372 ns, and a 16-vehicle fleet at 100 Hz took 184 against 153 % of the
machine (docs/PERFORMANCE.md, "The interpreter").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import random
import statistics
import sys
import sysconfig
import time
from pathlib import Path

BURSTS = 5
LOOP_ITERATIONS = 20_000  # ~10 ms a burst on the development VM on 2026-12-23
MEMORY_ITEMS = 1 << 22  # a list of 4 Mi references: 32 MB, past this VM's share of its host's caches
MEMORY_READS = 50_000
SHA_BUFFER = bytes(range(256)) * 256  # 64 KiB
SHA_ROUNDS = 40  # 2.5 MiB a burst


class _Box:
    __slots__ = ("gain",)

    def __init__(self, gain: float):
        self.gain = gain


def _step(a: float, b: float, box: _Box) -> float:
    return a * box.gain - b * 0.5


def _python_loop(n: int) -> float:
    box = _Box(0.25)
    table = {"k": 1.5, "j": -0.5}
    x = (0.1, 0.2, 0.3)
    acc = 0.0
    for _ in range(n):
        a, b, c = x
        x = (b * 0.5 + c * 0.25, c - a * 0.125, a + table["k"] * 1e-3)
        acc += _step(a, b, box)
    return acc


def _memory_walk(walk: tuple[list[float], list[int]]) -> float:
    data, indices = walk
    acc = 0.0
    for i in indices:
        acc += data[i]
    return acc


def _sha(rounds: int) -> bytes:
    h = hashlib.sha256()
    for _ in range(rounds):
        h.update(SHA_BUFFER)
    return h.digest()


def _median_thread_ns(fn, arg) -> float:
    runs = []
    for _ in range(BURSTS):
        t0 = time.thread_time_ns()
        fn(arg)
        runs.append(time.thread_time_ns() - t0)
    return statistics.median(runs)


def host_speed() -> dict:
    """{"python_loop_ns", "python_memory_ns", "sha256_ns_per_kib"} now (~0.2 s of CPU; see the module docstring)."""
    _python_loop(1000)  # the loop's code specialised by the interpreter before it is timed
    loop_ns = _median_thread_ns(_python_loop, LOOP_ITERATIONS) / LOOP_ITERATIONS
    rng = random.Random(1)
    walk = ([0.5] * MEMORY_ITEMS, [rng.randrange(MEMORY_ITEMS) for _ in range(MEMORY_READS)])
    memory_ns = _median_thread_ns(_memory_walk, walk) / MEMORY_READS
    del walk
    sha_ns = _median_thread_ns(_sha, SHA_ROUNDS) / (SHA_ROUNDS * len(SHA_BUFFER) / 1024)
    return {"python_loop_ns": round(loop_ns, 1), "python_memory_ns": round(memory_ns, 1),
            "sha256_ns_per_kib": round(sha_ns, 1)}


def libpython_linking(maps: Path = Path("/proc/self/maps")) -> str:
    """"shared" when this process runs the interpreter from a libpython shared object, "static" when it is linked
    into the executable; read off the process's own mappings (without them, the build's Py_ENABLE_SHARED, which
    only says that the build made a shared library, not that the executable uses it)."""
    try:
        mapped = maps.read_text()
    except OSError:
        return "shared" if sysconfig.get_config_var("Py_ENABLE_SHARED") else "static"
    return "shared" if "/libpython" in mapped else "static"


def interpreter() -> dict:
    """{"executable", "version", "libpython"}: which Python ran the benchmark (see the module docstring)."""
    return {"executable": sys.executable, "version": platform.python_version(), "libpython": libpython_linking()}


class SpeedWindow:
    """`w = SpeedWindow()` at a window's start (takes the probe), `w.result()` at its end: {"before", "after",
    "interpreter"}."""

    def __init__(self):
        self.before = host_speed()

    def result(self) -> dict:
        return {"before": self.before, "after": host_speed(), "interpreter": interpreter()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.host_speed")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r, py = host_speed(), interpreter()
    print(json.dumps({**r, "interpreter": py}) if args.json else
          f"interpreted Python: {r['python_loop_ns']} ns a loop iteration, {r['python_memory_ns']} ns a random read "
          f"of 32 MB; compiled (SHA-256): {r['sha256_ns_per_kib']} ns a KiB; Python {py['version']} "
          f"({py['executable']}, libpython {py['libpython']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
