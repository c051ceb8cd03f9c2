"""The scenario's formation as trajectories: p_i^d(t) = c(t) + delta_i(t) for every vehicle (section 4).

Every agent builds the same plan from the same scenario file, so desired relative positions
d_ij = delta_i - delta_j are known locally and only measured states travel over Zenoh.
World frame ENU (x east, y north, z up), metres; t is formation time (0 when the formation phase starts).
"""

from __future__ import annotations

import math

from agent.control import trajectory as tr
from agent.control.vec import Vec3, sub
from agent.scenario import Centre, Scenario


def centre_trajectory(c: Centre):
    """c(t) from the scenario's [formation].centre table."""
    if c.type == "waypoints":
        return tr.Waypoints(c.points)
    if c.type == "shuttle":
        return tr.Shuttle(c.position, c.axis, c.amplitude, c.period, c.cycles)
    return tr.Static(c.position)


class FormationPlan:
    """Centre and slots of one scenario; cheap to query at the control rate."""

    def __init__(self, scenario: Scenario):
        self.centre_traj = centre_trajectory(scenario.formation.centre)
        orbit = scenario.formation.orbit
        followers = sorted(v.id for v in scenario.vehicles if v.role == "follower")
        self.slots = {}
        for v in scenario.vehicles:
            if orbit is not None and v.role == "follower":
                if v.orbit_phase_deg is not None:
                    phase = math.radians(v.orbit_phase_deg)
                else:
                    phase = 2.0 * math.pi * followers.index(v.id) / len(followers)
                self.slots[v.id] = tr.Orbit(orbit.radius, orbit.period, orbit.altitude + v.slot[2], phase,
                                            orbit.duration)
            else:
                self.slots[v.id] = tr.Static(v.slot)

    def centre(self, t: float) -> tr.PVA:
        """c(t), c'(t), c''(t)."""
        return self.centre_traj.at(t)

    def slot(self, vid: int, t: float) -> tr.PVA:
        """delta_i(t) and its derivatives."""
        return self.slots[vid].at(t)

    def desired(self, vid: int, t: float) -> tr.PVA:
        """p_i^d(t) = c(t) + delta_i(t), with velocity and acceleration."""
        return tr.desired(self.centre_traj, self.slots[vid], t)

    def relative(self, i: int, j: int, t: float) -> tuple[Vec3, Vec3]:
        """(d_ij, d'_ij) = (delta_i - delta_j, delta'_i - delta'_j): the desired relative position of i w.r.t. j."""
        pi, vi, _ = self.slots[i].at(t)
        pj, vj, _ = self.slots[j].at(t)
        return sub(pi, pj), sub(vi, vj)
