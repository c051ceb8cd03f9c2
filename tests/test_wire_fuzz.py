"""Fuzzing the wire decoders (agent.wire.StateValidator.decode, decode_command): never raise, reject and
count every bad input, accept only what satisfies every rule of DESIGN.md "Wire format".

Two layers, together well over 100,000 inputs in a few seconds of CI:
  - a seeded bulk generator (BULK_* inputs) whose every input carries its expected verdict: one known
    defect applied to a valid message (wrong type, missing key, NaN/Inf, huge number, wrong id or version,
    not a map, truncated bytes, a replayed seq) must be rejected with that reason; valid messages in
    between must be accepted; random bytes must be rejected. rejected total == invalid inputs, exactly.
  - hypothesis, for structure the generator does not think of: arbitrary msgpack values and maps built
    from the real field names with arbitrary values. There the oracle is the invariant: a call returns a
    fully valid object and counts nothing, or returns None and counts exactly one rejection.
"""

from __future__ import annotations

import math
import random

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import wire

BULK_STATE = 70_000
BULK_CMD = 40_000
HYP_EXAMPLES = 1_200  # per hypothesis test below (4 tests): structure, not bulk

NAN, INF = float("nan"), float("inf")
KEY_ID = 4


# ------------------------------------------------------------------------------------------ state oracle


def valid_state(seq: int, t: float, run: int = 77) -> dict:
    return {"ver": 1, "id": KEY_ID, "seq": seq, "t": t, "p": [1.0, -2.0, 3.0], "vel": [0.1, 0.0, -0.2],
            "acc": [0.0, 0.0, 0.5], "phase": "formation", "run": run}


def _set(path, value):
    def f(m):
        if isinstance(path, tuple):
            m[path[0]] = list(m[path[0]])
            m[path[0]][path[1]] = value
        else:
            m[path] = value
        return m
    return f


def _del(key):
    def f(m):
        del m[key]
        return m
    return f


# (expected reason, mutation of a valid state map): each makes the message invalid for exactly that reason
STATE_DEFECTS = [
    ("version", _set("ver", 2)), ("version", _set("ver", True)), ("version", _set("ver", "1")),
    ("version", _del("ver")), ("version", _set("ver", None)),
    ("id", _set("id", KEY_ID + 1)), ("id", _set("id", True)), ("id", _set("id", str(KEY_ID))),
    ("id", _set("id", float(KEY_ID))), ("id", _del("id")),
    ("field", _del("seq")), ("field", _set("seq", 3.0)), ("field", _set("seq", "3")), ("field", _set("seq", False)),
    ("field", _del("t")), ("field", _set("t", "now")), ("field", _set("t", None)), ("field", _set("t", [1.0])),
    ("field", _set("phase", 3)), ("field", _set("phase", None)), ("field", _set("run", "x")),
    ("field", _set("run", True)), ("field", _del("p")), ("field", _set("p", [1.0, 2.0])),
    ("field", _set("p", [1.0, 2.0, 3.0, 4.0])), ("field", _set(("p", 1), "2")), ("field", _set(("vel", 0), None)),
    ("field", _set(("p", 2), True)), ("field", _set("vel", {"x": 1})), ("field", _set("acc", [1, 2])),
    ("field", _set("p", "xyz")),
    ("non_finite", _set("t", NAN)), ("non_finite", _set("t", INF)), ("non_finite", _set("t", -INF)),
    ("non_finite", _set(("p", 0), NAN)), ("non_finite", _set(("vel", 2), -INF)), ("non_finite", _set(("acc", 1), INF)),
    ("range", _set("seq", -1)), ("range", _set(("p", 0), 1e4 + 1)), ("range", _set(("p", 1), -1e300)),
    ("range", _set(("p", 2), 2**63 - 1)), ("range", _set(("vel", 0), 100.5)), ("range", _set(("acc", 2), -1e3 - 1)),
    ("range", _set(("vel", 1), 1.7e308)),
]
NOT_MAPS = [[1, 2, 3], 1, "state", None, 3.5, True, b"bytes", []]


