"""The simulator's receive fast path (sim.link._decode_fast, added for speed: docs/PERFORMANCE.md) yields exactly
what pymavlink's parser yields for the hot incoming messages, and leaves every other datagram to pymavlink, so
a Link with it and one without see the same messages and count the same received / bad frames."""

from __future__ import annotations

import math
import random
import struct

from pymavlink.dialects.v20 import common as mavlink

from sim.link import _FAST_RX, Link, _decode_fast

_SPECIAL = (0.0, -0.0, 1.0, math.nan, math.inf, -math.inf, 1e-40, 3.4e38)


class _Pipe:
    def __init__(self, datagrams=()):
        self.inbox = list(datagrams)

    def send(self, data):
        pass

    def recv(self):
        out, self.inbox = self.inbox, []
        return out


def _value(rng: random.Random, fmt: str):
    if fmt in "fd":
        r = rng.random()
        if r < 0.35:
            return 0.0  # zero tails exercise the payload truncation
        if r < 0.5:
            return rng.choice(_SPECIAL)
        return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0]
    bits = {"B": 8, "b": 8, "H": 16, "h": 16, "I": 32, "i": 32, "Q": 64, "q": 64}[fmt]
    if rng.random() < 0.3:
        return 0
    if fmt.islower():
        return rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))
    return rng.randrange(1 << bits)


def _random_message(rng: random.Random, cls):
    args = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # wire order
    for name, fmt in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[name]
        code = {"float": "f", "double": "d", "uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h",
                "uint32_t": "I", "int32_t": "i", "uint64_t": "Q", "int64_t": "q"}[fmt]
        args.append([_value(rng, code) for _ in range(n)] if n else _value(rng, code))
    return cls(*args)


def _frame(rng: random.Random, cls) -> bytes:
    tx = mavlink.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
    tx.seq = rng.randrange(256)
    return bytes(_random_message(rng, cls).pack(tx))


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN (the parsed values come from the same bytes)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _state(m) -> dict:
    d = dict(vars(m))
    d["_header"] = vars(d["_header"])
    return d


def _assert_same_message(fast, ref):
    fs, rs = _state(fast), _state(ref)
    assert fs.keys() == rs.keys()
    for k in rs:
        assert _same(fs[k], rs[k]), (k, fs[k], rs[k])


def _parser():
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    return mav


def test_fast_decode_equals_pymavlink_for_random_messages():
    rng = random.Random(82)
    fast_mav, ref_mav = _parser(), _parser()
    for k in range(3000):
        cls = _FAST_RX[list(_FAST_RX)[k % len(_FAST_RX)]][0]
        data = _frame(rng, cls)
        ref = ref_mav.parse_buffer(data)
        fast = _decode_fast(fast_mav, data)
        assert fast is not None and len(ref) == 1
        _assert_same_message(fast, ref[0])
    for attr in ("total_packets_received", "total_bytes_received", "total_receive_errors", "expected_length",
                 "have_prefix_error", "buf_index"):
        assert getattr(fast_mav, attr) == getattr(ref_mav, attr), attr
    assert fast_mav.buf == ref_mav.buf == bytearray()


def _mangle(rng: random.Random, frames: list[bytes]) -> bytes:
    data = bytearray(rng.choice(frames))
    how = rng.randrange(9)
    if how == 0:  # one flipped bit anywhere
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif how == 1:  # cut short
        data = data[:rng.randrange(len(data))]
    elif how == 2:  # trailing junk
        data += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 6)))
    elif how == 3:  # two frames in one datagram
        data += rng.choice(frames)
    elif how == 4:  # signed / unknown incompatibility flags
        data[2] = rng.choice([1, 2, 0x80])
    elif how == 5:  # compat flags are ignored by both
        data[3] = rng.randrange(256)
    elif how == 6:  # a MAVLink 1 frame
        tx = mavlink.MAVLink(None, 9, 9)
        data = bytearray(tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx, force_mavlink1=True))
    elif how == 7:  # a frame split over two datagrams: the second half arrives as the next datagram
        cut = rng.randrange(1, len(data))
        return bytes(data[:cut]), bytes(data[cut:])
    return (bytes(data),)


