"""The run clock (DESIGN.md "Clock") and what the simulator does with it."""

from __future__ import annotations

import time

import pytest

from sim.clock import ScaledWallClock, clock_from_env
from sim.config import SimConfig
from sim.testing import Harness


def test_scaled_clock_formula():
    epoch = time.time() - 10.0
    c = ScaledWallClock(3.0, epoch)
    expected = epoch + 3.0 * (time.time() - epoch)
    assert c.now() == pytest.approx(expected, abs=0.05)  # 10 s ago at 3x: 30 s ahead of the epoch
    assert c.wall_until(c.now() + 3.0) == pytest.approx(1.0, abs=0.05)


def test_flags_win_over_environment(monkeypatch):
    monkeypatch.setenv("FORMATION_SPEED", "4")
    monkeypatch.setenv("FORMATION_EPOCH", "1000")
    c = clock_from_env(None, None)
    assert (c.speed, c.epoch_s) == (4.0, 1000.0)
    c = clock_from_env(2.0, 5.0)
    assert (c.speed, c.epoch_s) == (2.0, 5.0)
    with pytest.raises(ValueError):
        clock_from_env(0.0, None)


def test_time_boot_ms_and_physics_follow_the_injected_clock():
    h = Harness(SimConfig(vehicle_id=1), t0_s=5000.0)
    h.run(2.5, 0.1)
    assert h.ap.t_s == pytest.approx(5002.5, abs=1e-9)
    assert h.ap.step_index == 2500  # 1 kHz physics
    lp = h.client.of_type("LOCAL_POSITION_NED")
    assert lp[-1].time_boot_ms == pytest.approx(2500, abs=20)
    assert all(b.time_boot_ms > a.time_boot_ms for a, b in zip(lp, lp[1:], strict=False))
