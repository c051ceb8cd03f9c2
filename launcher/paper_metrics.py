"""Figures the paper's discussion is about that report.json does not carry (used by bench/paper.py and tests).

World frame ENU, metres; times in formation time (s after start).
"""

from __future__ import annotations

import numpy as np

from launcher import metrics as mx
from launcher.rundata import RunData

GRID_S = 0.02


def tracking_errors(run: RunData, vid: int, t0_s: float = 0.0, t1_s: float | None = None) -> tuple[np.ndarray,
                                                                                                     np.ndarray]:
    """(formation time, ||p_i - p_i^d||) on a regular grid over [t0, t1] of the formation phase."""
    t1_s = run.scenario.duration if t1_s is None else t1_s
    ft = np.arange(t0_s, t1_s, GRID_S)
    p = mx.interp_positions(run.tracks[vid], run.start_t + ft)
    pd = mx.desired_positions(run.plan, vid, ft)
    return ft, np.linalg.norm(p - pd, axis=1)


def settle_time(run: RunData, vid: int, until_s: float, below_m: float = 0.1) -> float | None:
    """First formation time from which vehicle vid's tracking error stays below `below_m` until `until_s`
    (e.g. exp1's static phase, before the virtual leader moves at 20 s)."""
    ft, err = tracking_errors(run, vid, 0.0, until_s)
    return mx.convergence_time(ft, err, below_m)


def mean_height_above_slot(run: RunData, vid: int, last_s: float = 5.0) -> float:
    """Mean of z_i - z_i^d over the last `last_s` s of the formation phase (signed: > 0 = too high)."""
    d = run.scenario.duration
    ft = np.arange(d - last_s, d, GRID_S)
    p = mx.interp_positions(run.tracks[vid], run.start_t + ft)
    pd = mx.desired_positions(run.plan, vid, ft)
    return float(np.nanmean(p[:, 2] - pd[:, 2]))


def mean_horizontal_tracking_error(run: RunData, vid: int, t0_s: float, t1_s: float) -> float:
    """Mean of ||(p_i - p_i^d)_xy|| over [t0, t1] formation time, m."""
    ft = np.arange(t0_s, t1_s, GRID_S)
    p = mx.interp_positions(run.tracks[vid], run.start_t + ft)
    pd = mx.desired_positions(run.plan, vid, ft)
    return float(np.nanmean(np.linalg.norm((p - pd)[:, :2], axis=1)))


def horizontal_gap(a: RunData, b: RunData, vid: int, t0_s: float, t1_s: float) -> float:
    """Mean horizontal distance between the same vehicle's paths in two runs over [t0, t1] formation time."""
    ft = np.arange(t0_s, t1_s, GRID_S)
    pa = mx.interp_positions(a.tracks[vid], a.start_t + ft)
    pb = mx.interp_positions(b.tracks[vid], b.start_t + ft)
    return float(np.nanmean(np.linalg.norm(pa[:, :2] - pb[:, :2], axis=1)))
