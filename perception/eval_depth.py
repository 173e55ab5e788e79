"""Depth accuracy of a metric reconstruction against ground-truth depth maps.

Definitions (Eigen et al. 2014, the usual monocular/MVS depth metrics), over the pixels where
the prediction has confidence ≥ ``conf_threshold`` and both depths are positive and finite:

* ``depth_absrel``  = mean |d_pred − d_gt| / d_gt
* ``depth_delta1``  = share of those pixels with max(d_pred/d_gt, d_gt/d_pred) < 1.25
* ``depth_conf_coverage`` = those pixels / pixels with valid ground truth

Stacks are (N, H, W) in metres, z along the optical axis (the predicted depth must already be
metric: the pipeline scales it).  A prediction held below the truth's resolution (backends keep
depth at the resolution they compute it at) is compared at the truth's pixels, nearest-neighbour
upsampled.  A metric that cannot be computed (no confident pixel) is None.  Pure numpy; no I/O.
"""

from __future__ import annotations

import numpy as np

from perception.errors import InputError
from perception.resample import resize_nearest

__all__ = ["depth_metrics", "CONF_THRESHOLD"]

CONF_THRESHOLD = 0.5


def depth_metrics(depth_pred: np.ndarray, depth_conf: np.ndarray, depth_gt: np.ndarray,
                  conf_threshold: float = CONF_THRESHOLD) -> dict[str, float | None]:
    """``depth_absrel``, ``depth_delta1``, ``depth_conf_coverage`` of (N, H, W) stacks."""
    pred = np.asarray(depth_pred, dtype=np.float64)
    conf = np.asarray(depth_conf, dtype=np.float64)
    gt = np.asarray(depth_gt, dtype=np.float64)
    if pred.ndim == 2:
        pred, conf, gt = pred[None], conf[None], gt[None]
    if pred.ndim == 3 and gt.ndim == 3 and pred.shape == conf.shape and len(pred) == len(gt) \
            and pred.shape[1:] != gt.shape[1:]:
        pred, conf = (resize_nearest(a, *gt.shape[1:]) for a in (pred, conf))
    if pred.ndim != 3 or pred.shape != conf.shape or pred.shape != gt.shape:
        raise InputError(f"depth metrics need (N, H, W) stacks of one shape, got pred {np.shape(depth_pred)}, "
                         f"conf {np.shape(depth_conf)}, gt {np.shape(depth_gt)}")
    if not (0.0 <= conf_threshold <= 1.0):
        raise InputError(f"confidence threshold must be in [0, 1], got {conf_threshold}")
    gt_ok = np.isfinite(gt) & (gt > 0)
    n_gt = int(gt_ok.sum())
    sel = gt_ok & np.isfinite(pred) & (pred > 0) & np.isfinite(conf) & (conf >= conf_threshold)
    n = int(sel.sum())
    out: dict[str, float | None] = {"depth_absrel": None, "depth_delta1": None,
                                    "depth_conf_coverage": (n / n_gt) if n_gt else None}
    if n == 0:
        return out
    p, g = pred[sel], gt[sel]
    out["depth_absrel"] = float(np.mean(np.abs(p - g) / g))
    out["depth_delta1"] = float(np.mean(np.maximum(p / g, g / p) < 1.25))
    return out
