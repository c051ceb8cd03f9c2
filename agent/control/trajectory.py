"""Formation trajectories: the centre c(t) and the slots delta_i(t), with exact first and second derivatives.

The desired position of vehicle i is p_i^d(t) = c(t) + delta_i(t) (section 4), so the desired relative
position is p_ij^d = delta_i - delta_j. Every trajectory here is world frame (z up), metres, seconds of
formation time (t = 0 when the formation phase starts); `at(t)` returns (p, v, a) as 3-tuples in m, m/s,
m/s^2. Before t = 0 every trajectory holds its t = 0 position at rest.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from agent.control.vec import ZERO, Vec3, add

PVA = tuple[Vec3, Vec3, Vec3]


def min_jerk(t: float, t0: float, t1: float, p0: Vec3, p1: Vec3) -> PVA:
    """Minimum-jerk segment from rest at p0 (t0) to rest at p1 (t1): s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5."""
    span = t1 - t0
    tau = min(max((t - t0) / span, 0.0), 1.0)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / span
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (span * span)
    d = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
    return (
        (p0[0] + s * d[0], p0[1] + s * d[1], p0[2] + s * d[2]),
        (ds * d[0], ds * d[1], ds * d[2]),
        (dds * d[0], dds * d[1], dds * d[2]),
    )


@dataclass(frozen=True)
class Static:
    """A fixed point (a static centre or a static slot offset)."""

    position: Vec3

    def at(self, t: float) -> PVA:
        return self.position, ZERO, ZERO


@dataclass(frozen=True)
class Waypoints:
    """Rest-to-rest minimum-jerk segments through (t, x, y, z) points; holds the first/last point outside."""

    points: tuple[tuple[float, float, float, float], ...]

    def at(self, t: float) -> PVA:
        pts = self.points
        if t <= pts[0][0]:
            return pts[0][1:], ZERO, ZERO
        if t >= pts[-1][0]:
            return pts[-1][1:], ZERO, ZERO
        k = bisect.bisect_right([p[0] for p in pts], t) - 1
        a, b = pts[k], pts[k + 1]
        return min_jerk(t, a[0], b[0], a[1:], b[1:])


@dataclass(frozen=True)
class Shuttle:
    """Back and forth along `axis`: c = c0 + axis A sin(2 pi t / T) for `cycles` periods, then stop.

    The velocity profile is sinusoidal, A (2 pi / T) cos(2 pi t / T); at the stop it drops to zero at once
    (the discontinuity the paper's experiment 2 describes: a new convergence starts there).
    """

    position: Vec3
    axis: Vec3
    amplitude: float
    period: float
    cycles: float

    def at(self, t: float) -> PVA:
        end = self.cycles * self.period
        w = 2.0 * math.pi / self.period
        tt = min(max(t, 0.0), end)
        s = self.amplitude * math.sin(w * tt)
        moving = 0.0 <= t < end
        ds = self.amplitude * w * math.cos(w * tt) if moving else 0.0
        dds = -self.amplitude * w * w * math.sin(w * tt) if moving else 0.0
        ax = self.axis
        return (
            add(self.position, (s * ax[0], s * ax[1], s * ax[2])),
            (ds * ax[0], ds * ax[1], ds * ax[2]),
            (dds * ax[0], dds * ax[1], dds * ax[2]),
        )


@dataclass(frozen=True)
class Orbit:
    """Slot on a circle of `radius` about the centre at height `altitude`, phase `phase_rad` at t = 0.

    Counter-clockwise seen from above (z up) at 2 pi / period rad/s; after `duration` s (if set) it freezes.
    """

    radius: float
    period: float
    altitude: float
    phase_rad: float
    duration: float | None = None

    def at(self, t: float) -> PVA:
        w = 2.0 * math.pi / self.period
        end = math.inf if self.duration is None else self.duration
        tt = min(max(t, 0.0), end)
        moving = 0.0 <= t < end
        th = self.phase_rad + w * tt
        c, s = math.cos(th), math.sin(th)
        r = self.radius
        p = (r * c, r * s, self.altitude)
        if not moving:
            return p, ZERO, ZERO
        return p, (-r * w * s, r * w * c, 0.0), (-r * w * w * c, -r * w * w * s, 0.0)


def desired(centre, slot, t: float) -> PVA:
    """p_i^d = c(t) + delta_i(t) and its first two derivatives."""
    cp, cv, ca = centre.at(t)
    sp, sv, sa = slot.at(t)
    return add(cp, sp), add(cv, sv), add(ca, sa)
