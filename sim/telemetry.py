"""Outgoing MAVLink: PX4-encoded telemetry streams, one-shot replies and STATUSTEXT.

Everything is built from the autopilot's state at physics time; time_boot_ms counts from the moment
the autopilot was constructed, on the run clock.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sim import kernel as K
from sim.attitude_control import q_to_euler
from sim.commander import HOLD, LAND, OFFBOARD, RTL, TAKEOFF, custom_mode
from sim.link import payload_packer

EARTH_RADIUS_M = 6_378_137.0
# SYS_STATUS sensor bits PX4 reports on a healthy multicopter with GPS.
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL
_LPN = mavlink.MAVLink_local_position_ned_message
_AQ = mavlink.MAVLink_attitude_quaternion_message
_LPN_ID, _LPN_PACK = _LPN.id, _LPN.unpacker.pack
_AQ_ID, _AQ_PACK = _AQ.id, _AQ.unpacker.pack
_LPN_CRC, _AQ_CRC = _LPN.crc_extra, _AQ.crc_extra
# State indices as module constants: the control-rate streams read fourteen of them per tick.
_PN, _PE, _PD, _VN, _VE, _VD = K.PN, K.PE, K.PD, K.VN, K.VE, K.VD
_QW, _QX, _QY, _QZ, _WX, _WY, _WZ = K.QW, K.QX, K.QY, K.QZ, K.WX, K.WY, K.WZ
_MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version, pymavlink's default
_NO_OFFSET_Q = (0.0, 0.0, 0.0, 0.0)  # ATTITUDE_QUATERNION.repr_offset_q: none
_SYS_STATUS = (_SENSORS, _SENSORS, _SENSORS, 200, 16200, 500, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0)
_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
               | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)


class Telemetry:
    def __init__(self, ap):
        self.ap = ap
        # Radius of the parallel through the home latitude (geodetic's east scale; a constant of the run).
        self._east_radius_m = EARTH_RADIUS_M * math.cos(math.radians(ap.cfg.settings.home_lat_lon_alt[0]))
        # Every stream as (message class, field values in the class's field order, from a state snapshot of
        # the plant): one source of the values for both ways of sending. `builders` make pymavlink message
        # objects (one-shot replies, a link that signs); `tick` packs the same values straight into payloads
        # (Link.send_payload, the same bytes) from the snapshot its outer tick already took.
        self.streams = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: (mavlink.MAVLink_heartbeat_message, self.heartbeat_fields),
            _LPN.id: (_LPN, self.local_position_ned_fields),
            _AQ.id: (_AQ, self.attitude_quaternion_fields),
            mavlink.MAVLINK_MSG_ID_ATTITUDE: (mavlink.MAVLink_attitude_message, self.attitude_fields),
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (mavlink.MAVLink_global_position_int_message,
                                                         self.global_position_int_fields),
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (mavlink.MAVLink_extended_sys_state_message,
                                                        self.extended_sys_state_fields),
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: (mavlink.MAVLink_sys_status_message, self.sys_status_fields),
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: (mavlink.MAVLink_home_position_message, self.home_position_fields),
        }
        self.builders = {mid: _builder(ap, cls, fields) for mid, (cls, fields) in self.streams.items()}
        self.builders[mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION] = self.autopilot_version
        # Per stream: id, crc_extra, and the payload packer of its field values.
        self._packers = {mid: (mid, cls.crc_extra, payload_packer(cls), fields)
                         for mid, (cls, fields) in self.streams.items()}
        from sim.handlers import Handlers
        self.handlers = Handlers(ap, self)
        self.handle = self.handlers.handle

    def tick(self, t_s: float, s=None) -> None:
        """Send the streams due at physics time t_s; `s`: the plant's state snapshot of this instant (taken
        if not given). LOCAL_POSITION_NED and ATTITUDE_QUATERNION, the control-rate streams, are packed from
        the snapshot directly; the others from their field values."""
        boot_ms = None
        for link in self.ap.links:
            due = link.due(t_s)
            if not due:
                continue
            if not link.fast:
                for mid in due:
                    link.send(self.builders[mid](link.mav))
                continue
            if s is None:
                s = self.ap.plant.snapshot()
            for mid in due:
                if mid == _LPN_ID or mid == _AQ_ID:
                    if boot_ms is None:
                        boot_ms = self.boot_ms()
                    if mid == _LPN_ID:
                        o = self.ap.origin_ned
                        payload = _LPN_PACK(boot_ms, s[_PN] - o[0], s[_PE] - o[1], s[_PD] - o[2], s[_VN], s[_VE],
                                            s[_VD])
                        link.send_payload(_LPN_ID, _LPN_CRC, payload)
                    else:
                        payload = _AQ_PACK(boot_ms, s[_QW], s[_QX], s[_QY], s[_QZ], s[_WX], s[_WY], s[_WZ], 0.0, 0.0,
                                           0.0, 0.0)
                        link.send_payload(_AQ_ID, _AQ_CRC, payload)
                else:
                    msg_id, crc_extra, pack, fields = self._packers[mid]
                    link.send_payload(msg_id, crc_extra, pack(fields(s)))

    def flush_statustext(self) -> None:
        msgs = self.ap.commander.messages
        if not msgs:
            return
        for severity, text in msgs:
            for link in self.ap.links:
                link.send(link.mav.statustext_encode(severity, text.encode()[:50]))
        msgs.clear()

    # ------------------------------------------------------------------------------ stream contents
    def boot_ms(self) -> int:
        # Truncated as PX4's (hrt_absolute_time() / 1000); the microsecond of slack keeps a physics time a rounding
        # error short of a whole millisecond (steps x dt) from reading one millisecond early.
        return int((self.ap.t_s - self.ap.t0_s) * 1000.0 + 1e-3) & 0xFFFFFFFF

    # Field values from `s`, the plant's state snapshot (sim.kernel's indices; the same floats as the plant's
    # attribute views, read once).
    def heartbeat_fields(self, s):
        com = self.ap.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if com.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if com.mode in (HOLD, TAKEOFF, LAND, RTL):
            base |= _AUTO_FLAGS
        elif com.mode == OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED  # PX4: 17 disarmed / 145 armed
        if com.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if com.armed else mavlink.MAV_STATE_STANDBY
        return (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, custom_mode(com.mode), status,
                _MAVLINK_VERSION)

    def local_position_ned_fields(self, s):
        o = self.ap.origin_ned
        return (self.boot_ms(), s[K.PN] - o[0], s[K.PE] - o[1], s[K.PD] - o[2], s[K.VN], s[K.VE], s[K.VD])

    def attitude_quaternion_fields(self, s):
        return (self.boot_ms(), s[K.QW], s[K.QX], s[K.QY], s[K.QZ], s[K.WX], s[K.WY], s[K.WZ], _NO_OFFSET_Q)

    def attitude_fields(self, s):
        roll, pitch, yaw = q_to_euler((s[K.QW], s[K.QX], s[K.QY], s[K.QZ]))
        return (self.boot_ms(), roll, pitch, yaw, s[K.WX], s[K.WY], s[K.WZ])

    def geodetic(self, north_m: float, east_m: float, down_m: float):
        """World NED -> (lat_deg, lon_deg, alt_m AMSL); flat earth about the world origin."""
        lat0, lon0, alt0 = self.ap.cfg.settings.home_lat_lon_alt
        lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east_m / self._east_radius_m)
        return lat, lon, alt0 - down_m

    def global_position_int_fields(self, s):
        pd = s[K.PD]
        lat, lon, alt = self.geodetic(s[K.PN], s[K.PE], pd)
        home_down = self.ap.commander.home[2] + self.ap.origin_ned[2]
        qw, qx, qy, qz = s[K.QW], s[K.QX], s[K.QY], s[K.QZ]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))  # SimAutopilot.yaw's formula
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        return (self.boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
                int(round((home_down - pd) * 1000.0)), _cm(s[K.VN]), _cm(s[K.VE]), _cm(s[K.VD]), hdg)

    def extended_sys_state_fields(self, s):
        com = self.ap.commander
        if com.landed:
            state = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif com.mode == TAKEOFF:
            state = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif com.mode == LAND:
            state = mavlink.MAV_LANDED_STATE_LANDING
        else:
            state = mavlink.MAV_LANDED_STATE_IN_AIR
        return (mavlink.MAV_VTOL_STATE_UNDEFINED, state)

    def sys_status_fields(self, s):
        return _SYS_STATUS

    def home_position_fields(self, s):
        hx, hy, hz = self.ap.commander.home
        o = self.ap.origin_ned
        lat, lon, alt = self.geodetic(hx + o[0], hy + o[1], hz + o[2])
        return (int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)), hx, hy, hz,
                (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int((self.ap.t_s - self.ap.t0_s) * 1e6))

    # ------------------------------------------------------------------------------ message objects
    def home_position(self, mav):
        return self.builders[mavlink.MAVLINK_MSG_ID_HOME_POSITION](mav)

    def autopilot_version(self, mav):
        vid = self.ap.cfg.vehicle_id
        return mav.autopilot_version_encode(_CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                            0, 0, vid)


def _builder(ap, cls, fields):
    """mav -> the stream's pymavlink message (what mav.<name>_encode(*fields) returns)."""
    return lambda mav: cls(*fields(ap.plant.snapshot()))


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, int(round(v_m_s * 100.0))))
