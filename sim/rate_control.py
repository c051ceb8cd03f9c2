"""PX4's inner loop: body-rate PID (mc_rate_control) and quad-X allocation with airmode-off desaturation.

Torques are normalised actuator units, as in PX4: the allocator turns (roll, pitch, yaw, thrust) into four
motor commands in [0, 1]. Runs every physics step, so it is kept in plain floats and branch-light: the
desaturation passes only run when a motor actually leaves [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_K = 0.7071067811865476
# PX4 quad X effectiveness rows per motor (1 FR, 2 RL, 3 FL, 4 RR).
ROLL = (-_K, _K, _K, -_K)
PITCH = (_K, -_K, _K, -_K)
YAW = (1.0, 1.0, -1.0, -1.0)
ONES = (1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class RateGains:
    """PX4 MC_*RATE_* defaults (normalised torque per rad/s, per rad, per rad/s^2)."""

    p: tuple[float, float, float] = (0.15, 0.15, 0.2)
    i: tuple[float, float, float] = (0.2, 0.2, 0.1)
    d: tuple[float, float, float] = (0.003, 0.003, 0.0)
    i_limit: tuple[float, float, float] = (0.3, 0.3, 0.3)
    gyro_cutoff_hz: float = 40.0
    dterm_cutoff_hz: float = 20.0


def _desat_gain(vec, out, lo, hi):
    k_min = 0.0
    k_max = 0.0
    for v, o in zip(vec, out, strict=True):
        if abs(v) < 1e-6:
            continue
        if o < lo:
            k = (lo - o) / v
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if o > hi:
            k = (hi - o) / v
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


def _minimize_saturation(vec, out, lo, hi, reduce_only=False):
    k1 = _desat_gain(vec, out, lo, hi)
    if reduce_only and k1 > 0.0:
        return out
    out = [o + k1 * v for v, o in zip(vec, out, strict=True)]
    # A second, halved pass centres the remaining saturation between both limits.
    k2 = 0.5 * _desat_gain(vec, out, lo, hi)
    return [o + k2 * v for v, o in zip(vec, out, strict=True)]


def allocate_desaturated(thrust, roll, pitch, yaw):
    """PX4 mix_airmode_disabled: roll/pitch/thrust first (thrust only reduced), then roll, pitch;
    yaw added last with +15 % headroom; finally thrust reduced again. Outputs clipped to [0, 1]."""
    out = [thrust + roll * r + pitch * p for r, p in zip(ROLL, PITCH, strict=True)]
    out = _minimize_saturation(ONES, out, 0.0, 1.0, reduce_only=True)
    out = _minimize_saturation(ROLL, out, 0.0, 1.0)
    out = _minimize_saturation(PITCH, out, 0.0, 1.0)
    out = [o + yaw * y for o, y in zip(out, YAW, strict=True)]
    out = _minimize_saturation(YAW, out, 0.0, 1.15)
    out = _minimize_saturation(ONES, out, 0.0, 1.0, reduce_only=True)
    return [min(1.0, max(0.0, o)) for o in out]


class RateController:
    """Rate PID + allocation. `update` returns the four motor commands for one physics step.

    Integrator: limited per axis, frozen on the ground (PX4 resets it when landed), scaled down for
    large errors (PX4's i_factor) and not grown in a direction the allocator could not deliver.
    """

    def __init__(self, gains: RateGains, dt: float):
        self.g = gains
        self.dt = dt
        self.a_gyro = dt / (dt + 1.0 / (2.0 * math.pi * gains.gyro_cutoff_hz))
        self.a_d = dt / (dt + 1.0 / (2.0 * math.pi * gains.dterm_cutoff_hz))
        self.reset()

    def reset(self) -> None:
        self.gx = self.gy = self.gz = 0.0  # filtered gyro
        self.dx = self.dy = self.dz = 0.0  # filtered angular acceleration
        self.ix = self.iy = self.iz = 0.0
        self.sat = (0, 0, 0)  # per axis: +1 / -1 when the last allocation could not deliver that sign
        self.saturated = False

    def update(self, thrust, rsp_x, rsp_y, rsp_z, wx, wy, wz, landed):
        g = self.g
        dt = self.dt
        a = self.a_gyro
        gx = self.gx + a * (wx - self.gx)
        gy = self.gy + a * (wy - self.gy)
        gz = self.gz + a * (wz - self.gz)
        ad = self.a_d
        inv_dt = 1.0 / dt
        dx = self.dx + ad * ((gx - self.gx) * inv_dt - self.dx)
        dy = self.dy + ad * ((gy - self.gy) * inv_dt - self.dy)
        dz = self.dz + ad * ((gz - self.gz) * inv_dt - self.dz)
        self.gx, self.gy, self.gz = gx, gy, gz
        self.dx, self.dy, self.dz = dx, dy, dz
        ex, ey, ez = rsp_x - gx, rsp_y - gy, rsp_z - gz
        p, d = g.p, g.d
        ux = p[0] * ex + self.ix - d[0] * dx
        uy = p[1] * ey + self.iy - d[1] * dy
        uz = p[2] * ez + self.iz - d[2] * dz
        if landed:
            self.ix = self.iy = self.iz = 0.0
        else:
            self._integrate(ex, ey, ez)

        c1 = thrust - _K * ux + _K * uy + uz
        c2 = thrust + _K * ux - _K * uy + uz
        c3 = thrust + _K * ux + _K * uy - uz
        c4 = thrust - _K * ux - _K * uy - uz
        if 0.0 <= min(c1, c2, c3, c4) and max(c1, c2, c3, c4) <= 1.0:
            if self.saturated:
                self.saturated = False
                self.sat = (0, 0, 0)
            return c1, c2, c3, c4
        out = allocate_desaturated(thrust, ux, uy, uz)
        # What was delivered, projected back on each axis (rows are orthogonal).
        rx = sum(o * r for o, r in zip(out, ROLL, strict=True)) / 2.0
        ry = sum(o * r for o, r in zip(out, PITCH, strict=True)) / 2.0
        rz = sum(o * r for o, r in zip(out, YAW, strict=True)) / 4.0
        self.sat = tuple(0 if abs(u - r) < 1e-6 else (1 if u > r else -1)
                         for u, r in ((ux, rx), (uy, ry), (uz, rz)))
        self.saturated = True
        return out[0], out[1], out[2], out[3]

    def _integrate(self, ex, ey, ez):
        g = self.g
        dt = self.dt
        sat = self.sat
        lim = g.i_limit
        new = []
        for k, e in enumerate((ex, ey, ez)):
            cur = (self.ix, self.iy, self.iz)[k]
            if (sat[k] > 0 and e > 0) or (sat[k] < 0 and e < 0):
                new.append(cur)
                continue
            # PX4: integrate less when the error is large (avoids windup during flips), 400 deg/s scale.
            f = e / math.radians(400.0)
            f = max(0.0, 1.0 - f * f)
            v = cur + f * g.i[k] * e * dt
            new.append(v if abs(v) <= lim[k] else cur)
        self.ix, self.iy, self.iz = new