def test_bulk_state_inputs_rejected_and_counted_exactly():
    rng = random.Random(20240601)
    v = wire.StateValidator()
    seq, t = 0, 0.0
    expected: dict[str, int] = {}
    invalid = accepted = 0
    for i in range(BULK_STATE):
        kind = rng.random()
        reason = None
        if kind < 0.12:  # a valid message, newer than the last accepted
            seq += rng.randint(1, 3)
            t += 0.02
            data = msgpack.packb(valid_state(seq, t))
        elif kind < 0.62:
            reason, mutate = STATE_DEFECTS[rng.randrange(len(STATE_DEFECTS))]
            data = msgpack.packb(mutate(valid_state(seq + 1, t + 0.01)))
        elif kind < 0.67:
            reason, data = "not_map", msgpack.packb(NOT_MAPS[rng.randrange(len(NOT_MAPS))])
        elif kind < 0.77:  # a valid message cut short: always incomplete msgpack
            full = msgpack.packb(valid_state(seq + 1, t + 0.01))
            reason, data = "decode", full[:rng.randrange(1, len(full))]
        elif kind < 0.87:  # replayed or stale: same run, seq not newer (t newer or not)
            reason = "seq"
            data = msgpack.packb(valid_state(rng.randint(0, seq), t + rng.choice([-1.0, 0.0, 5.0])))
        else:  # random bytes (length 0..64): whatever they decode to, they are not a valid state
            reason = "?"
            data = rng.randbytes(rng.randrange(0, 65))
        before = v.rejected.total
        before_reason = v.rejected.counts[reason] if reason else 0
        out = v.decode(KEY_ID, data)
        if reason is None:
            assert out is not None and out.seq == seq, (i, data)
            accepted += 1
        else:
            assert out is None, (i, reason, data)
            assert v.rejected.total == before + 1
            assert reason == "?" or v.rejected.counts[reason] == before_reason + 1, (i, reason, data)
            invalid += 1
            if reason != "?":
                expected[reason] = expected.get(reason, 0) + 1
    counts = v.rejected.as_dict()
    assert v.rejected.total == invalid and accepted + invalid == BULK_STATE
    for reason, n in expected.items():  # random bytes add to decode/not_map/version/..., never subtract
        assert counts.get(reason, 0) >= n, (reason, counts)
    assert sum(counts.get(r, 0) - expected.get(r, 0) for r in counts) == invalid - sum(expected.values())
    assert accepted > 0.1 * BULK_STATE and len(expected) == 8  # every reason exercised


def test_restarted_sender_is_accepted_but_an_old_run_is_not():
    v = wire.StateValidator()
    assert v.decode(KEY_ID, msgpack.packb(valid_state(50, 100.0, run=1))) is not None
    assert v.decode(KEY_ID, msgpack.packb(valid_state(0, 101.0, run=2))) is not None  # restart: new run, newer t
    assert v.decode(KEY_ID, msgpack.packb(valid_state(51, 100.5, run=1))) is None  # late message of the old run
    assert v.rejected.as_dict() == {"seq": 1}


# ---------------------------------------------------------------------------------------- command oracle


def valid_cmd(name: str) -> dict:
    m = {"ver": 1, "cmd": name, "cid": "c-1", "t": 10.0}
    if name == "start":
        m["start_t"] = 12.0
    if name == "goto":
        m |= {"target": [1.0, 2.0, 1.5], "duration": 4.0}
    if name in ("land", "hold"):
        m["to"] = [2, 3]
    return m


CMD_DEFECTS = [  # (reason, applies to, mutation)
    ("cmd_version", None, _set("ver", 0)), ("cmd_version", None, _del("ver")),
    ("cmd_version", None, _set("ver", False)),
    ("cmd_field", None, _set("cmd", "explode")), ("cmd_field", None, _set("cmd", 1)), ("cmd_field", None, _del("cmd")),
    ("cmd_field", None, _set("cid", "")), ("cmd_field", None, _set("cid", 5)), ("cmd_field", None, _del("t")),
    ("cmd_field", None, _set("t", "soon")), ("cmd_field", None, _set("t", True)),
    ("cmd_non_finite", None, _set("t", NAN)), ("cmd_non_finite", None, _set("t", INF)),
    ("cmd_field", "start", _del("start_t")), ("cmd_field", "start", _set("start_t", "x")),
    ("cmd_non_finite", "start", _set("start_t", -INF)),
    ("cmd_field", "goto", _del("target")), ("cmd_field", "goto", _set("target", [1.0, 2.0])),
    ("cmd_non_finite", "goto", _set(("target", 0), NAN)), ("cmd_range", "goto", _set(("target", 2), 2e4)),
    ("cmd_range", "goto", _set("duration", 0.0)), ("cmd_range", "goto", _set("duration", -3.0)),
    ("cmd_range", "goto", _set("duration", 1e9)), ("cmd_range", "goto", _set("duration", NAN)),
    ("cmd_field", "goto", _set("duration", "4")),
    ("cmd_field", "land", _set("to", 2)), ("cmd_field", "land", _set("to", [2, True])),
    ("cmd_field", "hold", _set("to", ["2"])), ("cmd_field", "hold", _set("to", [2.0])),
]


