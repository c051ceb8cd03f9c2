"""The sims' compiled kernel for the benchmarks that ask for it (`bench.scale --sim-kernel aot`, `bench.inproc
--kernel aot`)."""

from __future__ import annotations

import subprocess
import sys


def ensure_aot_kernel() -> None:
    """The sims' compiled kernel (sim.kernel_aot) for this sim/kernel.py: built once, in a process of its own, as a
    user would (`formation-sim --build-kernel`), when the kernel directory has none."""
    from sim import kernel_aot

    if kernel_aot.load(kernel_aot.kernel_dir()) is not None:
        return
    out = subprocess.run([sys.executable, "-m", "sim.main", "--build-kernel"], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError((out.stderr.strip().splitlines() or [f"--build-kernel exit {out.returncode}"])[-1])
