"""One MAVLink 2 link: parser, sequence numbers and the telemetry stream schedule, over a transport.

A transport is any object with `send(data: bytes) -> None` and `recv() -> list[bytes]` (non-blocking:
every datagram pending), and optionally `recv_timed()` (each datagram with its arrival time: sim/transport.py).
The UDP process passes a socket wrapper; the launcher's lockstep mode passes in-memory queues. Imports
`pymavlink.dialects.v20.common` directly: `mavutil` costs 200-300 ms of start-up and drags in numpy.
"""

from __future__ import annotations

import math
import operator
import struct
from collections import deque

from pymavlink.dialects.v20 import common as mavlink

_MCRF4XX = getattr(mavlink, "mcrf4xx", None)  # pymavlink's C CRC (fastcrc), None without it
_HEADER_TAIL = struct.Struct("<BBBBBBHB")  # a MAVLink 2 header after its magic byte: len, flags, seq, ids, msgid
_MAGIC_V2 = b"\xfd"
_CRC = struct.Struct("<H")
_BYTE = [bytes((i,)) for i in range(256)]  # crc_extra as the one byte the CRC takes
_V2_OVERHEAD = mavlink.HEADER_LEN_V2 + 2  # header + CRC, no signature

# The receive fast path (`_decode_fast`): messages that arrive at the control rate. Per id: the pymavlink
# class, its crc_extra as a byte, the zero padding that restores a truncated payload to full length, and
# (wire index, array length) per constructor argument, as pymavlink's decode orders them.
_FAST_RX_IDS = (mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                mavlink.MAVLINK_MSG_ID_HEARTBEAT)


def _fast_spec(cls):
    assert "s" not in cls.unpacker.format  # char fields would need pymavlink's NUL stripping
    lengths = cls.lengths
    fields = tuple((sum(lengths[:o]), lengths[o]) for o in cls.orders)
    return cls, _BYTE[cls.crc_extra], bytes(cls.unpacker.size), cls.unpacker, fields


_FAST_RX = {mid: _fast_spec(mavlink.mavlink_map[mid]) for mid in _FAST_RX_IDS}


def _fast_values(data: bytes):
    """(msg_id, crc, field values in wire order) of a datagram `_decode_fast` takes, else None; touches nothing."""
    n = len(data)
    if n < _V2_OVERHEAD or data[0] != 253 or data[2] != 0 or n != data[1] + _V2_OVERHEAD:
        return None
    msg_id = data[7] | (data[8] << 8) | (data[9] << 16)
    spec = _FAST_RX.get(msg_id)
    if spec is None:
        return None
    crc = data[-2] | (data[-1] << 8)
    if _MCRF4XX(spec[1], _MCRF4XX(data[1:-2], 0xFFFF)) != crc:
        return None
    # Zero-truncated payload padded back to full length (pymavlink pads, and cuts anything longer).
    return msg_id, crc, spec[3].unpack_from(data[10:-2] + spec[2])


