"""The run clock of DESIGN.md ("Clock"): one clock per run, the same in every process.

t = epoch + speed * (time.time() - epoch). With speed 1 this is the wall clock (real vehicles keep it in
sync by NTP/PTP); in simulation every process started by the launcher gets the same epoch and speed
(flags `--epoch/--speed` or FORMATION_EPOCH / FORMATION_SPEED), so their clocks agree. Wire timestamps,
the formation clock, staleness and timeouts all read this clock; only Zenoh's own timers stay in wall time.

`ManualClock` only moves when told to: unit tests and the launcher's lockstep `--inproc` mode.
Every component takes a clock argument; nothing here reads the time at import.

TEST ONLY: FORMATION_CLOCK_OFFSET_S (seconds, may be negative) adds a constant to this process's run clock,
as if its host's wall clock were that far off; the tests use it to check that agents measure their parents'
clock offsets (`OffsetEstimator`) and refuse `start` beyond `comms.max_clock_offset_ms`. Never set it on a
vehicle: fix the host's clock instead (docs/DEPLOY.md, "Time").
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

    def __init__(self, speed: float = 1.0, epoch_s: float | None = None, offset_s: float = 0.0):
        if not (isinstance(speed, int | float) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
        self.speed = float(speed)
        self.epoch_s = time.time() if epoch_s is None else float(epoch_s)
        if not math.isfinite(self.epoch_s):
            raise ValueError(f"epoch must be finite, got {epoch_s!r}")
        if not (isinstance(offset_s, int | float) and math.isfinite(offset_s)):
            raise ValueError(f"clock offset must be finite, got {offset_s!r}")
        self.offset_s = float(offset_s)  # test only (FORMATION_CLOCK_OFFSET_S): a deliberately wrong clock

    def now(self) -> float:
        return self.epoch_s + self.speed * (time.time() - self.epoch_s) + self.offset_s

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
    try:
        offset_s = float(env.get("FORMATION_CLOCK_OFFSET_S") or 0.0)
    except ValueError:
        raise ValueError("FORMATION_CLOCK_OFFSET_S must be a number (seconds; test only)") from None
    return RunClock(1.0 if speed is None else speed, epoch_s, offset_s)


# --------------------------------------------------------------------------------- clock offsets


class OffsetEstimator:
    """NTP-style offset of one remote clock against ours, from ping-pong exchanges.

    One exchange: we read our clock t0, ask; the remote answers with its clock t1; we read t2 on arrival.
    offset = t1 - (t0 + t2) / 2 (remote minus ours; exact when both legs take equally long), rtt = t2 - t0,
    error bound |offset error| <= rtt / 2. Of the last `window` exchanges the one with the smallest rtt is
    used (NTP's clock filter: the fastest exchange is the least disturbed by queueing). Samples older than
    `max_age_s` (our clock) are forgotten, so a remote that stopped answering ends as "unknown" (None).
    """

    def __init__(self, window: int = 8, max_age_s: float = 10.0):
        self.window = window
        self.max_age_s = max_age_s
        self._samples: list[tuple[float, float, float]] = []  # (t2, offset, rtt)

    def add(self, t0: float, t1: float, t2: float) -> None:
        rtt = t2 - t0
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)) or rtt < 0:
            return
        self._samples.append((t2, t1 - 0.5 * (t0 + t2), rtt))
        del self._samples[:-self.window]

    def _best(self, now: float) -> tuple[float, float, float] | None:
        live = [s for s in self._samples if now - s[0] <= self.max_age_s]
        return min(live, key=lambda s: s[2]) if live else None

    def offset(self, now: float) -> float | None:
        """Remote clock minus ours, s (None until an exchange succeeded, or when all are too old)."""
        b = self._best(now)
        return None if b is None else b[1]

    def rtt(self, now: float) -> float | None:
        b = self._best(now)
        return None if b is None else b[2]

    def certain_offset(self, now: float) -> float | None:
        """The least |offset| consistent with the best exchange: max(0, |offset| - rtt / 2), s.

        The NTP error bound makes this a lower bound on the true |offset|, so a check against it never
        refuses because of a slow, lopsided exchange (a loaded machine) rather than a real clock error."""
        b = self._best(now)
        return None if b is None else max(0.0, abs(b[1]) - 0.5 * b[2])

    @property
    def count(self) -> int:
        return len(self._samples)
