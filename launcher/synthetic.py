"""Synthetic run directories with known answers: the report's and the plots' tests, and demos without a fleet.

Scenario: a static virtual leader 1 at the origin, followers 2 and 3 in slots 1 m above it, edges 1 -> 2
and 2 -> 3. In formation time ft (0 at the start command):
    vehicle 2: p_2 = p_2^d + a exp(-ft / tau) x_hat      (a converging exponential)
    vehicle 3: p_3 = p_3^d + b z_hat                      (a constant offset, straight up)
so edge 1 -> 2 has error a e^(-ft/tau), edge 2 -> 3 has sqrt(b^2 + a^2 e^(-2 ft/tau)) (the larger one),
and the formation error falls below c = 0.1 m at ft* = tau ln(a / sqrt(c^2 - b^2)) when b < c.
Before the start the followers climb linearly from the ground to their slot's altitude (take-off), after
the formation phase they descend (landing); statuses every 0.5 s carry known counters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from agent.formation import FormationPlan
from agent.scenario import parse_scenario
from launcher.logfile import CMD_TOPIC, LogWriter, state_topic, status_topic

SCENARIO_TOML = """
name = "synthetic-{name}"
fleet = "syn"
duration = {duration_s}
takeoff_altitude = 1.0
[control]
k = 1.0
gamma = 1.5
zeta = {zeta}
rate_hz = {rate_hz}
[formation]
centre = {{ type = "static", position = [0.0, 0.0, 0.0] }}
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
role = "follower"
slot = [1.0, 0.0, 1.0]
start = [1.0, 0.0, 0.0]
[[vehicles]]
id = 3
role = "follower"
slot = [0.0, 1.0, 1.0]
start = [0.0, 1.0, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
"""


@dataclass(frozen=True)
class SyntheticRun:
    """The parameters of a synthetic run (lengths m, times s)."""

    a_m: float = 2.0  # vehicle 2's initial x offset
    tau_s: float = 2.0  # its decay time
    b_m: float = 0.04  # vehicle 3's constant z offset
    duration_s: float = 20.0  # formation phase
    rate_hz: float = 50.0
    start_t_s: float = 1000.0  # run clock of the start command's start_t
    takeoff_s: float = 3.0  # take-off before the start
    landing_s: float = 3.0  # landing after the formation phase
    zeta: float = 0.15
    sat_until_ft_s: float = 4.0  # vehicle 2 counts a saturated tick every tick while ft < this
    failsafe_vehicle: int | None = 3  # this vehicle reports failsafe "offboard_loss" after the formation phase
    rejected_per_vehicle: int = 2
    name: str = "a"
    publish_leader: bool = False  # the virtual leader's own states (else the report uses its plan)

    def scenario_text(self) -> str:
        return SCENARIO_TOML.format(name=self.name, duration_s=self.duration_s, zeta=self.zeta,
                                    rate_hz=self.rate_hz)

    def formation_error(self, ft_s: float) -> float:
        e = self.a_m * math.exp(-ft_s / self.tau_s)
        return max(e, math.hypot(self.b_m, e))

    def convergence_time(self, below_m: float = 0.1) -> float:
        return self.tau_s * math.log(self.a_m / math.sqrt(below_m ** 2 - self.b_m ** 2))


def write_synthetic_run(run_dir: str | Path, spec: SyntheticRun = SyntheticRun()) -> Path:
    """Write DIR/scenario.toml and DIR/log.mcap (complete file); returns DIR."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    text = spec.scenario_text()
    (d / "scenario.toml").write_text(text, encoding="utf-8")
    plan = FormationPlan(parse_scenario(text))
    w = LogWriter(d / "log.mcap", metadata={"fleet": "syn", "source": "launcher.synthetic"})
    t0 = spec.start_t_s - spec.takeoff_s
    t_end = spec.start_t_s + spec.duration_s + spec.landing_s
    dt = 1.0 / spec.rate_hz
    w.write(CMD_TOPIC, {"ver": 1, "cmd": "takeoff", "cid": "c1", "t": t0}, t0)
    w.write(CMD_TOPIC, {"ver": 1, "cmd": "start", "cid": "c2", "t": spec.start_t_s - 1.0,
                        "start_t": spec.start_t_s}, spec.start_t_s - 1.0)
    land_t = spec.start_t_s + spec.duration_s
    landed = False
    n = int(round((t_end - t0) / dt))
    ticks = {2: 0, 3: 0}
    sat = {2: 0, 3: 0}
    for k in range(n + 1):
        t = t0 + k * dt
        ft = t - spec.start_t_s
        if not landed and t >= land_t:
            w.write(CMD_TOPIC, {"ver": 1, "cmd": "land", "cid": "c3", "t": land_t}, land_t)
            landed = True
        for vid in (2, 3):
            pd = plan.desired(vid, max(0.0, ft))[0]
            if ft < 0:  # take-off: straight up from z = 0 to the slot's altitude
                p = [pd[0], pd[1], pd[2] * (t - t0) / spec.takeoff_s]
            elif ft > spec.duration_s:  # landing: straight down
                p = [pd[0], pd[1], pd[2] * max(0.0, 1.0 - (ft - spec.duration_s) / spec.landing_s)]
            else:
                p = list(pd)
            if vid == 2:
                p[0] += spec.a_m * math.exp(-max(0.0, ft) / spec.tau_s)
            elif ft >= 0:
                p[2] += spec.b_m
            phase = "takeoff" if ft < 0 else ("formation" if ft <= spec.duration_s else "landing")
            w.write(state_topic(vid), {"ver": 1, "id": vid, "seq": k, "t": t, "p": p, "vel": [0.0, 0.0, 0.0],
                                       "phase": phase}, t + 0.001, t)
            ticks[vid] += 1
            if vid == 2 and 0 <= ft < spec.sat_until_ft_s:
                sat[vid] += 1
        if spec.publish_leader:
            w.write(state_topic(1), {"ver": 1, "id": 1, "seq": k, "t": t, "p": list(plan.desired(1, max(0, ft))[0]),
                                     "vel": [0.0, 0.0, 0.0], "phase": "formation"}, t + 0.001, t)
        if k % int(round(0.5 * spec.rate_hz)) == 0:
            for vid in (2, 3):
                fs = "offboard_loss" if vid == spec.failsafe_vehicle and ft > spec.duration_s + 1.0 else None
                st = {"ver": 1, "id": vid, "t": t, "role": "follower", "phase": "formation", "armed": True,
                      "failsafe": fs, "start_t": spec.start_t_s,
                      "loop": {"rate_hz": spec.rate_hz, "jitter_ms_p99": 0.5 * vid, "deadline_misses": vid,
                               "ticks": ticks[vid]},
                      "comms": {"rejected": {"seq": spec.rejected_per_vehicle}, "parents": {"ok": 1},
                                "state_age_ms": {"p50": 0.4 + 0.1 * vid, "p99": 2.0 + vid, "max": 9.0 + vid}},
                      "saturated_ticks": sat[vid], "refused_setpoints": 0}
                w.write(status_topic(vid), st, t + 0.001, t)
    w.close()
    return d
