"""Clocks for the simulator: one clock per run (DESIGN.md "Clock").

Everything time-based inside the simulator (physics time, offboard-loss timeouts, telemetry rates,
time_boot_ms) reads an injected clock, so tests and the launcher's lockstep mode can drive time
themselves while the UDP process uses the shared scaled wall clock.
"""

from __future__ import annotations

import os
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Run time in seconds (the scaled clock shared by every process of a run)."""
        ...


class ScaledWallClock:
    """t = epoch + speed * (time.time() - epoch): every process with the same epoch and speed agrees."""

    def __init__(self, speed: float = 1.0, epoch_s: float | None = None):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self.epoch_s = time.time() if epoch_s is None else float(epoch_s)

    def now(self) -> float:
        return self.epoch_s + self.speed * (time.time() - self.epoch_s)

    def wall_until(self, t_s: float) -> float:
        """Wall-clock seconds until run time t_s (negative when already past)."""
        return (t_s - self.now()) / self.speed

    def wall_at(self, t_s: float) -> float:
        """The wall-clock time (Unix seconds) at which this clock reads run time t_s."""
        return self.epoch_s + (t_s - self.epoch_s) / self.speed


class ManualClock:
    """A clock that only moves when told to: tests and lockstep drivers."""

    def __init__(self, t_s: float = 0.0):
        self.t_s = float(t_s)

    def now(self) -> float:
        return self.t_s

    def set(self, t_s: float) -> None:
        self.t_s = float(t_s)

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s


def clock_from_env(speed: float | None, epoch_s: float | None) -> ScaledWallClock:
    """Flags win over FORMATION_SPEED / FORMATION_EPOCH; defaults are real time from now."""
    if speed is None:
        env = os.environ.get("FORMATION_SPEED")
        speed = float(env) if env else 1.0
    if epoch_s is None:
        env = os.environ.get("FORMATION_EPOCH")
        epoch_s = float(env) if env else None
    return ScaledWallClock(speed, epoch_s)
