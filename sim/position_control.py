"""PX4's position controller (PositionControl) as far as an offboard computer sees it, NED.

position -> velocity (P) -> acceleration (PID) -> thrust vector (hover thrust, tilt limit) -> attitude +
collective thrust. A setpoint axis that is NaN is simply not controlled at that level, which is how PX4
treats acceleration-only or velocity-only offboard setpoints. Plus the hover-thrust estimator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.physics import GRAVITY_M_S2

NAN = float("nan")


@dataclass(frozen=True)
class PositionGains:
    """PX4 MPC_* defaults."""

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    xy_vel_i: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    xy_vel_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i: float = 2.0  # MPC_Z_VEL_I_ACC
    z_vel_d: float = 0.0  # MPC_Z_VEL_D_ACC
    xy_vel_max_m_s: float = 12.0  # MPC_XY_VEL_MAX
    z_vel_max_up_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    thr_min: float = 0.12  # MPC_THR_MIN
    thr_max: float = 1.0  # MPC_THR_MAX
    thr_xy_margin: float = 0.3  # MPC_THR_XY_MARG
    int_limit_m_s2: float = 4.0  # clamp of the velocity integrator (acceleration units)


def thrust_from_accel(an, ae, ad, hover, tilt_max_rad, g: PositionGains):
    """Acceleration setpoint (NED, kinematic, no gravity) -> normalised thrust vector (NED, up = -z).

    Returns the thrust vector and whether a limit (tilt, min/max thrust) changed it.
    """
    # MPC_ACC_DECOUPLE: horizontal acceleration tilts, vertical scales the collective.
    bx, by, bz = -an, -ae, GRAVITY_M_S2
    n = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / n, by / n, bz / n
    limited = False
    # Tilt limit: rotate body_z towards vertical (bz is the cosine of the tilt).
    cos_max = math.cos(tilt_max_rad)
    if bz < cos_max:
        h = math.sqrt(bx * bx + by * by)
        s = math.sin(tilt_max_rad)
        bx, by, bz = bx / h * s, by / h * s, cos_max
        limited = True
    collective = ad * (hover / GRAVITY_M_S2) - hover  # negative = upwards
    collective /= bz
    if collective > -g.thr_min:
        collective = -g.thr_min
        limited = True
    tx, ty, tz = bx * collective, by * collective, bz * collective
    # Vertical thrust first, keep a margin for horizontal control (MPC_THR_XY_MARG).
    tz = max(tz, -g.thr_max)
    xy = math.sqrt(tx * tx + ty * ty)
    allocated_xy = min(xy, g.thr_xy_margin)
    tz_floor = -math.sqrt(max(0.0, g.thr_max * g.thr_max - allocated_xy * allocated_xy))
    if tz < tz_floor:
        tz = tz_floor
        limited = True
    xy_max = math.sqrt(max(0.0, g.thr_max * g.thr_max - tz * tz))
    if xy > xy_max:
        k = xy_max / xy
        tx, ty = tx * k, ty * k
        limited = True
    return (tx, ty, tz), limited


def attitude_from_thrust(tx, ty, tz, yaw):
    """PX4 bodyzToAttitude: body z opposite the thrust, heading from yaw. Returns (q, |thrust|)."""
    mag = math.sqrt(tx * tx + ty * ty + tz * tz)
    if mag > 1e-9:
        zx, zy, zz = -tx / mag, -ty / mag, -tz / mag
    else:
        zx, zy, zz = 0.0, 0.0, 1.0
    # y_C: the heading's y axis in the horizontal plane; body x = y_C x body z.
    yx, yy = -math.sin(yaw), math.cos(yaw)
    xx, xy_, xz = yy * zz, -yx * zz, yx * zy - yy * zx
    if zz < 0.0:
        xx, xy_, xz = -xx, -xy_, -xz
    n = math.sqrt(xx * xx + xy_ * xy_ + xz * xz)
    xx, xy_, xz = xx / n, xy_ / n, xz / n
    # body y = body z x body x
    yx_, yy_, yz_ = zy * xz - zz * xy_, zz * xx - zx * xz, zx * xy_ - zy * xx
    return _q_from_columns((xx, xy_, xz), (yx_, yy_, yz_), (zx, zy, zz)), mag


def _q_from_columns(c0, c1, c2):
    """Rotation matrix with columns c0, c1, c2 -> quaternion (Shepperd's method)."""
    r00, r10, r20 = c0
    r01, r11, r21 = c1
    r02, r12, r22 = c2
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)


