"""Neighbour policy: fresh / stale (extrapolated) / lost (age or liveliness) / rejoin, age statistics;
and the agent's reaction in the lockstep fleet: lost_action hold or land, rejoin, refused setpoints."""

from __future__ import annotations

import math

import pytest

from agent import wire
from agent.neighbours import NeighbourTable
from tests.test_agent_lockstep import Fleet


def sample(enc, t, p=(1.0, 2.0, 3.0), v=(1.0, -2.0, 0.5)):
    return enc.encode(t, p, v, None, "FORMATION")


def table():
    return NeighbourTable([2, 3], stale_after_s=0.06, lost_after_s=0.5)


def test_never_heard_is_lost():
    nb = table()
    assert nb.live(10.0) == {} and nb.counts(10.0) == {"ok": 0, "stale": 0, "lost": 2}
    assert nb.all_lost(10.0)


def test_fresh_stale_extrapolated_then_lost():
    nb, enc = table(), wire.StateEncoder(2)
    assert nb.on_sample(2, 10.001, sample(enc, 10.0))
    assert nb.live(10.05) == {2: ((1.0, 2.0, 3.0), (1.0, -2.0, 0.5))}  # age 50 ms <= 60 ms: as received
    assert nb.status_of(2, 10.059) == "ok"
    live = nb.live(10.2)  # stale: p + v * age
    assert nb.status_of(2, 10.2) == "stale"
    assert live[2][0] == pytest.approx((1.2, 1.6, 3.1)) and live[2][1] == (1.0, -2.0, 0.5)
    assert nb.status_of(2, 10.5) == "stale" and 2 in nb.live(10.5)
    assert nb.status_of(2, 10.5001) == "lost" and nb.live(10.5001) == {}
    assert nb.counts(10.2) == {"ok": 0, "stale": 1, "lost": 1}
    assert not nb.all_lost(10.2) and nb.all_lost(10.6)


def test_lost_parent_rejoins_with_a_new_sample():
    nb, enc = table(), wire.StateEncoder(2)
    nb.on_sample(2, 10.0, sample(enc, 10.0))
    assert nb.status_of(2, 11.0) == "lost"
    nb.on_sample(2, 11.0, sample(enc, 11.0))
    assert nb.status_of(2, 11.0) == "ok"


def test_liveliness_delete_is_lost_at_once_and_a_new_sample_rejoins():
    nb, enc = table(), wire.StateEncoder(2)
    nb.on_sample(2, 10.0, sample(enc, 10.0))
    nb.on_liveliness(2, False)
    assert nb.status_of(2, 10.0) == "lost" and nb.live(10.0) == {}
    nb.on_liveliness(2, True)  # a token alone brings nothing to control with
    assert nb.status_of(2, 10.01) == "lost"
    restarted = wire.StateEncoder(2)  # new process: new run, seq from 0
    assert nb.on_sample(2, 10.02, sample(restarted, 10.02))
    assert nb.status_of(2, 10.02) == "ok"


def test_only_parents_count_and_rejections_are_counted():
    nb, enc = table(), wire.StateEncoder(9)
    assert not nb.on_sample(9, 1.0, sample(enc, 1.0))  # not a parent: ignored, not a rejection
    assert nb.rejected.total == 0
    assert not nb.on_sample(2, 1.0, b"garbage")
    assert not nb.on_sample(2, 1.0, sample(wire.StateEncoder(3), 1.0))  # id 3 on key 2
    assert nb.rejected.as_dict() == {"decode": 1, "id": 1}


def test_age_statistics_ms():
    nb, enc = table(), wire.StateEncoder(2)
    for i in range(100):  # ages 1 ms .. 100 ms
        nb.on_sample(2, 10.0 + i * 0.2 + (i + 1) * 1e-3, sample(enc, 10.0 + i * 0.2))
    s = nb.age_stats_ms()
    assert s["p50"] == pytest.approx(51.0, abs=1e-6)
    assert s["p99"] == pytest.approx(100.0, abs=1e-6)
    assert s["max"] == pytest.approx(100.0, abs=1e-6)