def _frame(seq: int, system: int, component: int, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
    """One unsigned MAVLink 2 frame of a packed payload, byte for byte as pymavlink's pack (trailing zeros
    stripped, the CRC over the header after the magic byte and the payload, then crc_extra)."""
    payload = payload.rstrip(b"\0") or payload[:1]
    # The header is packed without its magic byte and joined to the payload once (1.37 -> 1.0 us against CRCs
    # over three pieces).
    body = _HEADER_TAIL.pack(len(payload), 0, 0, seq, system, component, msg_id & 0xFFFF, msg_id >> 16) + payload
    crc = _MCRF4XX(_BYTE[crc_extra], _MCRF4XX(body, 0xFFFF))
    return b"".join((_MAGIC_V2, body, _CRC.pack(crc)))


def _count_fast(mav, n: int) -> None:
    """The parser counters pymavlink updates for one good frame of n bytes."""
    mav.total_bytes_received += n
    mav.total_packets_received += 1
    mav.have_prefix_error = False
    mav.expected_length = _V2_OVERHEAD


def _decode_fast(mav, data: bytes):
    """One datagram holding exactly one unsigned MAVLink 2 frame of a `_FAST_RX` type with a good CRC -> the
    message pymavlink's parser would give, with the parser's counters updated as it would; None for anything
    else (nothing touched), which then goes through pymavlink: pymavlink stays the judge of every doubtful
    frame (bad CRC, signing, unknown flags, several or partial frames), this only skips its byte-wise
    buffering (tens of us per message)."""
    r = _fast_values(data)
    if r is None:
        return None
    msg_id, crc, t = r
    return _message(mav, data, msg_id, crc, t)


def _message(mav, data: bytes, msg_id: int, crc: int, t: tuple):
    """The pymavlink message of a frame `_fast_values` took (t: its values), counted as pymavlink counts it."""
    cls, _, _, _, fields = _FAST_RX[msg_id]
    m = cls(*[t[i] if k == 1 else list(t[i:i + k]) for i, k in fields])
    m._msgbuf = bytearray(data)
    m._payload = m._msgbuf[6:-2]  # sic: pymavlink's offset (a MAVLink 1 header length)
    m._crc = crc
    m._header = mavlink.MAVLink_header(msg_id, 0, data[3], data[1], data[4], data[5], data[6])
    _count_fast(mav, len(data))
    return m

# Default stream rates (Hz) on the offboard link; LOCAL_POSITION_NED and ATTITUDE_QUATERNION follow
# [sim].telemetry_rate_hz. Every message id here can also be set with SET_MESSAGE_INTERVAL.
DEFAULT_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
STREAMABLE = set(DEFAULT_RATES_HZ)


def payload_packer(cls):
    """fields -> payload: a message's field values in the order of cls.fieldnames (pymavlink's constructor and
    encode arguments, arrays as sequences) packed in wire order, as cls(*fields).pack would before framing."""
    pack = cls.unpacker.pack
    index = {name: i for i, name in enumerate(cls.fieldnames)}
    plan = [(index[name], n) for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)]
    if len(plan) > 1 and all(n == 0 for _, n in plan):
        get = operator.itemgetter(*(i for i, _ in plan))  # a tuple of the fields in wire order, in C
        return lambda fields: pack(*get(fields))

    def pack_arrays(fields):
        flat = []
        for i, n in plan:
            if n:
                flat.extend(fields[i][:n])
            else:
                flat.append(fields[i])
        return pack(*flat)

    return pack_arrays


# A physics time is t0 + steps x dt, and a real run's t0 is Unix time: its floats are 0.24 us apart, so a tick on a
# grid point may be computed a few tenths of a us before it. 1 us of slack is far above that and far below a step.
GRID_SLACK_S = 1e-6
BATCH_BYTES = 1400  # a batched datagram stays below a typical 1500-byte MTU (PX4's network buffer is as small)


