"""Wire format v1: every validation rule of DESIGN.md, counted by reason and never raised."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent import wire
from agent.clock import ManualClock, RunClock, clock_from_args


def good(**kw):
    m = {"ver": 1, "id": 3, "seq": 5, "t": 100.0, "p": [1.0, 2.0, 3.0], "vel": [0.1, 0.2, 0.3], "phase": "READY"}
    m.update(kw)
    return msgpack.packb(m)


def test_round_trip_and_extra_keys():
    enc = wire.StateEncoder(3, run=42)
    v = wire.StateValidator()
    s = v.decode(3, enc.encode(10.0, (1.0, 2.0, 3.0), (0.5, 0.0, -0.5), (0.0, 0.1, 0.0), "FORMATION"))
    assert s == wire.State(3, 0, 10.0, (1.0, 2.0, 3.0), (0.5, 0.0, -0.5), (0.0, 0.1, 0.0), "FORMATION", 42)
    assert enc.seq == 1
    s2 = v.decode(3, good(seq=7, t=11.0, future_key={"x": 1}, acc=None))
    assert s2 is not None and s2.seq == 7 and s2.acc is None
    assert v.rejected.total == 0


@pytest.mark.parametrize("data,reason", [
    (b"\xc1\xff\x00", "decode"),
    (msgpack.packb([1, 2, 3]), "not_map"),
    (good(ver=2), "version"),
    (good(ver=True), "version"),
    (good(id=4), "id"),
    (good(id="3"), "id"),
    (good(seq=1.5), "field"),
    (good(p=[1.0, 2.0]), "field"),
    (good(vel="fast"), "field"),
    (good(p=[1.0, True, 2.0]), "field"),
    (good(phase=3), "field"),
    (good(run="x"), "field"),
    (good(acc=[1, 2]), "field"),
    (good(p=[float("nan"), 0.0, 0.0]), "non_finite"),
    (good(vel=[0.0, float("inf"), 0.0]), "non_finite"),
    (good(t=float("nan")), "non_finite"),
    (good(acc=[0.0, 0.0, float("-inf")]), "non_finite"),
    (good(p=[1e4 + 1, 0.0, 0.0]), "range"),
    (good(vel=[0.0, 0.0, -100.5]), "range"),
    (good(acc=[1001.0, 0.0, 0.0]), "range"),
    (good(seq=-1), "range"),
])
def test_each_rejection_is_counted_by_reason(data, reason):
    v = wire.StateValidator()
    assert v.decode(3, data) is None
    assert v.rejected.as_dict() == {reason: 1}


def test_limits_are_inclusive():
    v = wire.StateValidator()
    assert v.decode(3, good(p=[1e4, -1e4, 0.0], vel=[100.0, 0.0, 0.0], acc=[1e3, 0, 0])) is not None


def test_seq_must_increase_within_a_run():
    v = wire.StateValidator()
    assert v.decode(3, good(seq=5, t=1.0, run=7))
    assert v.decode(3, good(seq=5, t=1.1, run=7)) is None  # duplicate seq
    assert v.decode(3, good(seq=4, t=1.2, run=7)) is None  # older seq, same run (even with a newer t)
    assert v.decode(3, good(seq=6, t=1.3, run=7))
    assert v.rejected.as_dict() == {"seq": 2}


def test_restarted_sender_is_accepted_and_late_old_run_is_not():
    v = wire.StateValidator()
    assert v.decode(3, good(seq=900, t=50.0, run=1))
    assert v.decode(3, good(seq=0, t=51.0, run=2))  # restart: new run, newer t, seq from 0
    assert v.decode(3, good(seq=1, t=51.02, run=2))
    assert v.decode(3, good(seq=901, t=50.02, run=1)) is None  # a late sample of the old run
    assert v.rejected.as_dict() == {"seq": 1}


def test_restart_without_run_id_uses_t():
    v = wire.StateValidator()
    assert v.decode(3, good(seq=900, t=50.0))
    assert v.decode(3, good(seq=0, t=49.0)) is None  # lower seq and older t: a replay
    assert v.decode(3, good(seq=0, t=51.0))  # lower seq but newer t: a restarted sender
    assert v.rejected.as_dict() == {"seq": 1}


def test_senders_are_tracked_separately():
    v = wire.StateValidator()
    assert v.decode(3, good(seq=5))
    assert v.decode(4, good(id=4, seq=1))
    assert v.rejected.total == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64) | st.builds(msgpack.packb, st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers(-2**63, 2**63 - 1) | st.text(max_size=5),
    lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=5), ch, max_size=6))))
def test_never_raises_on_garbage(data):
    v = wire.StateValidator()
    rej = wire.Rejections()
    v.decode(3, data)
    wire.decode_command(data, rej)
    wire.decode_status(data)


def test_one_payload_is_checked_once_and_judged_by_each_receiver(monkeypatch):
    """The in-memory hub hands one bytes object to every child: it is unpacked once, while sequence checks and
    counters stay each receiver's own."""
    calls = []
    check = wire._check_state
    monkeypatch.setattr(wire, "_check_state", lambda k, d: calls.append(k) or check(k, d))
    a, b, c = wire.StateValidator(), wire.StateValidator(), wire.StateValidator()
    assert a.decode(3, good(seq=9, t=101.0))  # a has seen a newer sample of sender 3
    data = good(seq=5)
    sa, sb, sc = a.decode(3, data), b.decode(3, data), c.decode(3, data)
    assert sa is None and sb is not None and sb is sc  # the same immutable State
    assert calls == [3, 3]  # the first sample, then the shared one once
    assert a.rejected.as_dict() == {"seq": 1} and b.rejected.total == 0 and c.rejected.total == 0
    assert b.decode(3, data) is None and b.rejected.as_dict() == {"seq": 1}  # the same object again: a replay
    bad = good(p=[float("nan"), 0.0, 0.0])
    assert a.decode(3, bad) is None and b.decode(3, bad) is None
    assert a.rejected.as_dict() == {"seq": 1, "non_finite": 1} and b.rejected.as_dict() == {"seq": 1, "non_finite": 1}
    assert a.decode(4, data) is None and a.rejected.as_dict()["id"] == 1  # the key's id is part of the check
    assert calls == [3, 3, 3, 4]


