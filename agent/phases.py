"""Flight phases of one agent and what each operator command does in each (issue 4, README).

    IDLE --takeoff--> TAKEOFF --(in the air, AUTO.LOITER)--> READY --start, t >= start_t, OFFBOARD--> FORMATION
      any airborne phase --land--> LANDING --(on the ground or disarmed)--> LANDED (= IDLE for a new takeoff)
      TAKEOFF / READY / FORMATION --hold--> READY in AUTO.LOITER (PX4 Hold); the pending start is dropped,
      a later `start` begins a new formation run (formation time from 0 at its start_t, integrator empty).

- `start` on the ground (IDLE / LANDED) takes off first, then joins: a late agent reaches the fleet's
  formation at formation time now - start_t (the clock is shared, so it joins in step).
- In READY with a start pending the agent pre-streams hold setpoints (velocity damping) for PRESTREAM_S,
  then asks OFFBOARD (PX4 refuses OFFBOARD without a recent stream) and retries until it is in.
- In FORMATION a follower with no live parent applies comms.lost_action ("hold": AUTO.LOITER, "land":
  AUTO.LAND) and reports it as `degraded`; while airborne it keeps streaming hold setpoints and, when a
  parent is back, switches to OFFBOARD again and rejoins (integrator kept frozen meanwhile).
- If the autopilot leaves OFFBOARD on its own (RC takeover, PX4 failsafe) the agent does not fight it:
  it goes to READY and reports `failsafe = "mode:<mode>"`.
- A setpoint the link refuses (non-finite, out of range) is never sent: the agent switches to AUTO.LOITER,
  goes to READY and reports `failsafe = "bad_setpoint"`.
- The formation phase does not end by itself at `duration`: the trajectories hold their final values and
  the operator (or launcher) sends `land`.
- A virtual leader has no vehicle: takeoff -> READY at once, land -> LANDED at once; it publishes c(t)
  in FORMATION, c(0) before, and after a `goto` its own minimum-jerk move (until the next start).
"""

from __future__ import annotations

from enum import StrEnum

PRESTREAM_S = 0.5  # run-clock seconds of setpoints before asking OFFBOARD
OFFBOARD_RETRY_S = 0.5
TAKEOFF_TIMEOUT_S = 30.0


class Phase(StrEnum):
    IDLE = "IDLE"
    TAKEOFF = "TAKEOFF"
    READY = "READY"
    FORMATION = "FORMATION"
    LANDING = "LANDING"
    LANDED = "LANDED"


GROUND = (Phase.IDLE, Phase.LANDED)
AIRBORNE = (Phase.TAKEOFF, Phase.READY, Phase.FORMATION)