def test_default_stale_after_is_three_periods():
    f = Fleet()
    assert f.sc.stale_after_s == pytest.approx(3 / 50)
    assert f.agents[3].nb.stale_after_s == pytest.approx(0.06) and f.agents[3].nb.lost_after_s == 0.5


@pytest.mark.parametrize("action,mode", [("hold", "AUTO.LOITER"), ("land", "AUTO.LAND")])
def test_lost_action_and_rejoin(action, mode):
    f = Fleet(overrides=[f"comms.lost_action={action}"])
    f.fly_to_formation()
    a3 = f.agents[3]
    assert a3.phase == "FORMATION" and a3.link.mode_name == "OFFBOARD"
    f.frozen.add(2)  # vehicle 2's agent stops (frozen process: no more states, token still there)
    t_freeze = f.clock.now()
    f.run_until(lambda: a3.degraded is not None, 2.0)
    assert a3.degraded == action
    assert 0.5 < f.clock.now() - t_freeze <= 0.5 + 2 * f.dt  # lost_after, then the very next tick
    f.run(0.2)
    assert a3.link.mode_name == mode
    st = a3.status(f.clock.now())
    assert st["degraded"] == action and st["comms"]["parents"] == {"ok": 0, "stale": 0, "lost": 1}
    assert f.px[3].setpoints[-1]  # hold setpoints keep streaming for the switch back
    f.frozen.clear()  # 2 is back
    f.run_until(lambda: a3.degraded is None, 2.0)
    assert a3.link.mode_name == "OFFBOARD" and a3.phase == "FORMATION"
    f.run(5.0)
    assert f.tracking_error(3) < 0.3


@pytest.mark.parametrize("action", ["hold", "land"])
def test_a_parent_back_before_the_lost_action_is_acknowledged_still_rejoins(action):
    """The link believes a mode change once the autopilot acknowledges it. A parent back before that ack must not be
    taken for "the vehicle is still in OFFBOARD": the agent waits for the ack, then asks for OFFBOARD again. (A CI
    run of test_hostile_live, whose flood makes vehicle 3's only parent flicker between lost and back, ended with
    vehicle 3 in READY and failsafe mode:AUTO.LOITER.)"""
    f = Fleet(overrides=[f"comms.lost_action={action}"])
    f.fly_to_formation()
    a3, px = f.agents[3], f.px[3]
    held, real_ack = [], px.ack
    px.ack = lambda cmd, result: held.append((cmd, result))  # the autopilot's answers are late
    f.frozen.add(2)
    f.run_until(lambda: a3.degraded is not None, 2.0)
    f.frozen.clear()  # back before the lost action's ack
    f.run(0.1)
    assert px.mode != "OFFBOARD" and held  # the vehicle did change mode; the agent has not heard so yet
    px.ack = real_ack
    for cmd, result in held:
        real_ack(cmd, result)
    f.run(3.0)
    assert (a3.phase, a3.failsafe, a3.degraded, a3.link.mode_name) == ("FORMATION", None, None, "OFFBOARD")
    assert px.mode == "OFFBOARD"


def test_liveliness_delete_triggers_lost_action_at_once():
    f = Fleet()
    f.fly_to_formation()
    f.buses[2].close()  # the token goes: DELETE
    f.frozen.add(2)
    f.run(2 * f.dt)
    assert f.agents[3].degraded == "hold"


def test_refused_setpoint_falls_back_to_hold(monkeypatch):
    f = Fleet()
    f.fly_to_formation()
    a2 = f.agents[2]
    real = a2.controller.update

    def poisoned(*args, **kw):
        c = real(*args, **kw)
        return c._replace(q=(math.nan, 0.0, 0.0, 0.0))

    monkeypatch.setattr(a2.controller, "update", poisoned)
    n_before = len(f.px[2].setpoints)
    f.run(0.5)
    assert a2.failsafe == "bad_setpoint" and a2.phase == "READY" and f.px[2].mode == "LOITER"
    assert a2.link.refused == 1
    assert all(math.isfinite(x) for m in f.px[2].setpoints[n_before:] for x in m.q)
