"""PX4's attitude loop (AttitudeControl): quaternion error with reduced attitude first, yaw weighted.

All quaternions are w-first, body FRD -> NED. The loop runs at the attitude rate (250 Hz by default),
so it may use tuples and small helper functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AttitudeGains:
    """PX4 MC_ROLL_P, MC_PITCH_P, MC_YAW_P (1/s), MC_YAW_WEIGHT, rate limits (deg/s)."""

    p: tuple[float, float, float] = (6.5, 6.5, 2.8)
    yaw_weight: float = 0.4
    rate_max_deg_s: tuple[float, float, float] = (220.0, 220.0, 200.0)


def q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def q_conj(q):
    return (q[0], -q[1], -q[2], -q[3])


def q_normalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def q_canonical(q):
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def q_body_z(q):
    """Third column of the rotation matrix: body z axis expressed in NED."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def q_from_two_vectors(src, dst):
    """Shortest rotation taking unit vector src onto unit vector dst."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if dot < -0.99999:
        # Opposite vectors: any axis orthogonal to src.
        ax = (0.0, -src[2], src[1]) if abs(src[0]) < 0.9 else (-src[2], 0.0, src[0])
        return q_normalize((0.0, *ax))
    return q_normalize((1.0 + dot, cx, cy, cz))


def q_from_euler(roll, pitch, yaw):
    """ZYX Euler angles (rad) -> quaternion, as PX4's Quatf(Eulerf)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def q_to_euler(q):
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class AttitudeController:
    def __init__(self, gains: AttitudeGains = AttitudeGains()):
        self.g = gains
        yw = min(1.0, max(0.0, gains.yaw_weight))
        self.yaw_w = yw
        # PX4 compensates the yaw weight in the gain, so small yaw errors see MC_YAW_P.
        self.k = (gains.p[0], gains.p[1], gains.p[2] / yw if yw > 1e-4 else gains.p[2])
        self.rate_max = tuple(math.radians(r) for r in gains.rate_max_deg_s)

    def update(self, q, qd, yaw_rate_ff=0.0):
        """Body-rate setpoint (rad/s, FRD) that turns attitude q towards qd."""
        e_z = q_body_z(q)
        e_z_d = q_body_z(qd)
        qd_red = q_from_two_vectors(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            # Roll or pitch by 180 deg: the reduced attitude is ill-defined, take the full one.
            qd_red = qd
        else:
            qd_red = q_mul(qd_red, q)
        q_mix = q_canonical(q_mul(q_conj(qd_red), qd))
        w = max(-1.0, min(1.0, q_mix[0]))
        z = max(-1.0, min(1.0, q_mix[3]))
        yw = self.yaw_w
        qd_full = q_mul(qd_red, (math.cos(yw * math.acos(w)), 0.0, 0.0, math.sin(yw * math.asin(z))))
        qe = q_canonical(q_mul(q_conj(q), qd_full))
        k = self.k
        rmax = self.rate_max
        rates = []
        for i in range(3):
            r = 2.0 * qe[i + 1] * k[i]
            rates.append(max(-rmax[i], min(rmax[i], r)))
        if yaw_rate_ff:
            # Feed-forward is a world-z rate: map it into the body frame (PX4 does the same).
            w_, x_, y_, z_ = q
            bz = (2.0 * (x_ * z_ - w_ * y_), 2.0 * (y_ * z_ + w_ * x_), 1.0 - 2.0 * (x_ * x_ + y_ * y_))
            rates = [max(-rmax[i], min(rmax[i], rates[i] + bz[i] * yaw_rate_ff)) for i in range(3)]
        return rates
