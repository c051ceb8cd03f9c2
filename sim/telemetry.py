"""Outgoing MAVLink: PX4-encoded telemetry streams, one-shot replies and STATUSTEXT.

Everything is built from the autopilot's state at physics time; time_boot_ms counts from the moment
the autopilot was constructed, on the run clock.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sim.commander import HOLD, LAND, OFFBOARD, RTL, TAKEOFF, custom_mode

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
_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
               | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)


class Telemetry:
    def __init__(self, ap):
        self.ap = ap
        self.builders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
        }
        # Hot streams framed without pymavlink message objects (Link.send_payload), same bytes.
        self.payloads = {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned_payload,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion_payload,
        }
        from sim.handlers import Handlers
        self.handlers = Handlers(ap, self)

    def handle(self, link, msg) -> None:
        self.handlers.handle(link, msg)

    def tick(self, t_s: float) -> None:
        payloads = self.payloads
        for link in self.ap.links:
            fast = link.fast
            for mid in link.due(t_s):
                if fast and mid in payloads:
                    link.send_payload(mid, *payloads[mid]())
                else:
                    link.send(self.builders[mid](link.mav))

    def flush_statustext(self) -> None:
        msgs = self.ap.commander.messages
        if not msgs:
            return
        for severity, text in msgs:
            for link in self.ap.links:
                link.send(link.mav.statustext_encode(severity, text.encode()[:50]))
        msgs.clear()

    # ------------------------------------------------------------------------------ builders
    def boot_ms(self) -> int:
        return int((self.ap.t_s - self.ap.t0_s) * 1000.0) & 0xFFFFFFFF

    def heartbeat(self, mav):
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
        return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                    custom_mode(com.mode), status)

    def local_position_ned(self, mav):
        x, y, z = self.ap.local_position()
        p = self.ap.plant
        return mav.local_position_ned_encode(self.boot_ms(), x, y, z, p.vn, p.ve, p.vd)

    def local_position_ned_payload(self):
        x, y, z = self.ap.local_position()
        p = self.ap.plant
        return _LPN.crc_extra, _LPN.unpacker.pack(self.boot_ms(), x, y, z, p.vn, p.ve, p.vd)

    def attitude_quaternion_payload(self):
        p = self.ap.plant
        return _AQ.crc_extra, _AQ.unpacker.pack(self.boot_ms(), p.qw, p.qx, p.qy, p.qz, p.wx, p.wy, p.wz,
                                                0.0, 0.0, 0.0, 0.0)

    def attitude_quaternion(self, mav):
        p = self.ap.plant
        return mav.attitude_quaternion_encode(self.boot_ms(), p.qw, p.qx, p.qy, p.qz, p.wx, p.wy, p.wz)

    def attitude(self, mav):
        p = self.ap.plant
        roll, pitch, yaw = self.ap.euler()
        return mav.attitude_encode(self.boot_ms(), roll, pitch, yaw, p.wx, p.wy, p.wz)

    def geodetic(self, north_m: float, east_m: float, down_m: float):
        """World NED -> (lat_deg, lon_deg, alt_m AMSL); flat earth about the world origin."""
        lat0, lon0, alt0 = self.ap.cfg.settings.home_lat_lon_alt
        lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - down_m

    def global_position_int(self, mav):
        p = self.ap.plant
        lat, lon, alt = self.geodetic(p.pn, p.pe, p.pd)
        home_down = self.ap.commander.home[2] + self.ap.origin_ned[2]
        hdg = int(round(math.degrees(self.ap.yaw()) * 100.0)) % 36000
        return mav.global_position_int_encode(
            self.boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
            int(round((home_down - p.pd) * 1000.0)), _cm(p.vn), _cm(p.ve), _cm(p.vd), hdg)

    def extended_sys_state(self, mav):
        com = self.ap.commander
        if com.landed:
            state = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif com.mode == TAKEOFF:
            state = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif com.mode == LAND:
            state = mavlink.MAV_LANDED_STATE_LANDING
        else:
            state = mavlink.MAV_LANDED_STATE_IN_AIR
        return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, state)

    def sys_status(self, mav):
        return mav.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 200, 16200, 500, 100, 0, 0, 0, 0, 0, 0)

    def home_position(self, mav):
        hx, hy, hz = self.ap.commander.home
        o = self.ap.origin_ned
        lat, lon, alt = self.geodetic(hx + o[0], hy + o[1], hz + o[2])
        return mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
                                        hx, hy, hz, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
                                        int((self.ap.t_s - self.ap.t0_s) * 1e6))

    def autopilot_version(self, mav):
        vid = self.ap.cfg.vehicle_id
        return mav.autopilot_version_encode(_CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                            0, 0, vid)


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, int(round(v_m_s * 100.0))))
