"""The time the VM's host took from this machine's CPUs: the `steal` column of /proc/stat.

A guest's CPU is a thread on its host. When the host runs something else there, the guest's runnable work waits
and the kernel counts the time as stolen. On the development VM (2 vCPUs on a shared host) it is the hidden
variable behind some of the "slow hours": 40 % of the machine stolen in a 32-vehicle run at 18:51 on 2026-12-21,
against 1-2 % idle. Every benchmark that reports CPU over a window reports this beside it, in the same unit (% of one
core: this machine's whole is 100 x its CPUs), so that a run on a starved host can be told from a slow change.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def steal_s() -> float:
    """CPU seconds stolen by the host so far, summed over this machine's CPUs (0.0 where the kernel says none)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return int(fields[8]) / CLK_TCK if len(fields) > 8 else 0.0


class StealWindow:
    """`w = StealWindow()` at a window's start, `w.percent()` at its end: % of one core stolen meanwhile."""

    def __init__(self):
        self.t0, self.s0 = time.monotonic(), steal_s()

    def percent(self) -> float:
        span = time.monotonic() - self.t0
        return round(100.0 * (steal_s() - self.s0) / span, 1) if span > 0 else 0.0