def _vel_axis(ff, v_sp, v, integ, kp, ki, kd, acc_meas, lim, dt, saturated):
    """One axis of the velocity PID: (acceleration setpoint, new integrator). A NaN v_sp is not controlled:
    the feed-forward alone, integrator reset."""
    ff = ff if ff == ff else 0.0
    if v_sp != v_sp:
        return ff, 0.0
    e = v_sp - v
    acc = ff + kp * e + integ - kd * acc_meas
    if not saturated:
        integ = max(-lim, min(lim, integ + ki * e * dt))
    return acc, integ


class PositionController:
    """Per-axis NaN-aware cascade. `update` returns the acceleration setpoint (NED, m/s^2)."""

    def __init__(self, gains: PositionGains = PositionGains()):
        self.g = gains
        self.reset()

    def reset(self) -> None:
        self.int_n = self.int_e = self.int_d = 0.0

    def update(self, pos, vel, acc_meas, pos_sp, vel_sp, acc_ff, dt, saturated=False,
               vel_limits=None):
        # Per axis (north, east, down) without index lists and temporary lists: it runs every outer tick.
        # The same arithmetic in the same order as the loop it replaces (bit-identical results).
        g = self.g
        xy_max, up_max, dn_max = vel_limits or (g.xy_vel_max_m_s, g.z_vel_max_up_m_s, g.z_vel_max_dn_m_s)
        vn, ve, vd = vel_sp
        p = pos_sp[0]
        if p == p:  # not NaN
            vn = (0.0 if vn != vn else vn) + g.xy_p * (p - pos[0])
        p = pos_sp[1]
        if p == p:
            ve = (0.0 if ve != ve else ve) + g.xy_p * (p - pos[1])
        p = pos_sp[2]
        if p == p:
            vd = (0.0 if vd != vd else vd) + g.z_p * (p - pos[2])
        # Velocity limits: horizontal norm, vertical up/down separately.
        if vn == vn and ve == ve:
            h = math.hypot(vn, ve)
            if h > xy_max:
                vn, ve = vn * xy_max / h, ve * xy_max / h
        if vd == vd:
            vd = max(-up_max, min(dn_max, vd))
        lim = g.int_limit_m_s2
        an, self.int_n = _vel_axis(acc_ff[0], vn, vel[0], self.int_n, g.xy_vel_p, g.xy_vel_i, g.xy_vel_d,
                                   acc_meas[0], lim, dt, saturated)
        ae, self.int_e = _vel_axis(acc_ff[1], ve, vel[1], self.int_e, g.xy_vel_p, g.xy_vel_i, g.xy_vel_d,
                                   acc_meas[1], lim, dt, saturated)
        ad, self.int_d = _vel_axis(acc_ff[2], vd, vel[2], self.int_d, g.z_vel_p, g.z_vel_i, g.z_vel_d,
                                   acc_meas[2], lim, dt, saturated)
        return [an, ae, ad]


class HoverThrustEstimator:
    """Slow estimate of the thrust that holds hover, from vertical thrust and measured acceleration.

    PX4's estimator (MPC_USE_HTE) is a one-state Kalman filter; a gated first-order filter with a few
    seconds' time constant gives the same steady state (mass and thrust-scale errors are absorbed in
    position-controlled modes) at a fraction of the cost.
    """

    def __init__(self, hover: float, tau_s: float = 2.0, lo: float = 0.1, hi: float = 0.9):
        self.hover = hover
        self.tau_s = tau_s
        self.lo, self.hi = lo, hi

    def update(self, thrust_vertical: float, acc_down: float, dt: float) -> float:
        # Model: acc_down = g - g * T_z / hover  ->  hover = g T_z / (g - acc_down).
        den = GRAVITY_M_S2 - acc_down
        if thrust_vertical > 0.05 and abs(acc_down) < 3.0 and den > 1.0:
            meas = GRAVITY_M_S2 * thrust_vertical / den
            self.hover += (dt / (self.tau_s + dt)) * (meas - self.hover)
            self.hover = min(self.hi, max(self.lo, self.hover))
        return self.hover
