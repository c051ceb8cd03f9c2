"""Formation metrics of DESIGN.md ("report.json"), as pure functions of recorded tracks and the scenario's plan.

World frame ENU (z up), metres; times in the run clock, seconds; formation time ft = t - start_t.
    formation error e(t) = max over edges j -> i of ||(p_i - p_j) - d_ij(ft)||
    final = mean over the last 5 s of the formation phase; convergence time = the first ft from which
    e stays below 0.1 m until the end of the phase.
Nothing here reads files or clocks; the report, the plots and the recorder's live topics share it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from agent.formation import FormationPlan
from agent.scenario import Scenario

CONVERGED_BELOW_M = 0.1
FINAL_WINDOW_S = 5.0
MAX_GAP_S = 0.5  # no interpolation across a hole in a vehicle's states longer than this


@dataclass(frozen=True)
class Track:
    """One vehicle's accepted states, sorted by the sender's t (run clock, s); p_m world ENU, m."""

    vid: int
    t_s: np.ndarray  # (N,)
    p_m: np.ndarray  # (N, 3)
    phase: tuple[str, ...]  # (N,)
    saturated: np.ndarray | None = None  # (N,) bool, when the states carry a "sat" flag

    def __len__(self) -> int:
        return len(self.t_s)


def make_track(vid: int, states: Iterable[Mapping]) -> Track:
    """From state maps (wire v1); drops malformed ones and duplicates of t, sorts by t."""
    rows = []
    for m in states:
        t, p = m.get("t"), m.get("p")
        if (isinstance(t, int | float) and isinstance(p, list | tuple) and len(p) == 3
                and all(isinstance(x, int | float) for x in p)):
            rows.append((float(t), tuple(float(x) for x in p), str(m.get("phase", "")), m.get("sat")))
    rows.sort(key=lambda r: r[0])
    dedup = [r for k, r in enumerate(rows) if k == 0 or r[0] > rows[k - 1][0]]
    t = np.array([r[0] for r in dedup], dtype=float)
    p = np.array([r[1] for r in dedup], dtype=float).reshape(-1, 3)
    sat = None
    if dedup and all(r[3] is not None for r in dedup):
        sat = np.array([bool(r[3]) for r in dedup])
    return Track(vid, t, p, tuple(r[2] for r in dedup), sat)


def interp_positions(track: Track, t_s: np.ndarray, max_gap_s: float = MAX_GAP_S) -> np.ndarray:
    """Positions at t_s (M, 3), linear between samples; NaN outside the track or inside a longer gap."""
    out = np.full((len(t_s), 3), np.nan)
    if len(track) == 0:
        return out
    if len(track) == 1:
        hit = np.abs(t_s - track.t_s[0]) <= max_gap_s
        out[hit] = track.p_m[0]
        return out
    k = np.clip(np.searchsorted(track.t_s, t_s, side="right") - 1, 0, len(track) - 2)
    t0, t1 = track.t_s[k], track.t_s[k + 1]
    ok = (t_s >= track.t_s[0]) & (t_s <= track.t_s[-1]) & (t1 - t0 <= max_gap_s)
    w = np.clip((t_s - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)[:, None]
    out[ok] = ((1.0 - w) * track.p_m[k] + w * track.p_m[k + 1])[ok]
    return out


def desired_positions(plan: FormationPlan, vid: int, ft_s: np.ndarray) -> np.ndarray:
    """p_i^d(ft) = c(ft) + delta_i(ft), (M, 3). Before the start (ft < 0) the plan at ft = 0."""
    return np.array([plan.desired(vid, max(0.0, float(x)))[0] for x in ft_s], dtype=float).reshape(-1, 3)


def slot_positions(plan: FormationPlan, vid: int, ft_s: np.ndarray) -> np.ndarray:
    return np.array([plan.slot(vid, max(0.0, float(x)))[0] for x in ft_s], dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class FormationErrorSeries:
    t_s: np.ndarray  # run clock, s (M,)
    ft_s: np.ndarray  # formation time, s (M,)
    error_m: np.ndarray  # max over edges, m (M,); NaN where a vehicle of some edge has no state
    edge_error_m: dict[tuple[int, int], np.ndarray]  # (parent j, child i) -> (M,)


def vehicle_positions(sc: Scenario, plan: FormationPlan, tracks: Mapping[int, Track], t_s: np.ndarray,
                      start_t: float) -> dict[int, np.ndarray]:
    """Every vehicle's position on the grid; a virtual leader without recorded states flies its plan exactly."""
    pos = {}
    for v in sc.vehicles:
        tr = tracks.get(v.id)
        if tr is not None and len(tr):
            pos[v.id] = interp_positions(tr, t_s)
        elif v.role == "virtual":
            pos[v.id] = desired_positions(plan, v.id, t_s - start_t)
        else:
            pos[v.id] = np.full((len(t_s), 3), np.nan)
    return pos


