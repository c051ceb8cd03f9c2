"""MAVLink 2 framing for the agent's hot messages without pymavlink message objects.

At 50-100 Hz the agent receives LOCAL_POSITION_NED and ATTITUDE_QUATERNION and sends one setpoint per tick;
through pymavlink's per-byte parser and message objects that was ~40 % of an agent's main thread (profile in
docs/PERFORMANCE.md). Here the same frames are read and written with `struct` and pymavlink's C CRC
(`mcrf4xx`, from fastcrc): byte for byte what pymavlink packs, and exactly the frames pymavlink accepts
(tests/test_mavlink_codec.py compares both on random messages). Anything else - another message id, a
signed frame, a bad CRC, a frame split across reads - is left to pymavlink's parser, so behaviour does not
change, only the cost. Without the C CRC (`FAST` is False) nothing here is used.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mav

MCRF4XX = getattr(mav, "mcrf4xx", None)  # pymavlink's C CRC-16/MCRF4XX (fastcrc); None without it
FAST = MCRF4XX is not None

MAGIC_V2 = 0xFD
HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid low 16, high 8
HEADER_LEN = HEADER.size  # 10
CRC = struct.Struct("<H")

LOCAL_POSITION_NED = mav.MAVLink_local_position_ned_message
ATTITUDE_QUATERNION = mav.MAVLink_attitude_quaternion_message
SET_ATTITUDE_TARGET = mav.MAVLink_set_attitude_target_message
SET_POSITION_TARGET_LOCAL_NED = mav.MAVLink_set_position_target_local_ned_message

# Received on the fast path: msgid -> (crc_extra, full payload length, unpacker of the fields read, or None for a
# message the agent does not read: checked and counted, not decoded).
_LPN_BASE = struct.Struct("<Iffffff")  # time_boot_ms, x, y, z, vx, vy, vz (all of it)
_AQ_BASE = struct.Struct("<Ifffffff")  # time_boot_ms, q1..q4, rollspeed, pitchspeed, yawspeed (+ extension)


def _rx(cls, base: struct.Struct | None) -> tuple[int, tuple]:
    return cls.id, (cls.crc_extra, cls.unpacker.size, base)


RX = dict((
    # The autopilot's 1 Hz HEARTBEAT leads a datagram about once a second: left to pymavlink, it sent the whole
    # datagram through the per-byte parser.
    _rx(mav.MAVLink_heartbeat_message, mav.MAVLink_heartbeat_message.unpacker),
    _rx(LOCAL_POSITION_NED, _LPN_BASE),
    _rx(ATTITUDE_QUATERNION, _AQ_BASE),
    _rx(mav.MAVLink_global_position_int_message, mav.MAVLink_global_position_int_message.unpacker),
    _rx(mav.MAVLink_extended_sys_state_message, mav.MAVLink_extended_sys_state_message.unpacker),
    # PX4 streams these on an onboard link too; the agent has no use for them.
    _rx(mav.MAVLink_attitude_message, None),
    _rx(mav.MAVLink_sys_status_message, None),
    _rx(mav.MAVLink_home_position_message, None),
))


def frame(seq: int, sysid: int, compid: int, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
    """One unsigned MAVLink 2 frame from a full packed payload (trailing zeros stripped, as pymavlink does)."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    body = HEADER.pack(MAGIC_V2, plen, 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16) + payload[:plen]
    crc = MCRF4XX(bytes((crc_extra,)), MCRF4XX(body[1:], 0xFFFF))
    return body + CRC.pack(crc)


def split(data: bytes) -> tuple[list[tuple[int, int, tuple]], int]:
    """Decode the leading fast-path frames of one datagram.

    Returns ([(msg_id, source system, source component, field values or None), ...], offset): every frame
    before `offset` was a complete, unsigned, CRC-valid frame of a message in RX; data[offset:] (possibly empty)
    is for pymavlink.
    """
    out = []
    off, n = 0, len(data)
    while n - off >= HEADER_LEN + 2 and data[off] == MAGIC_V2:
        plen, incompat = data[off + 1], data[off + 2]
        msg_id = data[off + 7] | (data[off + 8] << 8) | (data[off + 9] << 16)
        spec = RX.get(msg_id)
        end = off + HEADER_LEN + plen + 2
        if spec is None or incompat != 0 or end > n:
            break
        crc_extra, full_len, base = spec
        crc = MCRF4XX(bytes((crc_extra,)), MCRF4XX(data[off + 1:end - 2], 0xFFFF))
        if crc != data[end - 2] | (data[end - 1] << 8) or plen > full_len:
            break  # pymavlink reports it (BAD_DATA) and counts it
        if base is None:
            out.append((msg_id, data[off + 5], data[off + 6], None))
        else:
            payload = data[off + HEADER_LEN:end - 2]
            if plen < base.size:
                payload = payload + bytes(base.size - plen)  # zeros stripped by the sender
            out.append((msg_id, data[off + 5], data[off + 6], base.unpack_from(payload)))
        off = end
    return out, off


def attitude_target_payload(time_boot_ms: int, target_system: int, target_component: int, type_mask: int,
                            q: tuple, roll_rate: float, pitch_rate: float, yaw_rate: float, thrust: float) -> bytes:
    """SET_ATTITUDE_TARGET payload in wire order (pymavlink's common has no thrust_body extension)."""
    return SET_ATTITUDE_TARGET.unpacker.pack(time_boot_ms, q[0], q[1], q[2], q[3], roll_rate, pitch_rate, yaw_rate,
                                             thrust, target_system, target_component, type_mask)


def position_target_payload(time_boot_ms: int, target_system: int, target_component: int, frame_id: int,
                            type_mask: int, p: tuple, v: tuple, a: tuple, yaw: float, yaw_rate: float) -> bytes:
    """SET_POSITION_TARGET_LOCAL_NED payload in wire order."""
    return SET_POSITION_TARGET_LOCAL_NED.unpacker.pack(time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1],
                                                       a[2], yaw, yaw_rate, type_mask, target_system,
                                                       target_component, frame_id)
