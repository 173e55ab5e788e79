"""Planner trajectory → a short list of :class:`perception.types.Waypoint` for the mission layer.

The exact ZOH path (world ENU, m) is sampled densely and decimated with Ramer–Douglas–Peucker, so
every sample of the optimised path lies within ``tolerance_m`` of the piecewise-linear waypoint
path.  Each waypoint's speed is the mean speed of the optimised path over the leg leading to it.
A time-plus-effort trajectory arrives early and holds at the hover point for the rest of its
horizon; that hold (the samples after which the path stays within ``tolerance_m`` of its end) is
cut before decimation, so the last leg keeps the speed of the approach, not of the wait.
"""

from __future__ import annotations

import numpy as np

from perception.errors import InputError
from perception.types import Trajectory, Waypoint
from planner.dynamics import sample_zoh

__all__ = ["rdp_indices", "point_segment_distance", "settle_index", "trajectory_waypoints"]


def settle_index(pos: np.ndarray, tolerance_m: float) -> int:
    """First index of ``pos`` (M, D) from which every sample stays within ``tolerance_m`` of the last."""
    far = np.linalg.norm(np.asarray(pos, dtype=np.float64) - pos[-1], axis=1) > tolerance_m
    return int(np.flatnonzero(far)[-1] + 1) if far.any() else 0


def point_segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (M,) of points ``pts`` (M, D) to the segment ``a``–``b`` (D,)."""
    ab = b - a
    L2 = float(ab @ ab)
    s = np.zeros(len(pts)) if L2 == 0.0 else np.clip((pts - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(pts - (a + s[:, None] * ab), axis=1)


def rdp_indices(pts: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices kept by Ramer–Douglas–Peucker on a polyline ``pts`` (M, D); always keeps both ends."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) <= 2:
        return np.arange(len(pts))
    keep = np.zeros(len(pts), bool)
    keep[[0, -1]] = True
    stack = [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        d = point_segment_distance(pts[i + 1:j], pts[i], pts[j])
        m = int(np.argmax(d))
        if d[m] > tolerance:
            k = i + 1 + m
            keep[k] = True
            stack.extend(((i, k), (k, j)))
    return np.flatnonzero(keep)


def trajectory_waypoints(traj: Trajectory, tolerance_m: float, hold_s: float = 0.0, substeps: int = 10,
                         descend_to_m: np.ndarray | None = None, descent_speed_m_s: float = 1.0,
                         min_speed_m_s: float = 0.2) -> tuple[Waypoint, ...]:
    """Waypoints along ``traj`` (start excluded: the vehicle is there), ending at its last point.

    The last waypoint holds ``hold_s`` seconds (the hover point).  With ``descend_to_m`` (3,),
    a vertical final-descent waypoint there is appended, flown at ``descent_speed_m_s``.
    """
    if not tolerance_m > 0:
        raise InputError(f"waypoint tolerance must be positive, got {tolerance_m}")
    if len(traj.t) < 2:
        raise InputError(f"trajectory needs at least 2 samples, got {len(traj.t)}")
    t, p, _ = sample_zoh(traj.t, traj.pos, traj.vel, traj.acc, substeps)
    k = max(1, settle_index(p, tolerance_m))
    if k < len(t) - 1:  # cut the hold: the last leg ends where the path settles, not at the horizon
        t, p = np.r_[t[:k], t[k]], np.vstack([p[:k], p[-1:]])
    idx = rdp_indices(p, tolerance_m)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    out = []
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        speed = (arc[b] - arc[a]) / max(t[b] - t[a], 1e-9)
        out.append(Waypoint(pos_enu_m=p[b].copy(), speed_m_s=float(max(speed, min_speed_m_s))))
    out[-1] = Waypoint(pos_enu_m=out[-1].pos_enu_m, speed_m_s=out[-1].speed_m_s, hold_s=float(hold_s))
    if descend_to_m is not None:
        d = np.asarray(descend_to_m, dtype=np.float64).reshape(3)
        if np.linalg.norm(d[:2] - p[-1, :2]) > tolerance_m or d[2] > p[-1, 2]:
            raise InputError(f"final descent target {d} is not below the hover point {p[-1]}")
        out.append(Waypoint(pos_enu_m=d.copy(), speed_m_s=float(descent_speed_m_s)))
    return tuple(out)