def test_bulk_command_inputs_rejected_and_counted_exactly():
    rng = random.Random(77)
    rej = wire.Rejections()
    expected: dict[str, int] = {}
    invalid = accepted = 0
    for i in range(BULK_CMD):
        kind = rng.random()
        name = wire.COMMANDS[rng.randrange(len(wire.COMMANDS))]
        reason = None
        if kind < 0.15:
            data = msgpack.packb(valid_cmd(name))
        elif kind < 0.7:
            reason, applies, mutate = CMD_DEFECTS[rng.randrange(len(CMD_DEFECTS))]
            data = msgpack.packb(mutate(valid_cmd(applies or name)))
        elif kind < 0.75:
            reason, data = "cmd_not_map", msgpack.packb(NOT_MAPS[rng.randrange(len(NOT_MAPS))])
        elif kind < 0.85:
            full = msgpack.packb(valid_cmd(name))
            reason, data = "cmd_decode", full[:rng.randrange(1, len(full))]
        else:
            reason, data = "?", rng.randbytes(rng.randrange(0, 48))
        before = rej.total
        before_reason = rej.counts[reason] if reason else 0
        out = wire.decode_command(data, rej)
        if reason is None:
            assert out is not None and out.cmd == name, (i, data)
            accepted += 1
        else:
            assert out is None, (i, reason, data)
            assert rej.total == before + 1
            assert reason == "?" or rej.counts[reason] == before_reason + 1, (i, reason, data)
            invalid += 1
            if reason != "?":
                expected[reason] = expected.get(reason, 0) + 1
    counts = rej.as_dict()
    assert rej.total == invalid and accepted + invalid == BULK_CMD
    for reason, n in expected.items():
        assert counts.get(reason, 0) >= n, (reason, counts)
    assert set(counts) <= {"cmd_decode", "cmd_not_map", "cmd_version", "cmd_field", "cmd_non_finite", "cmd_range"}
    assert len(expected) == 6


# --------------------------------------------------------------------------------------------- hypothesis

FIELDS = ["ver", "id", "seq", "t", "p", "vel", "acc", "phase", "run", "cmd", "cid", "start_t", "target",
          "duration", "to"]
scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=8)
           | st.sampled_from(["takeoff", "start", "land", "hold", "goto"]) | st.just(1) | st.just(KEY_ID))
vec = st.lists(st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=True, allow_infinity=True) | st.booleans(),
               min_size=0, max_size=4)
values = st.recursive(scalars | vec, lambda ch: st.lists(ch, max_size=4)
                      | st.dictionaries(st.text(max_size=5) | st.integers(-5, 5), ch, max_size=4), max_leaves=12)
field_maps = st.dictionaries(st.sampled_from(FIELDS), scalars | vec | values, max_size=len(FIELDS))
near_valid_state = st.fixed_dictionaries(
    {"ver": st.just(1) | scalars, "id": st.just(KEY_ID) | scalars, "seq": st.integers(-3, 2**64 - 1) | scalars,
     "t": st.floats(allow_nan=True, allow_infinity=True) | scalars, "p": vec, "vel": vec,
     "phase": st.text(max_size=4) | scalars},
    optional={"acc": vec | st.none(), "run": st.integers(0, 2**31) | scalars})

FUZZ = settings(max_examples=HYP_EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _finite3(v, limit) -> bool:
    return len(v) == 3 and all(isinstance(x, float) and math.isfinite(x) and abs(x) <= limit for x in v)


def check_state(data: bytes) -> None:
    v = wire.StateValidator()
    out = v.decode(KEY_ID, data)
    if out is None:
        assert v.rejected.total == 1
        return
    assert v.rejected.total == 0
    assert out.id == KEY_ID and isinstance(out.seq, int) and out.seq >= 0 and math.isfinite(out.t)
    assert _finite3(out.p, wire.P_MAX_M) and _finite3(out.vel, wire.V_MAX_MPS)
    assert out.acc is None or _finite3(out.acc, wire.A_MAX_MPS2)
    assert isinstance(out.phase, str)


def check_cmd(data: bytes) -> None:
    rej = wire.Rejections()
    out = wire.decode_command(data, rej)
    if out is None:
        assert rej.total == 1
        return
    assert rej.total == 0
    assert out.cmd in wire.COMMANDS and isinstance(out.cid, str) and out.cid and math.isfinite(out.t)
    assert (out.start_t is not None) == (out.cmd == "start") or out.start_t is not None
    assert out.start_t is None or math.isfinite(out.start_t)
    assert out.target is None or _finite3(out.target, wire.P_MAX_M)
    assert out.cmd != "goto" or out.target is not None
    assert out.duration is None or 0 < out.duration < 1e4
    assert out.to is None or all(type(x) is int for x in out.to)


def _pack(x) -> bytes:
    return msgpack.packb(x, use_bin_type=True)


@FUZZ
@given(st.binary(max_size=96))
def test_random_bytes_never_raise(data):
    check_state(data)
    check_cmd(data)


@FUZZ
@given(field_maps)
def test_maps_of_real_fields_with_arbitrary_values(m):
    check_state(_pack(m))
    check_cmd(_pack(m))


@FUZZ
@given(near_valid_state)
def test_near_valid_states(m):
    check_state(_pack(m))


@FUZZ
@given(values)
def test_arbitrary_msgpack_values(x):
    data = _pack(x)
    check_state(data)
    check_cmd(data)
