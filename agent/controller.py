"""One vehicle's controller: the consensus law (follower) or eq. 14 (leader), saturation, and eq. 16.

This is the glue between the pure functions of `agent.control` and the agent loop: it holds the only
state (the local integrator) and turns measured states into a `Command`. Same code in the real agent,
in the lockstep in-process mode and in tests. World frame ENU (z up), SI units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

from agent.control import consensus, thrust
from agent.control.vec import ZERO, Vec3, sub
from agent.formation import FormationPlan
from agent.scenario import Scenario


class Command(NamedTuple):
    """What the controller asks of the autopilot for one control period. Immutable; a NamedTuple, not a frozen
    dataclass, as one is built per tick (a frozen dataclass's __init__ costs ~4x as much)."""

    accel: Vec3  # u_i after eq. 17 saturation, world ENU, m/s^2
    accel_raw: Vec3  # u_i before saturation, m/s^2
    q: tuple[float, float, float, float]  # attitude (w, x, y, z), body FLU -> world ENU, from eq. 16
    thrust: float  # normalised collective thrust [0, 1] (PX4 SET_ATTITUDE_TARGET)
    sat_xy: bool  # horizontal limit active
    sat_z: bool  # vertical limit active
    error: Vec3  # e_i (follower: weighted formation error, m/s^2 per unit gain; leader: p - p^d, m)
    integral: Vec3  # local integrator after this step (follower s_i, leader int p~ dt), m s


class VehicleController:
    """Follower (eq. 11 / 12 with the local integrator) or leader (eq. 14) of one scenario vehicle."""

    def __init__(self, scenario: Scenario, vid: int, plan: FormationPlan | None = None):
        v = scenario.vehicle(vid)
        if v.role == "virtual":
            raise ValueError(f"vehicle {vid} is a virtual leader: it has no controller")
        self.vid = vid
        self.role = v.role
        self.plan = plan or FormationPlan(scenario)
        self.weights = {e.parent: e.k for e in scenario.parents(vid)}
        c, lim = scenario.control, scenario.limits
        self.gamma, self.zeta = c.gamma, c.zeta
        self.kp, self.kv, self.ki = scenario.leader.kp, scenario.leader.kv, scenario.leader.ki
        self.anti_windup, self.integral_limit = c.anti_windup, c.integral_limit
        self.hover_thrust = scenario.hover_thrust(vid)
        self.t_max_per_mass = thrust.max_specific_thrust(self.hover_thrust)
        self.a_z_max, self.a_xy_cap = lim.a_z_max, lim.a_xy_max
        self.tilt_max = math.radians(lim.tilt_max_deg)
        self.psi = math.radians(c.yaw_deg)
        self.integral: Vec3 = ZERO

    def reset(self) -> None:
        """Empty the integrator (a new formation phase)."""
        self.integral = ZERO

    def update(self, t: float, p: Vec3, v: Vec3, parents: Mapping[int, tuple[Vec3, Vec3]], dt: float) -> Command:
        """Command for formation time t from own (p, v) and the live parents' {id: (p_j, v_j)}.

        dt > 0 advances the integrator by dt seconds after computing u (dt = 0 before the formation phase).
        Parents not in `self.weights` are ignored; missing ones simply drop out of the sums.
        """
        pd, vd, ad = self.plan.desired(self.vid, t)
        if self.role == "leader":
            err = sub(p, pd)
            u_raw = consensus.leader_accel(ad, err, sub(v, vd), self.integral, self.kp, self.kv, self.ki)
            gain = self.ki
        else:
            terms = []
            for j, (pj, vj) in parents.items():
                k = self.weights.get(j)
                if k is None:
                    continue
                d, dd = self.plan.relative(self.vid, j, t)
                terms.append(consensus.ParentTerm(k, pj, vj, d, dd))
            err, f = consensus.consensus_errors(p, v, terms)
            u_raw = consensus.follower_accel(ad, err, f, self.integral, self.gamma, self.zeta)
            gain = self.zeta
        u, sat_xy, sat_z = thrust.saturate(u_raw, self.t_max_per_mass, self.a_z_max, self.a_xy_cap, self.tilt_max)
        if dt > 0.0 and gain > 0.0:
            # The clamp is configured as the largest integral *action* (m/s^2), so it means the same for any gain.
            self.integral = consensus.integrate(self.integral, err, dt, u_raw=u_raw, sat_xy=sat_xy, sat_z=sat_z,
                                                mode=self.anti_windup, limit=self.integral_limit / gain)
        t_spec, phi, theta = thrust.thrust_attitude_from_accel(u, self.psi)
        return Command(
            accel=u, accel_raw=u_raw, q=thrust.quaternion_from_euler(phi, theta, self.psi),
            thrust=thrust.normalised_thrust(t_spec, self.hover_thrust), sat_xy=sat_xy, sat_z=sat_z,
            error=err, integral=self.integral,
        )