def formation_error_series(sc: Scenario, plan: FormationPlan, tracks: Mapping[int, Track], start_t: float,
                           t_s: np.ndarray) -> FormationErrorSeries:
    ft = t_s - start_t
    pos = vehicle_positions(sc, plan, tracks, t_s, start_t)
    slots = {v.id: slot_positions(plan, v.id, ft) for v in sc.vehicles}
    edges = {}
    for e in sc.edges:
        d = slots[e.child] - slots[e.parent]  # d_ij = delta_i - delta_j
        edges[(e.parent, e.child)] = np.linalg.norm(pos[e.child] - pos[e.parent] - d, axis=1)
    if edges:
        stack = np.vstack(list(edges.values()))
        err = np.where(np.isnan(stack).any(axis=0), np.nan, np.max(np.nan_to_num(stack, nan=0.0), axis=0))
    else:
        err = np.full(len(t_s), np.nan)
    return FormationErrorSeries(t_s, ft, err, edges)


def convergence_time(ft_s: np.ndarray, error_m: np.ndarray, below_m: float = CONVERGED_BELOW_M) -> float | None:
    """The first formation time from which the error stays below `below_m` to the end of the series.

    Linear interpolation between the last sample at or above the threshold and the next one gives the
    crossing to better than the grid step. None when the last sample is not below (never converged).
    A missing sample (NaN) counts as not converged."""
    if len(ft_s) == 0:
        return None
    above = ~(error_m < below_m)  # NaN -> above
    if above[-1]:
        return None
    idx = np.flatnonzero(above)
    if len(idx) == 0:
        return float(max(ft_s[0], 0.0))
    k = int(idx[-1])
    e0, e1 = error_m[k], error_m[k + 1]
    if not (math.isfinite(e0) and e0 > e1):
        return float(ft_s[k + 1])
    w = (e0 - below_m) / (e0 - e1)
    return float(ft_s[k] + w * (ft_s[k + 1] - ft_s[k]))


def finite_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if len(x) else None


def finite_rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(math.sqrt(np.mean(x * x))) if len(x) else None


def finite_max(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.max(x)) if len(x) else None


@dataclass(frozen=True)
class VehicleErrors:
    tracking_error_final_m: float | None  # mean ||p_i - p_i^d|| over the final window, m
    altitude_error_final_m: float | None  # mean |z_i - z_i^d| over the final window, m


def vehicle_final_errors(plan: FormationPlan, track: Track, start_t: float, t_from_s: float,
                         t_to_s: float) -> VehicleErrors:
    """Means over the vehicle's own samples with t in [t_from_s, t_to_s] (uniform at the control rate)."""
    sel = (track.t_s >= t_from_s) & (track.t_s <= t_to_s)
    if not sel.any():
        return VehicleErrors(None, None)
    p = track.p_m[sel]
    pd = desired_positions(plan, track.vid, track.t_s[sel] - start_t)
    return VehicleErrors(float(np.mean(np.linalg.norm(p - pd, axis=1))), float(np.mean(np.abs(p[:, 2] - pd[:, 2]))))


# ----------------------------------------------------------------------------- live (recorder, one instant)


def edge_errors_now(sc: Scenario, plan: FormationPlan, positions: Mapping[int, tuple[float, float, float]],
                    ft_s: float) -> list[tuple[int, int, float]]:
    """(parent, child, ||(p_i - p_j) - d_ij(ft)||) for every edge whose two positions are known."""
    out = []
    for e in sc.edges:
        pi, pj = positions.get(e.child), positions.get(e.parent)
        if pi is None or pj is None:
            continue
        d, _ = plan.relative(e.child, e.parent, max(0.0, ft_s))
        out.append((e.parent, e.child, math.dist((pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]), d)))
    return out
