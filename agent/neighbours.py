"""The neighbour table: the latest valid state of each parent and the policy for old or missing ones.

Policy (issue 4; all times in the run clock):
- fresh: age = now - sample.t <= stale_after (default 3 control periods): used as received.
- stale: stale_after < age <= lost_after: extrapolated with its own velocity, p + v (now - t), v kept.
- lost: age > lost_after, never heard, or its liveliness token was deleted: left out of the control law.
  A token DELETE drops the stored sample, so only a sample received afterwards brings the parent back.
- A lost parent that sends again rejoins at once (its first valid sample makes it fresh).
What the agent does with no live parent (comms.lost_action) is decided in agent.loop; `all_lost` tells it.

State age statistics: receive time minus the sender's t (both run clock), over the last AGE_WINDOW samples,
plus the maximum since start.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.wire import State, StateValidator

AGE_WINDOW = 2048

FRESH, STALE, LOST = "ok", "stale", "lost"


@dataclass
class _Parent:
    id: int
    state: State | None = None
    gone: bool = False  # liveliness DELETE seen and nothing received since


class NeighbourTable:
    def __init__(self, parent_ids, stale_after_s: float, lost_after_s: float,
                 validator: StateValidator | None = None):
        if not 0 < stale_after_s <= lost_after_s:
            raise ValueError("need 0 < stale_after <= lost_after")
        self.stale_after_s = stale_after_s
        self.lost_after_s = lost_after_s
        self.validator = validator if validator is not None else StateValidator()
        self.parents = {pid: _Parent(pid) for pid in parent_ids}
        self._ages_s: list[float] = [0.0] * AGE_WINDOW
        self._n_ages = 0
        self.age_max_s = 0.0
        self.accepted = 0

    @property
    def rejected(self):
        return self.validator.rejected

    def on_sample(self, vid: int, recv_t: float, data: bytes) -> bool:
        """Validate and store a sample from parent `vid` received at run time recv_t. True if accepted."""
        par = self.parents.get(vid)
        if par is None:  # not one of ours (a subscription race): ignore, do not count as rejected
            return False
        st = self.validator.decode(vid, data)
        if st is None:
            return False
        par.state = st
        par.gone = False
        self.accepted += 1
        age = recv_t - st.t
        self._ages_s[self._n_ages % AGE_WINDOW] = age
        self._n_ages += 1
        if age > self.age_max_s:
            self.age_max_s = age
        return True

    def on_liveliness(self, vid: int, alive: bool) -> None:
        par = self.parents.get(vid)
        if par is not None and not alive:
            par.gone = True
            par.state = None

    def status_of(self, vid: int, now: float) -> str:
        par = self.parents[vid]
        if par.gone or par.state is None:
            return LOST
        age = now - par.state.t
        if age > self.lost_after_s:
            return LOST
        return STALE if age > self.stale_after_s else FRESH

    def live(self, now: float) -> dict[int, tuple[tuple[float, float, float], tuple[float, float, float]]]:
        """{parent id: (p, v)} of the fresh and stale parents at `now`; stale ones extrapolated."""
        out = {}
        stale, lost = self.stale_after_s, self.lost_after_s
        for vid, par in self.parents.items():
            st = par.state
            if par.gone or st is None:
                continue
            age = now - st.t
            if age > lost:
                continue
            if age > stale:
                p, v = st.p, st.vel
                out[vid] = ((p[0] + v[0] * age, p[1] + v[1] * age, p[2] + v[2] * age), v)
            else:
                out[vid] = (st.p, st.vel)
        return out

    def counts(self, now: float) -> dict[str, int]:
        c = {FRESH: 0, STALE: 0, LOST: 0}
        for vid in self.parents:
            c[self.status_of(vid, now)] += 1
        return c

    def all_lost(self, now: float) -> bool:
        """True when the vehicle has parents and none is live (a leader / virtual has none: never)."""
        if not self.parents:
            return False
        lost = self.lost_after_s
        for par in self.parents.values():  # status_of's test, inline: asked every tick in formation
            st = par.state
            if not par.gone and st is not None and not now - st.t > lost:
                return False
        return True

    def age_stats_ms(self) -> dict[str, float]:
        n = min(self._n_ages, AGE_WINDOW)
        if n == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        a = sorted(self._ages_s[:n])
        return {"p50": 1e3 * a[n // 2], "p99": 1e3 * a[min(n - 1, int(0.99 * n))], "max": 1e3 * self.age_max_s}
