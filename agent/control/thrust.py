"""Multirotor tracking control of section 5: acceleration <-> thrust and attitude, and the input limits.

World frame z up (e3 up, gravity -g e3); body frame z along the thrust; ZYX Euler angles (yaw psi, pitch
theta, roll phi), R = R_z(psi) R_y(theta) R_x(phi) rotates body -> world. Quaternions are w-first.
"""

from __future__ import annotations

import math

from agent.control.vec import Vec3

G = 9.80665  # m/s^2, standard gravity (PX4's CONSTANTS_ONE_G)


def thrust_attitude_from_accel(u: Vec3, psi: float, mass: float = 1.0) -> tuple[float, float, float]:
    """Eq. 16: (T, phi, theta) such that R_y(theta) R_x(phi) T e3 = u* = m R_z(psi)^T (u + g e3).

    tan(theta) = u1*/u3*, -tan(phi) = u2*/sqrt(u1*^2 + u3*^2), T = ||u*|| (N when mass is in kg; with
    mass = 1 it is the specific thrust in m/s^2). When u1* = u3* = 0 the pitch is not determined by u:
    theta = 0 is chosen (and phi = -+pi/2 if u2* != 0, level if u* = 0, i.e. free fall with T = 0).
    """
    ax, ay, az = u[0], u[1], u[2] + G
    c, s = math.cos(psi), math.sin(psi)
    u1 = mass * (c * ax + s * ay)
    u2 = mass * (-s * ax + c * ay)
    u3 = mass * az
    t = math.sqrt(u1 * u1 + u2 * u2 + u3 * u3)
    if u1 == 0.0 and u3 == 0.0:
        theta = 0.0
        phi = 0.0 if u2 == 0.0 else -math.copysign(math.pi / 2.0, u2)
        return t, phi, theta
    theta = math.atan2(u1, u3)
    phi = -math.atan2(u2, math.hypot(u1, u3))
    return t, phi, theta


def accel_from_thrust_attitude(thrust: float, phi: float, theta: float, psi: float, mass: float = 1.0) -> Vec3:
    """Eq. 15, the inverse of eq. 16: v' = (T/m) R e3 - g e3, m/s^2."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    # R e3 for R = Rz(psi) Ry(theta) Rx(phi): third column.
    bx = cp * st * cf + sp * sf
    by = sp * st * cf - cp * sf
    bz = ct * cf
    a = thrust / mass
    return (a * bx, a * by, a * bz - G)


def quaternion_from_euler(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of R = R_z(psi) R_y(theta) R_x(phi) (ZYX, body -> world)."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def normalised_thrust(specific_thrust: float, hover_thrust: float) -> float:
    """Normalised collective thrust in [0, 1] for PX4's SET_ATTITUDE_TARGET: hover_thrust * (T/m) / g.

    With a linearised thrust curve (THR_MDL_FAC), normalised thrust is proportional to force and the
    hover value (MPC_THR_HOVER) produces m g; so T_max / m = g / hover_thrust.
    """
    return min(max(hover_thrust * specific_thrust / G, 0.0), 1.0)


def max_specific_thrust(hover_thrust: float) -> float:
    """T_max / m in m/s^2 implied by the hover thrust: g / hover_thrust."""
    return G / hover_thrust


def a_xy_max(t_max_per_mass: float, a_z_max: float) -> float:
    """Eq. 17: a_xy^max = sqrt((T_max/m)^2 - (g + a_z^max)^2), m/s^2 (0 if the vertical headroom uses it all)."""
    rem = t_max_per_mass * t_max_per_mass - (G + a_z_max) ** 2
    return math.sqrt(rem) if rem > 0.0 else 0.0


def saturate(u: Vec3, t_max_per_mass: float, a_z_max: float, a_xy_cap: float | None = None,
             tilt_max: float | None = None) -> tuple[Vec3, bool, bool]:
    """Section 5.1 / eq. 17: vertical first, horizontal from the thrust left over. Returns (u_sat, sat_xy, sat_z).

    |u_z| <= a_z_max (also > -g: thrust cannot pull down, and <= T_max/m - g), then
    ||u_xy|| <= min(eq. 17's a_xy_max, a_xy_cap, tan(tilt_max) (g + u_z)) with its direction kept.
    tilt_max in radians.
    """
    uz = u[2]
    lo = max(-a_z_max, -G + 0.05)
    hi = min(a_z_max, t_max_per_mass - G)  # a headroom beyond T_max cannot be flown either
    sat_z = uz > hi or uz < lo
    uz = min(max(uz, lo), hi)
    lim = a_xy_max(t_max_per_mass, a_z_max)
    if a_xy_cap is not None:
        lim = min(lim, a_xy_cap)
    if tilt_max is not None:
        lim = min(lim, math.tan(tilt_max) * (G + uz))
    h = math.hypot(u[0], u[1])
    if h > lim:
        f = lim / h
        return (u[0] * f, u[1] * f, uz), True, sat_z
    return (u[0], u[1], uz), False, sat_z
