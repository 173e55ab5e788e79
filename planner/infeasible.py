"""`PlanInfeasible` that names the violated limit, and the cheap necessary-condition checks."""

from __future__ import annotations

import numpy as np

from perception.errors import PlanInfeasible
from planner.terrain import TerrainModel
from planner.trajectory_problem import Limits

__all__ = ["LIMIT_NAMES", "LimitInfeasible", "precheck_target"]

#: Names used in :attr:`LimitInfeasible.limit`.
LIMIT_NAMES = ("geofence", "horizontal_speed", "ascent_speed", "descent_speed", "altitude_floor",
               "thrust_tilt", "solver")


class LimitInfeasible(PlanInfeasible):
    """No trajectory exists; ``limit`` is one of :data:`LIMIT_NAMES`, ``detail`` the numbers."""

    def __init__(self, limit: str, detail: str) -> None:
        self.limit = limit
        self.detail = detail
        super().__init__(f"plan infeasible ({limit}): {detail}")

    def __reduce__(self) -> tuple:
        # Rebuild from (limit, detail), not from the formatted message: the error crosses the
        # daemon's worker-process boundary by pickle.
        return (type(self), (self.limit, self.detail))


def precheck_target(pos_m: np.ndarray, vel_m_s: np.ndarray, hover_m: np.ndarray, horizon_s: float,
                    limits: Limits, terrain: TerrainModel, clearance_m: float) -> LimitInfeasible | None:
    """Necessary conditions for reaching ``hover_m`` (3,) from (``pos_m``, ``vel_m_s``) in ``horizon_s``.

    Returns the first violated limit as an exception object (not raised), or None.  All ENU metres.
    """
    r_hover = float(np.hypot(*hover_m[:2]))
    if r_hover > limits.geofence_radius_m:
        return LimitInfeasible("geofence", f"zone at ({hover_m[0]:.1f}, {hover_m[1]:.1f}) m is {r_hover:.1f} m "
                               f"from the origin, geofence radius {limits.geofence_radius_m:.1f} m")
    r_start = float(np.hypot(*pos_m[:2]))
    if r_start > limits.geofence_radius_m:
        return LimitInfeasible("geofence", f"vehicle is {r_start:.1f} m from the origin, geofence radius "
                               f"{limits.geofence_radius_m:.1f} m")
    # A current speed above the limit is no refusal: the problem lets it brake back under it.
    d_h = float(np.hypot(*(hover_m[:2] - pos_m[:2])))
    need = d_h / horizon_s
    if need > limits.max_speed_h_m_s:
        return LimitInfeasible("horizontal_speed", f"zone is {d_h:.1f} m away: needs {need:.2f} m/s average over "
                               f"{horizon_s:.1f} s, limit {limits.max_speed_h_m_s} m/s")
    dz = float(hover_m[2] - pos_m[2])
    if dz / horizon_s > limits.max_ascent_m_s:
        return LimitInfeasible("ascent_speed", f"climb of {dz:.1f} m in {horizon_s:.1f} s exceeds "
                               f"{limits.max_ascent_m_s} m/s")
    if -dz / horizon_s > limits.max_descent_m_s:
        return LimitInfeasible("descent_speed", f"descent of {-dz:.1f} m in {horizon_s:.1f} s exceeds "
                               f"{limits.max_descent_m_s} m/s")
    ground = float(terrain.height_at(hover_m[:2]))
    if hover_m[2] < ground + clearance_m - 1e-9:
        return LimitInfeasible("altitude_floor", f"hover point z={hover_m[2]:.2f} m is below terrain "
                               f"{ground:.2f} m + clearance {clearance_m} m")
    return None
