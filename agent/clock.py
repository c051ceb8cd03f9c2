"""The run clock of DESIGN.md ("Clock"): one clock per run, the same in every process.

t = epoch + speed * (time.time() - epoch). With speed 1 this is the wall clock (real vehicles keep it in
sync by NTP/PTP); in simulation every process started by the launcher gets the same epoch and speed
(flags `--epoch/--speed` or FORMATION_EPOCH / FORMATION_SPEED), so their clocks agree. Wire timestamps,
the formation clock, staleness and timeouts all read this clock; only Zenoh's own timers stay in wall time.

`ManualClock` only moves when told to: unit tests and the launcher's lockstep `--inproc` mode.
Every component takes a clock argument; nothing here reads the time at import.
"""

from __future__ import annotations

import math
import os
import time
from typing import Protocol


class Clock(Protocol):
    speed: float

    def now(self) -> float:
        """Run time, seconds."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until run time t_s (returns at once if it is past)."""
        ...


class RunClock:
    """The scaled wall clock t = epoch + speed (time.time() - epoch)."""

    def __init__(self, speed: float = 1.0, epoch_s: float | None = None):
        if not (isinstance(speed, int | float) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
        self.speed = float(speed)
        self.epoch_s = time.time() if epoch_s is None else float(epoch_s)
        if not math.isfinite(self.epoch_s):
            raise ValueError(f"epoch must be finite, got {epoch_s!r}")

    def now(self) -> float:
        return self.epoch_s + self.speed * (time.time() - self.epoch_s)

    def wall_until(self, t_s: float) -> float:
        """Wall-clock seconds until run time t_s (negative when already past)."""
        return (t_s - self.now()) / self.speed

    def sleep_until(self, t_s: float) -> None:
        # time.sleep can return early on some platforms; loop on the clock itself.
        while True:
            w = self.wall_until(t_s)
            if w <= 0.0:
                return
            time.sleep(w)


class ManualClock:
    """A clock that only moves when told to. `sleep_until` jumps forward (a lockstep driver's sleep)."""

    speed = 1.0

    def __init__(self, t_s: float = 0.0):
        self.t_s = float(t_s)

    def now(self) -> float:
        return self.t_s

    def set(self, t_s: float) -> None:
        self.t_s = float(t_s)

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s

    def sleep_until(self, t_s: float) -> None:
        if t_s > self.t_s:
            self.t_s = float(t_s)


def clock_from_args(speed: float | None = None, epoch_s: float | None = None,
                    env: dict[str, str] | None = None) -> RunClock:
    """Flags win over FORMATION_SPEED / FORMATION_EPOCH; the defaults are real time from now.

    Raises ValueError with a one-line message on a bad value (the CLI turns it into exit status 2).
    """
    env = os.environ if env is None else env
    try:
        if speed is None and env.get("FORMATION_SPEED"):
            speed = float(env["FORMATION_SPEED"])
        if epoch_s is None and env.get("FORMATION_EPOCH"):
            epoch_s = float(env["FORMATION_EPOCH"])
    except ValueError:
        raise ValueError("FORMATION_SPEED / FORMATION_EPOCH must be numbers") from None
    return RunClock(1.0 if speed is None else speed, epoch_s)
