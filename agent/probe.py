"""Latency probe for the scale benchmark (bench/scale.py): off unless FORMATION_PROBE is set in the environment.

When on, the agent counts, in 0.1 ms bins (run clock):
- "age": every accepted parent state sample, receive time minus the sender's t (the state age);
- "e2e": for every setpoint sent in the formation phase and every parent with a sample in the table, the time
  the setpoint left this agent minus that parent's sample t (a parent's sample leaving the parent -> the
  child's setpoint that used it leaving the child).
The cumulative histograms ride in the status as "probe": {"age": {bin: n}, "e2e": {bin: n}}, so a reader
takes the difference of two statuses for any window. Cost when on: one dict update per sample / parent.
"""

from __future__ import annotations

import os

BIN_S = 1e-4


class LatencyProbe:
    __slots__ = ("age", "e2e")

    def __init__(self) -> None:
        self.age: dict[int, int] = {}
        self.e2e: dict[int, int] = {}

    @staticmethod
    def from_env() -> LatencyProbe | None:
        return LatencyProbe() if os.environ.get("FORMATION_PROBE") else None

    def on_age(self, age_s: float) -> None:
        b = int(age_s / BIN_S) if age_s > 0.0 else 0
        self.age[b] = self.age.get(b, 0) + 1

    def on_setpoint(self, sent_t: float, parents) -> None:
        h = self.e2e
        for par in parents.values():
            st = par.state
            if st is not None and not par.gone:
                d = sent_t - st.t
                b = int(d / BIN_S) if d > 0.0 else 0
                h[b] = h.get(b, 0) + 1

    def as_dict(self) -> dict:
        return {"age": dict(self.age), "e2e": dict(self.e2e)}
