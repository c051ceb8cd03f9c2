"""PX4's inner loop: body-rate PID (mc_rate_control) and quad-X allocation with airmode-off desaturation.

Torques are normalised actuator units, as in PX4: the allocator turns (roll, pitch, yaw, thrust) into four
motor commands in [0, 1]. Runs every physics step, so it is kept in plain floats and branch-light: the
desaturation passes only run when a motor actually leaves [0, 1]. The arithmetic is `sim.kernel.rate_update`
and `sim.kernel.allocate_desaturated` (plain Python, or numba-compiled when enabled); the controller's state is
the vector `x` (index constants in sim.kernel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim import kernel as K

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


def allocate_desaturated(thrust, roll, pitch, yaw):
    """PX4 mix_airmode_disabled: roll/pitch/thrust first (thrust only reduced), then roll, pitch;
    yaw added last with +15 % headroom; finally thrust reduced again. Outputs clipped to [0, 1]."""
    return list(K.allocate_desaturated(thrust, roll, pitch, yaw))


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
        pr = K.new_vector(K.NPR)
        for i, v in ((K.G_DT, dt), (K.G_AGYRO, self.a_gyro), (K.G_AD, self.a_d), (K.G_PX, gains.p[0]),
                     (K.G_PY, gains.p[1]), (K.G_PZ, gains.p[2]), (K.G_IX, gains.i[0]), (K.G_IY, gains.i[1]),
                     (K.G_IZ, gains.i[2]), (K.G_DX, gains.d[0]), (K.G_DY, gains.d[1]), (K.G_DZ, gains.d[2]),
                     (K.G_LX, gains.i_limit[0]), (K.G_LY, gains.i_limit[1]), (K.G_LZ, gains.i_limit[2])):
            pr[i] = float(v)
        self.params = pr
        self.x = K.new_vector(K.NXR)

    def reset(self) -> None:
        x = self.x
        for i in range(K.NXR):
            x[i] = 0.0

    # Filtered gyro, filtered angular acceleration, integrators; per-axis saturation sign of the last
    # allocation (+1 / -1 when it could not deliver that sign).
    gx = property(lambda self: float(self.x[K.R_GX]))
    gy = property(lambda self: float(self.x[K.R_GY]))
    gz = property(lambda self: float(self.x[K.R_GZ]))
    ix = property(lambda self: float(self.x[K.R_IX]))
    iy = property(lambda self: float(self.x[K.R_IY]))
    iz = property(lambda self: float(self.x[K.R_IZ]))

    @property
    def sat(self) -> tuple[int, int, int]:
        x = self.x
        return int(x[K.R_SX]), int(x[K.R_SY]), int(x[K.R_SZ])

    @property
    def saturated(self) -> bool:
        return self.x[K.R_SATURATED] != 0.0

    def update(self, thrust, rsp_x, rsp_y, rsp_z, wx, wy, wz, landed):
        return K.rate_update(self.x, self.params, thrust, rsp_x, rsp_y, rsp_z, wx, wy, wz, bool(landed))
