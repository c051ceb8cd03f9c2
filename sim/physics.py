"""Rigid-body quadrotor (quad X) in the world NED frame with an FRD body: the plant PX4 would fly.

Internally NED/FRD because everything that touches the plant (PX4's controllers, MAVLink) is NED/FRD;
the world ENU frame of the project appears only at the edges (`sim.frames`). The step (`sim.kernel.plant_step`)
is written in plain floats on purpose: numpy on 3-vectors costs 10-18x more per step at this size; the same
function runs numba-compiled when the kernel is (sim.kernel).

Motors: PX4 order 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW).
A normalised command c maps linearly to modelled thrust (PX4 with a linearised thrust curve):
w_cmd = w_max sqrt(curve(c)), curve(c) = c, or f c^2 + (1 - f) c for a thrust-curve disturbance.
Integration: exact first-order motors, semi-implicit Euler for the body; ground contact is a
constraint (clamp, zero inward velocity, friction holds the vehicle level), never a spring.
"""

from __future__ import annotations

import math

from sim import kernel as K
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

    The state lives in the vector `x` and the constants in `params` (index constants in sim.kernel); the
    step itself is `sim.kernel.plant_step` (plain Python, or numba-compiled when enabled). The attributes
    below are views on `x`.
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
        pp = K.new_vector(K.NPP)
        for i, v in ((K.P_MASS, self.mass_kg), (K.P_IX, self.ix), (K.P_IY, self.iy), (K.P_IZ, self.iz),
                     (K.P_KT, self.k_thrust_true), (K.P_KQ, self.k_torque), (K.P_ARM, self.arm_m),
                     (K.P_WMAX, self.w_max), (K.P_CURVE_ON, 0.0 if self.curve_f is None else 1.0),
                     (K.P_CURVE_F, 0.0 if self.curve_f is None else self.curve_f),
                     (K.P_WIND_N, self.wind_n), (K.P_WIND_E, self.wind_e), (K.P_WIND_D, self.wind_d),
                     (K.P_FEXT_N, self.fext_n), (K.P_FEXT_E, self.fext_e), (K.P_FEXT_D, self.fext_d),
                     (K.P_GROUND, down_m), (K.P_DRAG_XY, model.drag_xy), (K.P_DRAG_Z, model.drag_z),
                     (K.P_KD, model.angular_damping), (K.P_TAU, model.motor_tau_s),
                     (K.P_GE_ON, 1.0 if disturbance.ground_effect else 0.0), (K.P_RADIUS, model.rotor_radius_m),
                     (K.P_ROTOR_H, model.rotor_height_m)):
            pp[i] = float(v)
        self.params = pp
        x = K.new_vector(K.NXP)
        x[K.PN], x[K.PE], x[K.PD] = north_m, east_m, down_m
        x[K.QW], x[K.QZ] = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
        x[K.ON_GROUND] = 1.0
        self.x = x

    @property
    def on_ground(self) -> bool:
        return self.x[K.ON_GROUND] != 0.0

    @on_ground.setter
    def on_ground(self, v: bool) -> None:
        self.x[K.ON_GROUND] = 1.0 if v else 0.0

    def resting(self) -> bool:
        """On the ground with the rotors stopped and nothing that could move it: steps would be no-ops."""
        x = self.x
        return (x[K.ON_GROUND] != 0.0 and x[K.W1] + x[K.W2] + x[K.W3] + x[K.W4] < 1.0 and x[K.QX] == 0.0
                and x[K.QY] == 0.0 and self.fext_d >= 0.0)

    def step(self, c1: float, c2: float, c3: float, c4: float, dt: float) -> None:
        K.plant_step(self.x, self.params, c1, c2, c3, c4, dt)

    def snapshot(self) -> list[float]:
        """The state vector as Python floats, indexed by sim.kernel's constants: what the outer loop and the
        telemetry read once per tick instead of a dozen attribute views. The live list with the plain-Python
        kernel (valid until the next step), a copy of the float64 array when compiled."""
        x = self.x
        return x if type(x) is list else x.tolist()


def _view(i: int, doc: str):
    def get(self) -> float:
        return float(self.x[i])

    def put(self, v: float) -> None:
        self.x[i] = v

    return property(get, put, doc=doc)


for _name, _i in (("pn", K.PN), ("pe", K.PE), ("pd", K.PD), ("vn", K.VN), ("ve", K.VE), ("vd", K.VD),
                  ("qw", K.QW), ("qx", K.QX), ("qy", K.QY), ("qz", K.QZ), ("wx", K.WX), ("wy", K.WY),
                  ("wz", K.WZ), ("w1", K.W1), ("w2", K.W2), ("w3", K.W3), ("w4", K.W4), ("acc_n", K.ACC_N),
                  ("acc_e", K.ACC_E), ("acc_d", K.ACC_D), ("thrust_n", K.THRUST)):
    setattr(QuadPlant, _name, _view(_i, f"state {_name} (a view on x[{_i}])"))
