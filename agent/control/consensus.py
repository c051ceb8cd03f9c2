"""Formation-tracking laws of section 4 for one vehicle, as each agent computes them onboard.

World frame, z up, SI units. For follower i with parents N_i (edge j -> i, weight k_ji):

    e_i = sum_j k_ji [ (p_i - p_j) - d_ij(t) ]        d_ij = delta_i(t) - delta_j(t)   (m/s^2 per 1/s^2)
    f_i = sum_j k_ji [ (v_i - v_j) - d'_ij(t) ]
    s_i = integral of e_i dt                          (local integrator; = sum_j k_ji g~_ij of eq. 12)
    u_i = p''_i^d(t) - e_i - gamma f_i - zeta s_i     (eq. 11 when zeta = 0, eq. 12 otherwise)

Only relative quantities enter (the displacement-based approach). The leader uses eq. 14 on its own state.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

from agent.control.vec import Vec3


class ParentTerm(NamedTuple):
    """What follower i knows about one parent j at this instant. Immutable; a NamedTuple, not a frozen
    dataclass, as one is built per parent per tick (a frozen dataclass's __init__ costs ~4x as much)."""

    k: float  # edge weight k_ji, 1/s^2
    p: Vec3  # parent position p_j, m
    v: Vec3  # parent velocity v_j, m/s
    d: Vec3  # desired relative position d_ij = delta_i - delta_j, m
    dd: Vec3  # its derivative d'_ij, m/s


def consensus_errors(p_i: Vec3, v_i: Vec3, parents: Iterable[ParentTerm]) -> tuple[Vec3, Vec3]:
    """(e_i, f_i): the weighted formation errors of eq. 11 (position, m/s^2 units once weighted; velocity)."""
    ex = ey = ez = fx = fy = fz = 0.0
    for j in parents:
        k = j.k
        ex += k * (p_i[0] - j.p[0] - j.d[0])
        ey += k * (p_i[1] - j.p[1] - j.d[1])
        ez += k * (p_i[2] - j.p[2] - j.d[2])
        fx += k * (v_i[0] - j.v[0] - j.dd[0])
        fy += k * (v_i[1] - j.v[1] - j.dd[1])
        fz += k * (v_i[2] - j.v[2] - j.dd[2])
    return (ex, ey, ez), (fx, fy, fz)


def follower_accel(a_des: Vec3, e: Vec3, f: Vec3, s: Vec3, gamma: float, zeta: float) -> Vec3:
    """Eq. 11 (zeta = 0) / eq. 12: u_i = p''_i^d - e_i - gamma f_i - zeta s_i, m/s^2 (before saturation)."""
    return (
        a_des[0] - e[0] - gamma * f[0] - zeta * s[0],
        a_des[1] - e[1] - gamma * f[1] - zeta * s[1],
        a_des[2] - e[2] - gamma * f[2] - zeta * s[2],
    )


def leader_accel(a_des: Vec3, p_err: Vec3, v_err: Vec3, i_err: Vec3, kp: float, kv: float, ki: float) -> Vec3:
    """Eq. 14: u_1 = p''_1^d - Kp p~_1 - Kv v~_1 - Ki int p~_1 dt (p~ = p - p^d, v~ = v - v^d), m/s^2."""
    return (
        a_des[0] - kp * p_err[0] - kv * v_err[0] - ki * i_err[0],
        a_des[1] - kp * p_err[1] - kv * v_err[1] - ki * i_err[1],
        a_des[2] - kp * p_err[2] - kv * v_err[2] - ki * i_err[2],
    )


def goal_seeking_term(alpha: float, beta: float, theta: float, k_alpha: float, k_beta: float,
                      k_theta: float, gamma: float, zeta: float, k_g: int = 1) -> float:
    """Eq. 13: mu_i^G = -k_i^G [K_alpha alpha_i + zeta K_theta theta_i + gamma K_beta beta_i] (one axis).

    With k_g = 1 on the leader this is eq. 14's PID: Kp = K_alpha, Ki = zeta K_theta, Kv = gamma K_beta.
    """
    return -k_g * (k_alpha * alpha + zeta * k_theta * theta + gamma * k_beta * beta)


def integrate(s: Vec3, e: Vec3, dt: float, *, u_raw: Vec3 | None = None, sat_xy: bool = False,
              sat_z: bool = False, mode: str = "none", limit: float = float("inf")) -> Vec3:
    """One step of the local integrator s_i += e_i dt, with optional anti-windup (section 7.1's cure).

    mode "conditional": while a channel is saturated (horizontal: eq. 17's xy limit, vertical: its z limit),
    integrate only where doing so drives u back out of saturation. Since d(u)/d(s) = -zeta, a step e dt
    deepens saturation exactly when e . u_raw < 0 on that channel, so that step is skipped.
    mode "clamp": each axis of s is clipped to [-limit, limit] (m s). "both": the two. "none": plain sum.
    """
    cond = mode in ("conditional", "both")
    nx, ny, nz = s[0] + e[0] * dt, s[1] + e[1] * dt, s[2] + e[2] * dt
    if cond and u_raw is not None:
        if sat_xy and e[0] * u_raw[0] + e[1] * u_raw[1] < 0.0:
            nx, ny = s[0], s[1]
        if sat_z and e[2] * u_raw[2] < 0.0:
            nz = s[2]
    if mode in ("clamp", "both"):
        nx = min(max(nx, -limit), limit)
        ny = min(max(ny, -limit), limit)
        nz = min(max(nz, -limit), limit)
    return (nx, ny, nz)
