"""The few PX4 parameters this stand-in exposes over the PARAM protocol (LIST / READ / SET).

Enough for ground stations and MAVSDK to settle (MAVSDK's set_takeoff_altitude writes MIS_TAKEOFF_ALT)
and for tests to change the offboard-loss behaviour at run time. Integers use PX4's bytewise encoding:
the int32 bits travel in the float field, type MAV_PARAM_TYPE_INT32.
"""

from __future__ import annotations

import math
import struct

from sim.config import SimConfig

REAL32 = 9  # MAV_PARAM_TYPE_REAL32
INT32 = 6  # MAV_PARAM_TYPE_INT32
OBL_ACT_LAND = 4
OBL_ACT_HOLD = 5


def int_to_wire(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def wire_to_int(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


def default_params(cfg: SimConfig) -> dict[str, tuple[int, float | int]]:
    """name -> (MAV_PARAM_TYPE, value), in a fixed order (the index of PARAM_VALUE)."""
    s = cfg.settings
    return {
        "COM_DISARM_LAND": (REAL32, s.disarm_land_s),
        "COM_DISARM_PRFLT": (REAL32, s.disarm_preflight_s),
        "COM_OBL_RC_ACT": (INT32, OBL_ACT_LAND if s.offboard_loss_action == "land" else OBL_ACT_HOLD),
        "COM_OF_LOSS_T": (REAL32, s.offboard_loss_timeout_s),
        "MAV_SYS_ID": (INT32, cfg.vehicle_id),
        "MAV_TYPE": (INT32, 2),
        "MC_PITCH_P": (REAL32, 6.5),
        "MC_ROLL_P": (REAL32, 6.5),
        "MC_YAW_P": (REAL32, 2.8),
        "MIS_TAKEOFF_ALT": (REAL32, cfg.takeoff_altitude_m),
        "MPC_LAND_SPEED": (REAL32, s.land_speed_m_s),
        "MPC_THR_HOVER": (REAL32, s.mpc_thr_hover),
        "MPC_TILTMAX_AIR": (REAL32, s.tilt_max_deg),
        "MPC_TKO_SPEED": (REAL32, s.takeoff_speed_m_s),
        "MPC_USE_HTE": (INT32, 1 if s.hover_thrust_estimator else 0),
        "SYS_AUTOSTART": (INT32, 10040),
    }


READ_ONLY = {"MAV_SYS_ID", "MAV_TYPE", "SYS_AUTOSTART", "MC_PITCH_P", "MC_ROLL_P", "MC_YAW_P"}
LIMITS = {
    "COM_OF_LOSS_T": (0.05, 60.0), "MIS_TAKEOFF_ALT": (0.1, 100.0), "MPC_THR_HOVER": (0.1, 0.8),
    "MPC_TILTMAX_AIR": (5.0, 89.0), "MPC_TKO_SPEED": (0.1, 5.0), "MPC_LAND_SPEED": (0.1, 5.0),
    "COM_DISARM_LAND": (-1.0, 20.0), "COM_DISARM_PRFLT": (-1.0, 1000.0),
}


class ParamTable:
    def __init__(self, cfg: SimConfig):
        self.values = default_params(cfg)
        self.names = list(self.values)

    def get(self, name: str):
        return self.values[name][1]

    def wire(self, name: str) -> tuple[float, int]:
        ptype, v = self.values[name]
        return (int_to_wire(v) if ptype == INT32 else float(v)), ptype

    def set_from_wire(self, name: str, wire_value: float, ptype: int) -> bool:
        """Apply a PARAM_SET; False (value unchanged) if unknown, read-only, wrong type or out of range."""
        if name not in self.values or name in READ_ONLY:
            return False
        own_type, _ = self.values[name]
        if own_type == INT32:
            v: float | int = wire_to_int(wire_value) if ptype == INT32 else int(wire_value)
        else:
            if ptype == INT32 or not math.isfinite(wire_value):
                return False
            v = float(wire_value)
        lo, hi = LIMITS.get(name, (-math.inf, math.inf))
        if not lo <= v <= hi:
            return False
        self.values[name] = (own_type, v)
        return True