_payload = st.one_of(
    st.builds(lambda seq, t, run: good(seq=seq, t=t, run=run), st.integers(-1, 6),
              st.sampled_from([1.0, 2.0, 3.0, float("nan")]), st.sampled_from([None, 1, 2, "x"])),
    st.sampled_from([b"\xc1", msgpack.packb([1]), good(id=4), good(p=[1e5, 0.0, 0.0]), good(acc=[1, 2, 3])]),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(_payload, st.lists(st.integers(0, 2), max_size=4)), max_size=12))
def test_shared_decode_equals_decoding_a_copy_per_receiver(deliveries):
    """Each delivery is one payload object handed to some of three receivers: what they accept, the States and
    every counter are those of receivers that each decode their own copy (which nothing can share)."""
    shared = [wire.StateValidator() for _ in range(3)]
    alone = [wire.StateValidator() for _ in range(3)]
    for data, receivers in deliveries:
        for r in receivers:
            assert shared[r].decode(3, data) == alone[r].decode(3, bytes(bytearray(data)))
    for x, y in zip(shared, alone, strict=True):
        assert x.rejected.as_dict() == y.rejected.as_dict()
        assert x._last == y._last


def cmd(**kw):
    m = {"ver": 1, "cmd": "start", "cid": "abc", "t": 10.0, "start_t": 12.0}
    m.update(kw)
    return msgpack.packb(m)


def test_commands_valid_and_round_trip():
    rej = wire.Rejections()
    c = wire.decode_command(cmd(to=[2, 3]), rej)
    assert c == wire.Command("start", "abc", 10.0, 12.0, None, None, (2, 3))
    assert c.for_vehicle(2) and not c.for_vehicle(4)
    g = wire.Command("goto", "g1", 1.0, target=(1.0, 2.0, 0.5), duration=4.0)
    assert wire.decode_command(wire.encode_command(g), rej) == g
    assert rej.total == 0


@pytest.mark.parametrize("data,reason", [
    (b"\xc1", "cmd_decode"), (msgpack.packb("start"), "cmd_not_map"), (cmd(ver=0), "cmd_version"),
    (cmd(cmd="explode"), "cmd_field"), (cmd(cid=""), "cmd_field"), (cmd(cid=None), "cmd_field"),
    (cmd(start_t=None), "cmd_field"), (cmd(start_t=float("nan")), "cmd_non_finite"),
    (cmd(t=float("inf")), "cmd_non_finite"), (cmd(cmd="goto", start_t=None), "cmd_field"),
    (cmd(cmd="goto", start_t=None, target=[0, 0, float("nan")]), "cmd_non_finite"),
    (cmd(cmd="goto", start_t=None, target=[2e4, 0, 0]), "cmd_range"),
    (cmd(duration=-1.0), "cmd_range"), (cmd(to=["a"]), "cmd_field"),
])
def test_command_rejections(data, reason):
    rej = wire.Rejections()
    assert wire.decode_command(data, rej) is None
    assert rej.as_dict() == {reason: 1}


def test_status_round_trip():
    s = {"id": 2, "phase": "READY", "loop": {"rate_hz": 50.0}}
    out = wire.decode_status(wire.encode_status(s))
    assert out == {**s, "ver": 1}
    assert wire.decode_status(msgpack.packb({"ver": 1})) is None


def test_clocks():
    c = RunClock(10.0, epoch_s=0.0)
    import time
    assert abs(c.now() - 10.0 * time.time()) < 1.0
    m = ManualClock(5.0)
    m.sleep_until(7.5)
    assert m.now() == 7.5
    m.sleep_until(1.0)
    assert m.now() == 7.5
    c2 = clock_from_args(None, None, env={"FORMATION_SPEED": "4", "FORMATION_EPOCH": "1000"})
    assert c2.speed == 4.0 and c2.epoch_s == 1000.0
    assert clock_from_args(2.0, 5.0, env={"FORMATION_SPEED": "4"}).speed == 2.0
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError):
            RunClock(bad)
    with pytest.raises(ValueError):
        clock_from_args(env={"FORMATION_SPEED": "fast"})
