"""Rigid-body quadrotor (quad X) in the world NED frame with an FRD body: the plant PX4 would fly.

Internally NED/FRD because everything that touches the plant (PX4's controllers, MAVLink) is NED/FRD;
the world ENU frame of the project appears only at the edges (`sim.frames`). The step is written in
plain Python floats on purpose: numpy on 3-vectors costs 10-18x more per step at this size.

Motors: PX4 order 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW).
A normalised command c maps linearly to modelled thrust (PX4 with a linearised thrust curve):
w_cmd = w_max sqrt(curve(c)), curve(c) = c, or f c^2 + (1 - f) c for a thrust-curve disturbance.
Integration: exact first-order motors, semi-implicit Euler for the body; ground contact is a
constraint (clamp, zero inward velocity, friction holds the vehicle level), never a spring.
"""

from __future__ import annotations

import math

from sim.config import Disturbance, Model

GRAVITY_M_S2 = 9.80665

# Body FRD rotor positions in units of the arm, and the sign of each rotor's drag torque about body z
# (a CCW rotor seen from above pushes the body clockwise = positive yaw in FRD).
ROTOR_X = (1.0, -1.0, 1.0, -1.0)
ROTOR_Y = (1.0, -1.0, -1.0, 1.0)
ROTOR_YAW = (1.0, 1.0, -1.0, -1.0)


