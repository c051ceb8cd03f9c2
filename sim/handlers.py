"""Incoming MAVLink: commands (always acknowledged), setpoints, parameters, missions, time sync.

Behaviour follows PX4 as an offboard computer sees it (see /work/shared/notes/PX4-MAVLINK.md): every
COMMAND_LONG / COMMAND_INT addressed to us gets one COMMAND_ACK, unknown ones UNSUPPORTED; setpoints
are checked before they can reach the controllers.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sim import commander as cm
from sim.setpoints import (
    FRAME_BODY_NED,
    LocalSetpoint,
    SetpointRejected,
    parse_attitude_target,
    parse_local_target,
)

# What a handler may raise on a malformed message (counted, never raised further).
_HANDLER_ERRORS = (ValueError, TypeError, OverflowError, IndexError, KeyError)


class Handlers:
    def __init__(self, ap, telemetry):
        self.ap = ap
        self.tm = telemetry
        self.sysid = ap.cfg.vehicle_id
        self.dispatch = {
            "COMMAND_LONG": self.command,
            "COMMAND_INT": self.command,
            "SET_ATTITUDE_TARGET": self.set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self.set_position_target_local_ned,
            "SET_MODE": self.set_mode,
            "PARAM_REQUEST_LIST": self.param_request_list,
            "PARAM_REQUEST_READ": self.param_request_read,
            "PARAM_SET": self.param_set,
            "MISSION_REQUEST_LIST": self.mission_request_list,
            "MISSION_CLEAR_ALL": self.mission_clear_all,
            "TIMESYNC": self.timesync,
        }
        # Wire-order field values of the setpoint stream (the link's fast path): no message objects.
        self.values = {
            mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self.attitude_target_values,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self.position_target_values,
        }
        self.commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self.cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self.cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self.cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self.cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self.cmd_rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self.cmd_set_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self.cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.cmd_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self.cmd_home,
        }

    def _for_us(self, msg, sys_field="target_system", comp_field="target_component") -> bool:
        ts = getattr(msg, sys_field, 0)
        tc = getattr(msg, comp_field, 0)
        return ts in (0, self.sysid) and tc in (0, 1)

    def handle(self, link, msg) -> None:
        fn = self.dispatch.get(msg.get_type())
        if fn is None:
            return
        try:
            fn(link, msg)
        except _HANDLER_ERRORS as exc:
            self._error(msg.get_type(), exc)

    def _error(self, msg_type: str, exc: Exception) -> None:
        # A malformed message must never take the vehicle down: count it and carry on.
        self.ap.handler_errors += 1
        self.ap.last_reject_reason = f"{msg_type}: {exc}"

    # ------------------------------------------------------------------------------ commands
    def command(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        fn = self.commands.get(msg.command)
        if msg.get_type() == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result = cm.UNSUPPORTED if fn is None else fn(link, params)
        after = None
        if isinstance(result, tuple):
            result, after = result
        link.send(link.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))
        if after is not None:
            link.send(after)
        self.tm.flush_statustext()

    def _pose(self):
        return self.ap.local_position(), self.ap.yaw()

    def cmd_arm(self, link, p):
        pos, yaw = self._pose()
        if p[0] not in (0.0, 1.0):
            return cm.DENIED
        return self.ap.commander.arm(p[0] == 1.0, p[1] == cm.FORCE_MAGIC, self.ap.t_s, pos, yaw)

    def cmd_set_mode(self, link, p):
        if not math.isfinite(p[1]) or not math.isfinite(p[2]):
            return cm.DENIED
        if not math.isfinite(p[0]) or not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return cm.UNSUPPORTED
        pos, yaw = self._pose()
        # PX4 casts main and sub mode to uint8.
        return self.ap.commander.set_mode(int(p[1]) & 0xFF, int(p[2]) & 0xFF, self.ap.t_s, pos, yaw)

    def cmd_takeoff(self, link, p):
        pos, yaw = self._pose()
        alt = self.ap.params.get("MIS_TAKEOFF_ALT")
        if math.isfinite(p[6]):
            # param7 is an AMSL altitude: relative to home it is param7 - home altitude.
            hx, hy, hz = self.ap.commander.home
            o = self.ap.origin_ned
            home_alt = self.tm.geodetic(hx + o[0], hy + o[1], hz + o[2])[2]
            if p[6] - home_alt > 0.1:
                alt = p[6] - home_alt
        return self.ap.commander.takeoff(alt, pos, yaw)

    def cmd_land(self, link, p):
        pos, yaw = self._pose()
        return self.ap.commander.land(pos, yaw)

    def cmd_rtl(self, link, p):
        pos, yaw = self._pose()
        return self.ap.commander.set_mode(cm.MAIN_AUTO, cm.SUB_RTL, self.ap.t_s, pos, yaw)

    def cmd_set_interval(self, link, p):
        if not math.isfinite(p[0]) or not math.isfinite(p[1]):
            return cm.DENIED
        return cm.ACCEPTED if link.set_interval(int(p[0]), p[1]) else cm.DENIED

    def cmd_request_message(self, link, p):
        if not math.isfinite(p[0]):
            return cm.DENIED
        builder = self.tm.builders.get(int(p[0]))
        if builder is None:
            return cm.UNSUPPORTED
        return cm.ACCEPTED, builder(link.mav)

    def cmd_capabilities(self, link, p):
        return cm.ACCEPTED, self.tm.autopilot_version(link.mav)

    def cmd_home(self, link, p):
        return cm.ACCEPTED, self.tm.home_position(link.mav)

    def set_mode(self, link, msg) -> None:
        if msg.target_system not in (0, self.sysid):
            return
        main = (msg.custom_mode >> 16) & 0xFF
        sub = (msg.custom_mode >> 24) & 0xFF
        pos, yaw = self._pose()
        result = self.ap.commander.set_mode(main, sub, self.ap.t_s, pos, yaw)
        link.send(link.mav.command_ack_encode(mavlink.MAV_CMD_DO_SET_MODE, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))

    # ------------------------------------------------------------------------------ setpoints
    def _reject(self, exc: Exception) -> None:
        self.ap.rejected_setpoints += 1
        self.ap.last_reject_reason = str(exc)

    def set_attitude_target(self, link, msg) -> None:
        self._attitude_target(msg.target_system, msg.target_component, msg.type_mask, msg.q,
                              (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust)

    def set_position_target_local_ned(self, link, msg) -> None:
        self._position_target(msg.target_system, msg.target_component, msg.coordinate_frame, msg.type_mask,
                              (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw,
                              msg.yaw_rate)

    # The setpoint stream as field values in wire order (Link.receive_into's `values_handlers`): the same
    # handlers on the same values as the message objects' (q a list, as pymavlink gives it), and the same
    # error accounting as `handle`.
    def attitude_target_values(self, link, v) -> None:
        try:
            self._attitude_target(v[9], v[10], v[11], [v[1], v[2], v[3], v[4]], (v[5], v[6], v[7]), v[8])
        except _HANDLER_ERRORS as exc:
            self._error("SET_ATTITUDE_TARGET", exc)

    def position_target_values(self, link, v) -> None:
        try:
            self._position_target(v[13], v[14], v[15], v[12], (v[1], v[2], v[3]), (v[4], v[5], v[6]),
                                  (v[7], v[8], v[9]), v[10], v[11])
        except _HANDLER_ERRORS as exc:
            self._error("SET_POSITION_TARGET_LOCAL_NED", exc)

    def _attitude_target(self, target_system, target_component, type_mask, q, rates, thrust) -> None:
        if target_system not in (0, self.sysid) or target_component not in (0, 1):  # _for_us
            return
        try:
            sp = parse_attitude_target(type_mask, q, rates, thrust)
        except SetpointRejected as exc:
            self._reject(exc)
            return
        self.ap.commander.setpoint(sp, self.ap.t_s)

    def _position_target(self, target_system, target_component, frame, type_mask, pos, vel, acc, yaw,
                         yaw_rate) -> None:
        if target_system not in (0, self.sysid) or target_component not in (0, 1):  # _for_us
            return
        try:
            sp = parse_local_target(frame, type_mask, pos, vel, acc, yaw, yaw_rate)
        except SetpointRejected as exc:
            self._reject(exc)
            return
        if sp.frame == FRAME_BODY_NED:
            sp = self._body_to_local(sp)
        self.ap.commander.setpoint(sp, self.ap.t_s)

    def _body_to_local(self, sp: LocalSetpoint) -> LocalSetpoint:
        """BODY_NED: x forward, y right, z down at the current heading; positions relative to now."""
        yaw = self.ap.yaw()
        c, s = math.cos(yaw), math.sin(yaw)

        def rot(v):
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        pos = self.ap.local_position()
        bp = rot(sp.pos)
        return LocalSetpoint(1, (pos[0] + bp[0], pos[1] + bp[1], pos[2] + bp[2]), rot(sp.vel), rot(sp.acc),
                             sp.yaw + yaw if sp.yaw == sp.yaw else sp.yaw, sp.yaw_rate)

    # ------------------------------------------------------------------------------ params, missions
    def _param_value(self, link, name: str) -> None:
        pt = self.ap.params
        value, ptype = pt.wire(name)
        link.send(link.mav.param_value_encode(name.encode(), value, ptype, len(pt.names), pt.names.index(name)))

    def param_request_list(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        for name in self.ap.params.names:
            self._param_value(link, name)

    def param_request_read(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        names = self.ap.params.names
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else None
        if name in self.ap.params.values:
            self._param_value(link, name)

    def param_set(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        name = _param_name(msg.param_id)
        if name not in self.ap.params.values:
            return  # PX4 stays silent about unknown parameters; the client times out
        if self.ap.params.set_from_wire(name, msg.param_value, msg.param_type):
            self.ap.params_changed(name)
        self._param_value(link, name)  # the current value either way, as PX4 does

    def mission_request_list(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        link.send(link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                getattr(msg, "mission_type", 0)))

    def mission_clear_all(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        link.send(link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                              mavlink.MAV_MISSION_ACCEPTED, getattr(msg, "mission_type", 0)))

    def timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            now_ns = int((self.ap.t_s - self.ap.t0_s) * 1e9)
            link.send(link.mav.timesync_encode(now_ns, msg.ts1))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]
