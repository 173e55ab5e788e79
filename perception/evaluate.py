"""``dropzone evaluate``: one flat dict of metrics of a survey output against ground truth.

Every key of :data:`METRIC_KEYS` (DESIGN.md, "dropzone evaluate ...") is always present; a metric
the run cannot compute is ``None`` (JSON ``null``), never omitted, and never NaN.

Metrics come from *groups*: small functions keyed by name in :data:`METRIC_GROUPS`, each taking
the :class:`EvalInputs` (the two folders, with lazily read shared files) and returning the subset
of keys it owns.  A stage adds its metrics by adding one entry here (its function may live in its
own module); a group returning a key outside :data:`METRIC_KEYS` is a programming error.

Trajectory group (this module): ``OUT/poses.csv`` (metric ``T_wc``) against
``groundtruth/poses.csv``, matched by frame index.

* ``ate_sim3_m`` — ATE RMSE after Sim(3) Umeyama alignment; ``ate_metric_m`` — without fitting;
* ``rpe_trans_m`` / ``rpe_rot_deg`` — RMSE of the RPE at :data:`RPE_DELTA_FRAMES` (consecutive
  pairs, Sim(3)-aligned first, as ``evo_rpe --align --correct_scale``);
* ``scale_error`` — ``|s_est / s_true − 1|``.  When ``OUT/poses_unscaled.csv`` (the
  reconstruction before grounding) exists and ``report.json`` holds ``scale.s``, ``s_true`` is
  the Sim(3) scale of those poses onto ground truth; otherwise it follows from the metric poses
  alone as ``|1 / s_fit − 1|`` (identical by Umeyama's scale equivariance; see
  :mod:`perception.trajectory_metrics`).  ``report.json`` ``scale.observable == false`` makes it,
  and ``ate_metric_m``, ``None``: those poses are not metric;
* ``path_length_m`` — ground-truth camera path length over the matched frames.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from perception.errors import InputError
from perception.groundtruth import read_poses_csv
from perception.trajectory_metrics import (
    ate_metric_m,
    ate_sim3_m,
    match_by_index,
    path_length_m,
    rpe,
    scale_error,
    scale_error_from_metric,
)

__all__ = [
    "METRIC_KEYS",
    "RPE_DELTA_FRAMES",
    "MetricValue",
    "EvalInputs",
    "MetricGroup",
    "METRIC_GROUPS",
    "trajectory_metrics",
    "trajectory_group",
    "evaluate",
]

_log = logging.getLogger("dropzone.evaluate")

#: Every key ``dropzone evaluate`` writes, in DESIGN.md order.
METRIC_KEYS: tuple[str, ...] = (
    "ate_sim3_m", "ate_metric_m", "rpe_trans_m", "rpe_rot_deg", "scale_error", "path_length_m",
    "depth_absrel", "depth_delta1", "depth_conf_coverage", "miou", "id_consistency", "keyframe_ratio",
    "entrance_error_m", "trav_geo_macc", "trav_geo_aacc", "trav_geo_auc", "trav_geo_mse", "trav_fusion_macc",
    "trav_fusion_aacc", "trav_fusion_auc", "trav_fusion_mse", "zone_safe", "zone_reachable",
    "zone_entrance_dist_m", "trav_coverage",
)
#: Frame delta of the reported RPE.
RPE_DELTA_FRAMES = 1
#: Fewest matched frames for trajectory metrics (a Sim(3) fit needs 3 non-collinear centres).
MIN_MATCHED_FRAMES = 3

MetricValue = float | int | bool | None


@dataclass(frozen=True)
class EvalInputs:
    """The run's output folder and the bundle's ``groundtruth/`` folder; shared files read once."""

    out_dir: Path
    truth_dir: Path

    @cached_property
    def report(self) -> dict[str, Any] | None:
        """``OUT/report.json`` or ``None`` when the run wrote none."""
        path = self.out_dir / "report.json"
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: unreadable report: {exc}") from exc
        if not isinstance(data, dict):
            raise InputError(f"{path}: report must be a JSON object")
        return data


MetricGroup = Callable[[EvalInputs], Mapping[str, MetricValue]]


def trajectory_metrics(
    idx_est: np.ndarray,
    T_est: np.ndarray,
    idx_gt: np.ndarray,
    T_gt: np.ndarray,
    *,
    metric: bool = True,
    s_est: float | None = None,
    idx_unscaled: np.ndarray | None = None,
    T_unscaled: np.ndarray | None = None,
) -> dict[str, MetricValue]:
    """Trajectory keys from estimated and true ``T_wc`` (N, 4, 4) with their frame indices (N,).

    ``metric`` False (grounding failed) leaves ``ate_metric_m`` and ``scale_error`` ``None``;
    ``s_est`` with the unscaled poses selects the direct scale-error definition.
    """
    out: dict[str, MetricValue] = dict.fromkeys(
        ("ate_sim3_m", "ate_metric_m", "rpe_trans_m", "rpe_rot_deg", "scale_error", "path_length_m")
    )
    common, E, G = match_by_index(idx_est, T_est, idx_gt, T_gt)
    if len(common) < MIN_MATCHED_FRAMES:
        return out
    out["path_length_m"] = path_length_m(G)
    try:
        out["ate_sim3_m"] = ate_sim3_m(E, G)
        if len(common) > RPE_DELTA_FRAMES:
            r = rpe(E, G, RPE_DELTA_FRAMES, align="sim3")
            out["rpe_trans_m"], out["rpe_rot_deg"] = r.trans_m.rmse, r.rot_deg.rmse
    except InputError:  # degenerate (e.g. all centres identical): not computable
        return out
    if metric:
        out["ate_metric_m"] = ate_metric_m(E, G)
        if s_est is not None and T_unscaled is not None and idx_unscaled is not None:
            cu, U, Gu = match_by_index(idx_unscaled, T_unscaled, idx_gt, T_gt)
            if len(cu) >= MIN_MATCHED_FRAMES:
                out["scale_error"] = scale_error(float(s_est), U, Gu)
        else:
            out["scale_error"] = scale_error_from_metric(E, G)
    return out


def trajectory_group(inputs: EvalInputs) -> dict[str, MetricValue]:
    """Trajectory keys from ``OUT/poses.csv`` (and ``poses_unscaled.csv``) vs ``groundtruth/poses.csv``."""
    est_path, gt_path = inputs.out_dir / "poses.csv", inputs.truth_dir / "poses.csv"
    if not est_path.is_file() or not gt_path.is_file():
        return {}
    idx_est, T_est = read_poses_csv(est_path)
    idx_gt, T_gt = read_poses_csv(gt_path)
    scale = (inputs.report or {}).get("scale") or {}
    metric = scale.get("observable", True) is not False
    s_est = scale.get("s")
    unscaled = inputs.out_dir / "poses_unscaled.csv"
    idx_u = T_u = None
    if isinstance(s_est, int | float) and s_est > 0 and unscaled.is_file():
        idx_u, T_u = read_poses_csv(unscaled)
    else:
        s_est = None
    return trajectory_metrics(
        idx_est, T_est, idx_gt, T_gt, metric=metric, s_est=s_est, idx_unscaled=idx_u, T_unscaled=T_u
    )


#: Metric groups run by :func:`evaluate`, in order.  Add a stage's group here.
METRIC_GROUPS: dict[str, MetricGroup] = {
    "trajectory": trajectory_group,
}


def _clean(key: str, value: Any) -> MetricValue:
    if value is None or isinstance(value, bool | np.bool_):
        return None if value is None else bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"metric {key!r}: value {value!r} is not a number, bool or None") from None
    return f if math.isfinite(f) else None


def evaluate(
    out_dir: str | Path, truth_dir: str | Path, groups: Mapping[str, MetricGroup] | None = None
) -> dict[str, MetricValue]:
    """Every :data:`METRIC_KEYS` entry for ``out_dir`` against ``truth_dir`` (``None`` where unknown).

    A group whose files are unusable (an :class:`InputError`: a malformed truth or output file)
    leaves its keys ``None`` with a warning; the other groups still report.  Missing folders raise.
    """
    out_p, truth_p = Path(out_dir), Path(truth_dir)
    if not out_p.is_dir():
        raise InputError(f"{out_p}: output folder not found")
    if not truth_p.is_dir():
        raise InputError(f"{truth_p}: ground-truth folder not found")
    inputs = EvalInputs(out_p, truth_p)
    result: dict[str, MetricValue] = dict.fromkeys(METRIC_KEYS)
    for name, group in (METRIC_GROUPS if groups is None else groups).items():
        try:
            values = group(inputs)
        except InputError as exc:  # truth it cannot use for this group: its keys stay null
            _log.warning("evaluate: %s metrics left null: %s", name, exc)
            continue
        for key, value in values.items():
            if key not in result:
                raise ValueError(f"metric group {name!r} returned unknown key {key!r} (not in METRIC_KEYS)")
            result[key] = _clean(key, value)
    return result