def test_link_with_and_without_fast_path_agree_on_good_and_bad_datagrams():
    rng = random.Random(84)
    frames = [_frame(rng, _FAST_RX[mid][0]) for mid in _FAST_RX for _ in range(30)]
    tx = mavlink.MAVLink(None, 245, 191)
    frames += [bytes(tx.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx)),
               bytes(tx.timesync_encode(0, 5).pack(tx))]
    batches = []
    for _ in range(400):
        batch = []
        for _ in range(rng.randrange(1, 5)):
            batch.extend(_mangle(rng, frames) if rng.random() < 0.6 else (rng.choice(frames),))
        batches.append(batch)
    fast, ref = Link(_Pipe(), 1), Link(_Pipe(), 1)
    ref.fast_receive = False
    assert fast.fast_receive
    n = 0
    for batch in batches:
        fast.transport.inbox, ref.transport.inbox = list(batch), list(batch)
        got, want = fast.receive(), ref.receive()
        assert [m.get_type() for m in got] == [m.get_type() for m in want]
        for a, b in zip(got, want, strict=True):
            _assert_same_message(a, b)
        n += len(want)
        assert (fast.received, fast.bad) == (ref.received, ref.bad)
    assert n > 500 and ref.bad > 50  # both kinds really exercised
    for attr in ("total_packets_received", "total_bytes_received", "total_receive_errors"):
        assert getattr(fast.mav, attr) == getattr(ref.mav, attr), attr


def test_signing_key_turns_the_fast_path_off():
    rng = random.Random(1)
    link = Link(_Pipe(), 1)
    link.mav.signing.secret_key = bytes(32)
    link.mav.signing.allow_unsigned_callback = lambda mav, msg_id: False
    link.transport.inbox = [_frame(rng, mavlink.MAVLink_set_attitude_target_message)]
    assert link.receive() == [] and link.bad == 1  # pymavlink refused the unsigned frame


def test_setpoints_as_values_do_what_their_message_objects_do():
    """SimAutopilot hands the setpoint stream to its handlers as wire-order values (Link.receive_into), not as
    message objects: over a flight on good, refused, foreign, body-frame and mangled setpoints mixed with
    commands, a vehicle doing that and one given message objects for everything send the same bytes, fly the
    same and count the same refusals."""
    from sim.config import Model, SimConfig
    from sim.testing import Harness, level_q

    rng = random.Random(85)
    hover = Model().hover_thrust
    tx = mavlink.MAVLink(None, 245, 191)
    sat, spt = mavlink.MAVLink_set_attitude_target_message, mavlink.MAVLink_set_position_target_local_ned_message

    def setpoints() -> list[bytes]:
        out = []
        for _ in range(rng.randrange(1, 3)):
            r = rng.random()
            if r < 0.45:
                m = sat(0, rng.choice([0, 1, 1, 1, 7]), rng.choice([0, 1, 1, 5]), rng.choice([7, 7, 0, 0x47, 0x80]),
                        list(level_q(rng.uniform(-0.5, 0.5))) if rng.random() < 0.9 else [1.0, 1.0, 0.0, 0.0],
                        rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.choice([0.0, 0.0, 0.0, 30.0, math.nan]),
                        rng.choice([hover, hover * 1.03, hover, 1.5, math.nan]))
            elif r < 0.8:
                m = spt(0, rng.choice([0, 1, 9]), 1, rng.choice([1, 1, 8, 3]), rng.choice([0x9F8, 0xC3F, 0x83F, 0x200]),
                        rng.uniform(-1, 1), rng.uniform(-1, 1), -2.0 + rng.uniform(-0.5, 0.5), 0.0, 0.0, 0.0,
                        rng.uniform(-1, 1), rng.uniform(-1, 1), rng.choice([0.0, 1e3]), rng.uniform(-1, 1), 0.0)
            else:
                m = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
            data = bytes(m.pack(tx))
            tx.seq = (tx.seq + 1) & 0xFF
            out.extend(_mangle(rng, [data]) if rng.random() < 0.1 else (data,))
        return out

    script = [setpoints() for _ in range(300)]
    runs = []
    for values in (True, False):
        h = Harness(SimConfig(vehicle_id=1))
        if not values:
            h.ap.telemetry.handlers.values = {}
        sent, link_end = [], h.ap.links[0].transport
        link_end.send = lambda data, sent=sent, send=link_end.send: sent.append(bytes(data)) or send(data)
        h.client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        h.run(2.0)
        h.client.attitude(level_q(), hover)
        h.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        for batch in script:
            h.ap.links[0].transport.inbox.extend(batch)
            h.run(0.02)
        ap = h.ap
        runs.append((sent, ap.truth, ap.rejected_setpoints, ap.last_reject_reason, ap.handler_errors,
                     ap.commander.last_setpoint, ap.links[0].received, ap.links[0].bad, ap.mode_name))
    # Refusals and the telemetry stream really exercised: 8 s of flight, a datagram per 20 ms at the least.
    assert runs[0][2] > 20 and len(runs[0][0]) >= 400
    for i, (a, b) in enumerate(zip(runs[0], runs[1], strict=True)):
        assert repr(a) == repr(b), i  # repr: NaN fields (an uncontrolled setpoint axis) compare equal too
