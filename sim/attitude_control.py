"""PX4's attitude loop (AttitudeControl): quaternion error with reduced attitude first, yaw weighted.

All quaternions are w-first, body FRD -> NED. The loop runs at the attitude rate (250 Hz by default),
so it may use tuples and small helper functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim import kernel as K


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
    """The arithmetic is `sim.kernel.att_update` (plain Python, or numba-compiled when enabled)."""

    def __init__(self, gains: AttitudeGains = AttitudeGains()):
        self.g = gains
        yw = min(1.0, max(0.0, gains.yaw_weight))
        self.yaw_w = yw
        # PX4 compensates the yaw weight in the gain, so small yaw errors see MC_YAW_P.
        self.k = (gains.p[0], gains.p[1], gains.p[2] / yw if yw > 1e-4 else gains.p[2])
        self.rate_max = tuple(math.radians(r) for r in gains.rate_max_deg_s)
        pa = K.new_vector(K.NPA)
        for j, v in ((K.A_KX, self.k[0]), (K.A_KY, self.k[1]), (K.A_KZ, self.k[2]), (K.A_YAWW, yw),
                     (K.A_RMX, self.rate_max[0]), (K.A_RMY, self.rate_max[1]), (K.A_RMZ, self.rate_max[2])):
            pa[j] = float(v)
        self.params = pa

    def update(self, q, qd, yaw_rate_ff=0.0):
        """Body-rate setpoint (rad/s, FRD) that turns attitude q towards qd."""
        return list(K.att_update(self.params, q[0], q[1], q[2], q[3], qd[0], qd[1], qd[2], qd[3],
                                 float(yaw_rate_ff)))
