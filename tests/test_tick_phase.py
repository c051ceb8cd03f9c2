"""[comms] tick_stagger_ms: the agents tick parents first on the run clock's grid (agent.loop.tick_phase_s)."""

from __future__ import annotations

import math
import statistics
import threading

import pytest
import zenoh

from agent.clock import ManualClock
from agent.loop import run_agents, tick_phase_s
from agent.scenario import parents_first, parse_scenario
from sim.ports import free_udp_port
from tests.test_agent_process import Watcher, agent_cmd, fleet, run_fake_px4, spawn, zcfg  # noqa: F401 (fixtures)

HEAD = """
name = "phase"
duration = 10.0
[control]
rate_hz = {rate}
[comms]
tick_stagger_ms = {stagger}
"""


def _scenario(rate_hz: float, stagger_ms: float, vehicles: str, edges: list[tuple[int, int]]):
    text = HEAD.format(rate=rate_hz, stagger=stagger_ms) + vehicles
    text += "".join(f"[[edges]]\nfrom = {a}\nto = {b}\n" for a, b in edges)
    return parse_scenario(text)


def _vehicles(ids: list[int], virtual: int | None = None) -> str:
    out = ""
    for i, vid in enumerate(ids):
        role = 'role = "virtual"\n' if vid == virtual else ('role = "leader"\n' if virtual is None and i == 0 else "")
        out += f"[[vehicles]]\nid = {vid}\n{role}slot = [{i}.0, 0.0, 1.0]\nstart = [{i}.0, 0.0, 0.0]\n"
    return out


def test_parents_first_puts_every_parent_before_its_children_and_breaks_a_cycle_in_scenario_order():
    # listed children first: 4 <- 3 <- 2 <- 1 (the leader), and 5 with two parents
    sc = _scenario(50, 1.0, _vehicles([1, 4, 5, 3, 2]), [(1, 2), (2, 3), (3, 4), (2, 5), (4, 5)])
    assert parents_first(sc) == [1, 2, 3, 4, 5]
    # a cycle 2 <-> 3 under the virtual leader 1: neither is ready after 1; 2 goes first (one parent still to come,
    # as 3, and listed first), then 3, then 4
    sc = _scenario(50, 1.0, _vehicles([1, 2, 3, 4], virtual=1), [(1, 2), (3, 2), (2, 3), (3, 4)])
    assert parents_first(sc) == [1, 2, 3, 4]


def test_the_phase_is_the_rank_times_the_stagger_modulo_the_period():
    sc = _scenario(100, 1.5, _vehicles([1, 2, 3, 4, 5, 6, 7, 8]), [(i, i + 1) for i in range(1, 8)])
    # ranks 0..7 at 1.5 ms in a 10 ms period: 0, 1.5, ..., 9.0, then 10.5 -> 0.5
    assert [round(1e3 * tick_phase_s(sc, v), 6) for v in range(1, 9)] == [0.0, 1.5, 3.0, 4.5, 6.0, 7.5, 9.0, 0.5]
    free = _scenario(100, 0.0, _vehicles([1, 2]), [(1, 2)])
    assert tick_phase_s(free, 2) is None  # the default: each agent from its own start


class _FakeAgent:
    """What run_agents needs of an Agent: its period, clock, tick and loop statistics."""

    def __init__(self, clock, period_s):
        self.clock, self.period_s, self.ticks_at = clock, period_s, []
        self.stats = type("S", (), {"deadline_misses": 0, "ticks": 0, "record": lambda self, late: None})()

    def tick(self, now):
        self.ticks_at.append(now)
        self.stats.ticks += 1


@pytest.mark.parametrize("phase_s,first", [(None, 1000.0037), (0.004, 1000.004), (0.002, 1000.012)])
def test_run_agents_ticks_on_the_grid_at_its_phase(phase_s, first):
    clock = ManualClock(1000.0037)
    a = _FakeAgent(clock, 0.01)
    run_agents([a], lambda: False, max_ticks=5, phase_s=phase_s)
    assert a.ticks_at == pytest.approx([first + 0.01 * k for k in range(5)], abs=1e-9)
    if phase_s is not None:
        assert all(math.isclose(math.remainder(t - phase_s, 0.01), 0.0, abs_tol=1e-9) for t in a.ticks_at)


def test_a_real_agent_ticks_at_its_phase_of_the_run_clock(fleet, spawn):  # noqa: F811 (pytest fixtures)
    """Vehicle 3 of the process tests' scenario (1 virtual -> 2 -> 3) has rank 2: with a 7 ms stagger at 50 Hz it ticks
    14 ms into every 20 ms of the run clock. Its statuses carry the time of the tick that sent them."""
    name, path = fleet
    port = free_udp_port()
    stop = threading.Event()
    px, th = run_fake_px4(port, stop, sysid=3, start=(-0.5, 0.3, 0.0))
    try:
        with zenoh.open(zcfg()) as s:
            w = Watcher(s, name)
            seen: list[float] = []
            p = spawn(agent_cmd(path, 3, "--mavlink", f"udpin:127.0.0.1:{port}", "--set", "comms.tick_stagger_ms=7"))

            def enough(st):
                t = st.get(3, {}).get("t")
                if t is not None and (not seen or t != seen[-1]):
                    seen.append(t)
                return len(seen) >= 5

            w.wait(enough, 15.0)
            p.terminate()
            p.wait(timeout=5)
        # how far past its phase each tick ran (a late tick is late, never early): ms after 14 ms into a period
        late_ms = [1e3 * ((t - 0.014) % 0.02) for t in seen]
        assert statistics.median(late_ms) < 3.0, late_ms
    finally:
        stop.set()
        th.join(timeout=2)


@pytest.mark.parametrize("extra,speed,expect", [
    ({}, 1.0, 1.0),  # formation launch: parents first, 1 ms of wall time apart
    ({}, 4.0, 4.0),  # in run-clock ms: still 1 ms of wall time at --speed 4
    ({"inproc": True}, 1.0, 0.0),  # the lockstep ticks its agents in order: the scenario's value stands
    ({"overrides": ("comms.tick_stagger_ms=0",)}, 1.0, 0.0),  # the user's value wins, 0 (own phases) too
    ({"overrides": ("comms.tick_stagger_ms=2.5",)}, 4.0, 2.5),
])
def test_formation_launch_staggers_the_agents_unless_the_scenario_says(tmp_path, extra, speed, expect):
    from agent.scenario import load_scenario
    from launcher.launch import LaunchOptions, prepare

    src = tmp_path / "two.toml"
    src.write_text(HEAD.format(rate=50, stagger=0.0).replace("[comms]\ntick_stagger_ms = 0.0\n", "")
                   + _vehicles([1, 2]) + "[[edges]]\nfrom = 1\nto = 2\n")
    sc, out = prepare(LaunchOptions(scenario=str(src), out=str(tmp_path / "run"), speed=speed, **extra))
    assert sc.comms.tick_stagger_ms == expect
    assert load_scenario(out / "scenario.toml").comms.tick_stagger_ms == expect  # the run folder says how it ran