class QuadPlant:
    """State (NED / FRD, SI): position, velocity, attitude q (body -> NED, w first), body rates, rotors.

    `step(c1..c4, dt)` advances one physics step; after it `acc_*` holds the world acceleration of that
    step (used as the accelerometer-derived vertical acceleration by the hover-thrust estimator) and
    `on_ground` tells whether the contact constraint held the vehicle.
    """

    def __init__(self, model: Model, disturbance: Disturbance, north_m: float, east_m: float,
                 down_m: float, yaw_rad: float):
        self.model = model
        self.dist = disturbance
        self.mass_kg = model.mass_kg * disturbance.mass_scale
        self.ix, self.iy, self.iz = model.inertia_kg_m2
        self.k_thrust_true = model.k_thrust * disturbance.thrust_scale
        self.k_torque = model.k_torque_ratio * model.k_thrust * disturbance.thrust_scale
        self.arm_m = model.arm_m
        self.w_max = model.omega_max_rad_s
        self.curve_f = disturbance.thrust_curve_factor
        # Wind in NED: ENU (x east, y north, z up) -> (north, east, down).
        we, wn, wu = disturbance.wind_enu_m_s
        self.wind_n, self.wind_e, self.wind_d = wn, we, -wu
        fe, fn, fu = disturbance.wind_force_enu_n
        self.fext_n, self.fext_e, self.fext_d = fn, fe, -fu
        self.ground_down_m = down_m  # the vehicle starts on the ground: that surface is the ground
        self.pn, self.pe, self.pd = north_m, east_m, down_m
        self.vn = self.ve = self.vd = 0.0
        self.qw, self.qx, self.qy, self.qz = math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)
        self.wx = self.wy = self.wz = 0.0
        self.w1 = self.w2 = self.w3 = self.w4 = 0.0
        self.acc_n = self.acc_e = 0.0
        self.acc_d = 0.0
        self.on_ground = True
        self.thrust_n = 0.0  # total rotor thrust of the last step, N
        self._dt_cached = -1.0
        self._motor_alpha = 0.0

    def resting(self) -> bool:
        """On the ground with the rotors stopped and nothing that could move it: steps would be no-ops."""
        return (self.on_ground and self.w1 + self.w2 + self.w3 + self.w4 < 1.0 and self.qx == 0.0
                and self.qy == 0.0 and self.fext_d >= 0.0)

    def step(self, c1: float, c2: float, c3: float, c4: float, dt: float) -> None:
        if dt != self._dt_cached:
            self._dt_cached = dt
            self._motor_alpha = 1.0 - math.exp(-dt / self.model.motor_tau_s)
        a = self._motor_alpha
        w_max = self.w_max
        f = self.curve_f
        if f is None:
            s1, s2, s3, s4 = c1, c2, c3, c4
        else:
            g = 1.0 - f
            s1, s2, s3, s4 = f * c1 * c1 + g * c1, f * c2 * c2 + g * c2, f * c3 * c3 + g * c3, f * c4 * c4 + g * c4
        # Exact first-order motor response towards the commanded speed.
        w1 = self.w1 + a * (w_max * math.sqrt(s1) - self.w1)
        w2 = self.w2 + a * (w_max * math.sqrt(s2) - self.w2)
        w3 = self.w3 + a * (w_max * math.sqrt(s3) - self.w3)
        w4 = self.w4 + a * (w_max * math.sqrt(s4) - self.w4)
        self.w1, self.w2, self.w3, self.w4 = w1, w2, w3, w4
        w1, w2, w3, w4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4

        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        # Rotation body FRD -> NED.
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r02 = 2.0 * (qx * qz + qw * qy)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r12 = 2.0 * (qy * qz - qw * qx)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)

        kt = self.k_thrust_true
        t1, t2, t3, t4 = kt * w1, kt * w2, kt * w3, kt * w4
        if self.dist.ground_effect:
            t1, t2, t3, t4 = self._ground_effect(t1, t2, t3, t4, r20, r21, r22)
        thrust = t1 + t2 + t3 + t4
        self.thrust_n = thrust

        # Linear drag on airspeed, in body axes.
        m = self.model
        van, vae, vad = self.vn - self.wind_n, self.ve - self.wind_e, self.vd - self.wind_d
        bx = r00 * van + r10 * vae + r20 * vad
        by = r01 * van + r11 * vae + r21 * vad
        bz = r02 * van + r12 * vae + r22 * vad
        fx = -m.drag_xy * bx
        fy = -m.drag_xy * by
        fz = -m.drag_z * bz - thrust
        inv_m = 1.0 / self.mass_kg
        an = (r00 * fx + r01 * fy + r02 * fz + self.fext_n) * inv_m
        ae = (r10 * fx + r11 * fy + r12 * fz + self.fext_e) * inv_m
        ad = (r20 * fx + r21 * fy + r22 * fz + self.fext_d) * inv_m + GRAVITY_M_S2

        # Rotor torques, angular damping and the gyroscopic term of Euler's equations.
        arm = self.arm_m
        wx, wy, wz = self.wx, self.wy, self.wz
        kd = m.angular_damping
        ix, iy, iz = self.ix, self.iy, self.iz
        tx = arm * (-t1 + t2 + t3 - t4) - kd * wx
        ty = arm * (t1 - t2 + t3 - t4) - kd * wy
        tz = self.k_torque * (w1 + w2 - w3 - w4) - kd * wz
        wx += dt * (tx - (iz - iy) * wy * wz) / ix
        wy += dt * (ty - (ix - iz) * wz * wx) / iy
        wz += dt * (tz - (iy - ix) * wx * wy) / iz

        # Semi-implicit Euler: new velocity into position, new rates into attitude.
        vn = self.vn + an * dt
        ve = self.ve + ae * dt
        vd = self.vd + ad * dt
        pn = self.pn + vn * dt
        pe = self.pe + ve * dt
        pd = self.pd + vd * dt
        h = 0.5 * dt
        nw = qw + h * (-qx * wx - qy * wy - qz * wz)
        nx = qx + h * (qw * wx + qy * wz - qz * wy)
        ny = qy + h * (qw * wy - qx * wz + qz * wx)
        nz = qz + h * (qw * wz + qx * wy - qy * wx)
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        qw, qx, qy, qz = nw * inv, nx * inv, ny * inv, nz * inv

        if pd >= self.ground_down_m:
            # Contact: the ground pushes back, friction stops sliding and keeps the vehicle level.
            pd = self.ground_down_m
            vn = ve = vd = 0.0
            an = ae = ad = 0.0
            wx = wy = wz = 0.0
            if qx != 0.0 or qy != 0.0:
                yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                qw, qx, qy, qz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
            self.on_ground = True
        else:
            self.on_ground = False
        self.pn, self.pe, self.pd = pn, pe, pd
        self.vn, self.ve, self.vd = vn, ve, vd
        self.acc_n, self.acc_e, self.acc_d = an, ae, ad
        self.qw, self.qx, self.qy, self.qz = qw, qx, qy, qz
        self.wx, self.wy, self.wz = wx, wy, wz

    def _ground_effect(self, t1, t2, t3, t4, r20, r21, r22):
        """Cheeseman-Bennett per rotor at its own height above the ground, clamped at 0.5 R."""
        m = self.model
        radius = m.rotor_radius_m
        arm = self.arm_m
        # Height of the rotor hub: contact point height + rotor plane offset (body -z) + arm lever.
        base = self.ground_down_m - self.pd + r22 * m.rotor_height_m
        out = []
        for t, x, y in ((t1, 1.0, 1.0), (t2, -1.0, -1.0), (t3, 1.0, -1.0), (t4, -1.0, 1.0)):
            z = base - arm * (r20 * x + r21 * y)
            z = max(z, 0.5 * radius)
            k = radius / (4.0 * z)
            out.append(t / (1.0 - k * k))
        return out
