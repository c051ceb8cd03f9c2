"""Frame conversions at the simulator's edges: project world ENU / body FLU <-> MAVLink NED / FRD.

north = y, east = x, down = -z; yaw_ned = 90 deg - yaw_enu; quaternions w first.
"""

from __future__ import annotations

import math

from sim.attitude_control import q_canonical, q_mul

_S = math.sqrt(0.5)
Q_ENU_FROM_NED = (0.0, _S, _S, 0.0)  # rotation by pi about (1, 1, 0)/sqrt(2): its own inverse
Q_FRD_FROM_FLU = (0.0, 1.0, 0.0, 0.0)  # rotation by pi about x


def enu_to_ned(v):
    return (v[1], v[0], -v[2])


def ned_to_enu(v):
    return (v[1], v[0], -v[2])


def yaw_enu_to_ned(yaw_rad: float) -> float:
    return math.atan2(math.sin(0.5 * math.pi - yaw_rad), math.cos(0.5 * math.pi - yaw_rad))


def q_ned_frd_to_enu_flu(q):
    """Attitude body FRD -> NED into body FLU -> ENU (the same physical attitude), w >= 0."""
    return q_canonical(q_mul(q_mul(Q_ENU_FROM_NED, q), Q_FRD_FROM_FLU))


def q_enu_flu_to_ned_frd(q):
    """The inverse map; both fixed rotations are their own inverses."""
    return q_canonical(q_mul(q_mul(Q_ENU_FROM_NED, q), Q_FRD_FROM_FLU))
