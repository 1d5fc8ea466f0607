"""Metrics of a run, computed from its log after the loop, from the robot's true pose.

The paper judges tracking by the lateral error X2 (robot B's offset across robot A's
heading). It measured X2 through odometry, the only pose its PC had; the twin knows the
true pose, so the metrics use it, and the controller's own view stays in the log as
`X1_ctrl`, `X2_ctrl`, `X3_ctrl`. The path error is the distance from the robot to the
nearest point of the whole reference curve: the paper's goal is to be on the path, not
next to the virtual robot.

Definitions (all times in s, distances in m):
- `converged_at_s[thr]`: the first time after which the path error stays below `thr`
  until the first disturbance starts, or the end; 0 if it never exceeds it; null if it
  is still above at that point.
- per disturbance: `rho_before_m` and `path_error_before_m` at its start; the peaks
  from its start to the next disturbance's start (or the end); `recovered_after_s`, the
  time from its end until the path error falls below 0.05 m and stays there until the
  next disturbance starts or the run ends (null if never).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from controllers.lyapunov import tracking_error

from .record import RunRecord

CONVERGENCE_THRESHOLDS_M = (0.1, 0.05, 0.02)
RECOVERY_THRESHOLD_M = 0.05
_VERTEX_SPACING_M = 1e-3


def reference_polyline(trajectory, horizon_s: float) -> np.ndarray:
    """The reference curve as vertices at most 1 mm apart, over one lap if the curve is
    periodic, else over the run. Shape (n, 2), metres."""
    span = trajectory.period_s if trajectory.period_s else horizon_s
    span = max(span, 1e-3)
    coarse = np.linspace(0.0, span, 2001)
    s = trajectory.sample(coarse, unwrap=False)
    v_max = float(np.max(s.v)) if np.size(s.v) else 0.0
    n = int(min(2_000_000, max(2001, np.ceil(span * max(v_max, 1e-6) / _VERTEX_SPACING_M * 1.5))))
    t = np.linspace(0.0, span, n)
    x, y = trajectory.position(t)
    return np.column_stack([np.broadcast_to(x, t.shape), np.broadcast_to(y, t.shape)])


def _tree(poly: np.ndarray) -> cKDTree:
    # neither shrinking the nodes to the data nor balancing by median: twice as fast to
    # query here (64 000 points against the hypotrochoid's 11 000 vertices: 0.056 s
    # against 0.117 s), for a tree that is built once per curve
    return cKDTree(poly, compact_nodes=False, balanced_tree=False)


def reference_curve(trajectory, horizon_s: float) -> tuple[np.ndarray, cKDTree]:
    """reference_polyline and its KD-tree, kept on the trajectory (a cache, like its
    unwrap grid): a batch computes the metrics of many robots on one curve."""
    cache = trajectory.__dict__.setdefault("_curve_cache", {})
    key = float(trajectory.period_s or horizon_s)
    if key not in cache:
        poly = reference_polyline(trajectory, horizon_s)
        cache[key] = (poly, _tree(poly))
    return cache[key]


def path_error(points: np.ndarray, poly: np.ndarray, *, tree: cKDTree | None = None, workers: int = 1) -> np.ndarray:
    """Distance (m) from each point (n, 2) to the polyline (m, 2).

    The nearest vertex comes from a KD-tree (scipy's cKDTree: O(log m) a query where a
    brute-force search over a 20 m Lissajous at 1 mm is 20 000 distances a point); the
    two segments at that vertex then give the distance to the curve itself. Pass the
    `tree` of `poly` to reuse it across calls (live logging queries a run in slices).
    """
    if tree is None:
        tree = _tree(poly)
    _, idx = tree.query(points, workers=workers)
    best = np.full(len(points), np.inf)
    for a_off, b_off in ((-1, 0), (0, 1)):
        ia = np.clip(idx + a_off, 0, len(poly) - 1)
        ib = np.clip(idx + b_off, 0, len(poly) - 1)
        a, b = poly[ia], poly[ib]
        ab = b - a
        denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
        u = np.clip(np.einsum("ij,ij->i", points - a, ab) / denom, 0.0, 1.0)
        closest = a + u[:, None] * ab
        best = np.minimum(best, np.hypot(*(points - closest).T))
    return best


def _first_time_staying_below(t: np.ndarray, err: np.ndarray, thr: float) -> float | None:
    if len(t) == 0:
        return None
    above = np.nonzero(err >= thr)[0]
    if len(above) == 0:
        return float(t[0])
    last = above[-1]
    if last == len(t) - 1:
        return None
    return float(t[last + 1])


def _f(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def fill_truth_errors(run: RunRecord, lo: int, hi: int) -> None:
    """Fill rows [lo, hi) of the log's truth columns: theta_ref unwrapped, and X1, X2, X3
    (eq. 3) and rho from the true pose. A pure function of each row, so filling in
    slices (live logging) and all at once (metrics) gives the same numbers."""
    log = run.log
    ref = run.scenario.trajectory.sample(log["t"][lo:hi])
    log["theta_ref"][lo:hi] = ref.theta
    X1, X2, X3 = tracking_error(log["x"][lo:hi], log["y"][lo:hi], log["theta"][lo:hi], ref.x, ref.y, ref.theta)
    log["X1"][lo:hi], log["X2"][lo:hi], log["X3"][lo:hi] = X1, X2, X3
    log["rho"][lo:hi] = np.hypot(X1, X2)


def compute_metrics(run: RunRecord, *, wall_time_s: float) -> dict[str, Any]:
    """Fill the log's truth-derived columns and return the metrics dictionary."""
    sc = run.scenario
    log = run.log
    n = run.rows
    t = log["t"][:n]
    fill_truth_errors(run, 0, n)
    X1, X2 = log["X1"][:n], log["X2"][:n]
    perr = log["path_error"][:n]
    if np.isnan(perr).any():  # not already filled (by a live sink, or a batch in one query)
        poly, tree = reference_curve(sc.trajectory, sc.duration_s)
        perr = path_error(np.column_stack([log["x"][:n], log["y"][:n]]), poly, tree=tree)
        log["path_error"][:n] = perr
    rho = log["rho"][:n]
    lat = np.abs(X2)
    end = t[-1] if n else 0.0
    last20 = t >= end - 20.0 - 1e-9

    dist = sorted(sc.disturbances, key=lambda d: d.start_s)
    first_dist = dist[0].start_s if dist else np.inf
    pre = t < first_dist
    converged = {f"{thr:g}": _first_time_staying_below(t[pre], perr[pre], thr) for thr in CONVERGENCE_THRESHOLDS_M}

    dist_metrics = []
    for i, d in enumerate(dist):
        nxt = dist[i + 1].start_s if i + 1 < len(dist) else np.inf
        window = (t >= d.start_s) & (t < nxt)
        i0 = int(np.searchsorted(t, d.start_s))
        before = min(i0, n - 1)
        after = (t >= d.end_s) & (t < nxt)
        rec_at = _first_time_staying_below(t[after], perr[after], RECOVERY_THRESHOLD_M)
        dist_metrics.append({
            "kind": d.kind,
            "start_s": d.start_s,
            "end_s": d.end_s,
            "rho_before_m": _f(rho[before]) if n else None,
            "peak_rho_m": _f(np.max(rho[window])) if window.any() else None,
            "path_error_before_m": _f(perr[before]) if n else None,
            "peak_path_error_m": _f(np.max(perr[window])) if window.any() else None,
            "recovered_after_s": None if rec_at is None else max(0.0, rec_at - d.end_s),
        })

    v1r, omr = log["v1_raw"][:n], log["omega1_raw"][:n]
    lim = run.limits
    sat = (np.abs(v1r) > lim.v1_max_m_s) | (np.abs(omr) > lim.omega1_max_rad_s) | (log["wheel_scale"][:n] < 1.0)
    wheels = np.concatenate([log["wL_true"][:n], log["wR_true"][:n]])
    V = log["V"][:n]
    return {
        "scenario": sc.name,
        "trajectory": sc.trajectory_kind,
        "duration_s": float(sc.duration_s),
        "pose_source": sc.pose_source,
        "gains": dict(run.gains),
        "firmware": run.firmware_kind,
        "rates": {"physics_timestep_s": run.timestep_s, "firmware_rate_hz": run.firmware_rate_hz,
                  "control_rate_hz": run.control_rate_hz},
        "lateral_error_final_m": _f(lat[-1]),
        "lateral_error_mean_last_20s_m": _f(np.mean(lat[last20])),
        "lateral_error_max_last_20s_m": _f(np.max(lat[last20])),
        "rho_final_m": _f(rho[-1]),
        "path_error_final_m": _f(perr[-1]),
        "path_error_mean_last_20s_m": _f(np.mean(perr[last20])),
        "converged_at_s": converged,
        "disturbances": dist_metrics,
        "max_wheel_speed_rad_s": _f(np.max(np.abs(wheels))),
        "max_abs_v1_m_s": _f(np.max(np.abs(log["v1"][:n]))),
        "max_abs_omega1_rad_s": _f(np.max(np.abs(log["omega1"][:n]))),
        "saturated_fraction": _f(np.mean(sat)),
        "trailing_fraction_after_first_lap": _trailing(t, X1, sc),
        "V_initial": _f(V[0]),
        "V_max": _f(np.max(V)),
        "V_final": _f(V[-1]),
        "odometry_drift_final_m": _f(np.hypot(log["x_odom"][n - 1] - log["x"][n - 1],
                                              log["y_odom"][n - 1] - log["y"][n - 1])),
        "wall_time_s": wall_time_s,
        "real_time_factor": float(sc.duration_s / wall_time_s) if wall_time_s > 0 else None,
    }


def _trailing(t: np.ndarray, X1: np.ndarray, sc) -> float | None:
    """Fraction of time after the first lap with X1 > 0: robot B ahead, A trailing it."""
    lap = sc.trajectory.period_s
    start = lap if lap and lap < t[-1] else 0.5 * t[-1]
    sel = t >= start
    return _f(np.mean(X1[sel] > 0)) if sel.any() else None