class Link:
    def __init__(self, transport, system_id: int, component_id: int = 1, telemetry_rate_hz: float = 50.0):
        self.transport = transport
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        rates = dict(DEFAULT_RATES_HZ)
        rates[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = telemetry_rate_hz
        rates[mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] = telemetry_rate_hz
        self.default_interval_s = {mid: 1.0 / hz for mid, hz in rates.items()}
        self.interval_s: dict[int, float] = dict(self.default_interval_s)
        self.next_due_s: dict[int, float] = {}
        self._next_any_s = -math.inf  # earliest next_due_s of an enabled stream: `due` is empty before it
        self._grid_origin_s: float | None = None  # the streams' grid: multiples of each period from here
        self.sent = 0
        self.received = 0
        self.bad = 0
        self.fast_receive = _MCRF4XX is not None  # False: every datagram through pymavlink's parser (tests)
        # Datagrams read (`pull`) and not yet handled, with their arrival times (Unix seconds, or None).
        self._inbox: deque[tuple[float | None, bytes]] = deque()
        recv_timed = getattr(transport, "recv_timed", None)
        self._recv_timed = recv_timed or (lambda: [(None, d) for d in transport.recv()])
        self.stamps_arrivals = recv_timed is not None and bool(getattr(transport, "stamps_arrivals", False))
        # PX4 on a network link collects the messages of one loop iteration in one buffer and sends it as one
        # datagram (Mavlink::send_bytes / send_finish); so does this link when `batch` is on: frames queue
        # until `flush()` (SimAutopilot.advance calls it at its end) or until the next would pass BATCH_BYTES.
        self.batch = False
        # A frameless pipe (sim/transport.py; the lockstep's) takes the fast path's messages unframed, and every
        # frame as it is made: batching is for a network's datagrams, and unbatched, framed and unframed messages
        # keep their order.
        self.frameless = bool(getattr(transport, "frameless", False))
        self._out: list[bytes] = []
        self._out_len = 0

    def _emit(self, frame: bytes) -> None:
        if not self.batch or self.frameless:
            self.transport.send(frame)
            return
        if self._out_len + len(frame) > BATCH_BYTES:
            self.flush()
        self._out.append(frame)
        self._out_len += len(frame)

    def flush(self) -> None:
        """Send the queued frames as one datagram (nothing when the queue is empty)."""
        if self._out:
            data = self._out[0] if len(self._out) == 1 else b"".join(self._out)
            self._out.clear()
            self._out_len = 0
            self.transport.send(data)

    def send(self, msg) -> None:
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        self._emit(buf)
        self.sent += 1

    @property
    def fast(self) -> bool:
        """True when `send_payload` may frame messages itself (C CRC available, no MAVLink 2 signing)."""
        return _MCRF4XX is not None and not self.mav.signing.sign_outgoing

    def send_payload(self, msg_id: int, crc_extra: int, payload: bytes) -> None:
        """Frame and send one MAVLink 2 message from its packed payload, byte for byte as pymavlink's pack
        (trailing zeros stripped, CRC with crc_extra, this link's sequence number) without building a message
        object: the telemetry hot path (LOCAL_POSITION_NED, ATTITUDE_QUATERNION at the control rate). On a
        frameless pipe the payload goes unframed (`payload` at full length, as the stream packers give it)."""
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        self.sent += 1
        if self.frameless:
            self.transport.send_message(msg_id, mav.srcSystem, mav.srcComponent, seq, payload)
        else:
            self._emit(_frame(seq, mav.srcSystem, mav.srcComponent, msg_id, crc_extra, payload))

    def pull(self) -> None:
        """Read every datagram pending in the transport into this link's inbox, unhandled."""
        self._inbox.extend(self._recv_timed())

    @property
    def has_input(self) -> bool:
        """Whether the inbox holds a datagram not yet handled."""
        return bool(self._inbox)

    @property
    def next_stream_due_s(self) -> float:
        """The earliest time a telemetry stream is due (-inf before the first `due`, or after an interval changed)."""
        return self._next_any_s

    def receive(self) -> list:
        self.pull()
        return [m for _, m in self._receive(None, None)]

    def receive_into(self, handle, values_handlers, until_s: float | None = None) -> None:
        """`for m in self.receive(): handle(self, m)` over the inbox, except that a message the receive fast path
        takes and `values_handlers` has a handler for goes to `values_handlers[msg_id](self, values)` (its field
        values in wire order) with no pymavlink message object built (~2 us of the setpoint stream's per-message
        cost). Every message is received before the first is handled, as with `receive`.

        until_s (Unix seconds): only the datagrams that had arrived by then (and those of unknown arrival); the
        later ones stay in the inbox. The caller `pull`s first."""
        for fn, m in self._receive(values_handlers, until_s):
            if fn is None:
                handle(self, m)
            else:
                fn(self, m)

    def _take(self, until_s: float | None) -> list[bytes]:
        inbox = self._inbox
        if until_s is None or not inbox:
            out = [data for _, data in inbox]
            inbox.clear()
            return out
        out = []
        while inbox:
            t = inbox[0][0]
            if t is not None and t > until_s:
                break
            out.append(inbox.popleft()[1])
        return out

    def _receive(self, values_handlers, until_s: float | None) -> list:
        """(None, message) or (values handler, field values) per message of the inbox up to until_s, in order."""
        if not self._inbox:
            return []
        out = []
        mav = self.mav
        # The fast path only when pymavlink would accept what it accepts: no signing key (unsigned frames
        # may then be refused), no parser callback to call.
        fast = self.fast_receive and mav.signing.secret_key is None and mav.callback is None
        for data in self._take(until_s):
            if type(data) is tuple:  # an unframed message of a frameless pipe
                msg_id, system, component, seq, payload = data
                fn = values_handlers.get(msg_id) if values_handlers and fast else None
                spec = _FAST_RX.get(msg_id)
                if fn is not None and spec is not None:
                    _count_fast(mav, len(payload) + _V2_OVERHEAD)
                    out.append((fn, spec[3].unpack_from(payload)))
                    continue
                # Anything else as the frame it would have been: pymavlink judges it (signing, the message objects).
                cls = mavlink.mavlink_map.get(msg_id)
                if cls is None:
                    self.bad += 1
                    continue
                data = _frame(seq, system, component, msg_id, cls.crc_extra, payload)
            if fast and len(mav.buf) == mav.buf_index:  # nothing of an earlier datagram pending in pymavlink
                r = _fast_values(data)
                if r is not None:
                    msg_id, crc, t = r
                    fn = values_handlers.get(msg_id) if values_handlers else None
                    if fn is None:
                        out.append((None, _message(mav, data, msg_id, crc, t)))
                    else:
                        _count_fast(mav, len(data))
                        out.append((fn, t))
                    continue
            try:
                msgs = mav.parse_buffer(data) or []
            except mavlink.MAVError:
                self.bad += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                else:
                    out.append((None, m))
        self.received += len(out)
        return out

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: 0 = default rate, -1 = off, > 0 = period in us."""
        if msg_id not in STREAMABLE:
            return False
        if interval_us == 0:
            self.interval_s[msg_id] = self.default_interval_s.get(msg_id, 0.0)
        elif interval_us < 0:
            self.interval_s[msg_id] = 0.0
        else:
            self.interval_s[msg_id] = max(interval_us * 1e-6, 1e-3)
        self.next_due_s.pop(msg_id, None)
        self._next_any_s = -math.inf
        return True

    def due(self, now_s: float) -> list[int]:
        """Stream ids due at now_s. Each stream's next send is the next multiple of its period after now_s,
        counted from the link's first call (no drift, no bursts after a late tick). Streams of one period thus
        fall due in the same outer tick and leave in one datagram, however far apart their SET_MESSAGE_INTERVALs
        came: the agent's two control-rate streams had taken two datagrams per period whenever its two requests
        (or a retry of one) reached the sim in different ticks."""
        if now_s < self._next_any_s:
            return []  # half the outer ticks at 50 Hz telemetry: skip the walk over every stream
        origin = self._grid_origin_s
        if origin is None:
            origin = self._grid_origin_s = now_s
        # Counted from the origin (exact: two nearby floats), not from Unix time, whose quotient by a period
        # would lose the microseconds. The slack keeps a tick a rounding error before a grid point from
        # counting as the point before it, which would send the stream again on the next tick.
        since_s = now_s - origin + GRID_SLACK_S
        out = []
        nd = self.next_due_s
        first = math.inf
        for mid, period in self.interval_s.items():
            if period <= 0.0:
                continue
            t = nd.get(mid)
            if t is None or now_s >= t - GRID_SLACK_S:
                out.append(mid)
                t = origin + (math.floor(since_s / period) + 1) * period
                nd[mid] = t
            if t < first:
                first = t
        self._next_any_s = first - GRID_SLACK_S
        return out
