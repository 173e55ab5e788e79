"""Traversability evaluation against ``groundtruth/terrain.npz`` (paper Table III; issue 6 item 7).

Protocol (DESIGN.md): over the ground-truth cells *seen* by at least one frame, threshold T at
0.5 and compare with the binary ``traversable`` label.  T > 0.5 is "traversable"; exactly 0.5 is
not — it is what a certified cell with a zero geometric score gets (T_geo = (1 + S) / 2), and a
tie must not count as a pass.  Metrics: mACC (mean of the per-class accuracies of the
two classes, i.e. balanced accuracy), aAcc (overall accuracy), ROC AUC of T against the label
(rank / Mann–Whitney form, ties counted half) and the MSE of T against the label.
Geometry-only is the same map with α = 1; fusion uses the map's α (or one given).  A seen cell
the map leaves unknown counts as T = 0; ``trav_coverage`` is the share of seen cells the map
knows.  A metric that cannot be computed (no seen cells, one class only for AUC) is ``None``.
Pure functions: no file I/O here.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

from perception.errors import InputError
from perception.groundtruth import TerrainTruth
from perception.traversability import with_alpha
from perception.types import TraversabilityMap

__all__ = [
    "TRAV_METRIC_KEYS",
    "resample_map",
    "seen_cells",
    "binary_metrics",
    "evaluate_traversability_arrays",
    "evaluate_traversability",
]

TRAV_METRIC_KEYS: tuple[str, ...] = (
    "trav_geo_macc", "trav_geo_aacc", "trav_geo_auc", "trav_geo_mse",
    "trav_fusion_macc", "trav_fusion_aacc", "trav_fusion_auc", "trav_fusion_mse",
    "trav_coverage",
)


def resample_map(
    tmap: TraversabilityMap, x0: float, y0: float, res: float, shape: tuple[int, int]
) -> TraversabilityMap:
    """``tmap`` looked up at the cell centres of another grid (x0, y0, res, (rows, cols)).

    Nearest-cell lookup: each target cell takes the layers of the map cell holding its centre;
    target cells outside the map are unknown (T = 0, NaN height/slope/roughness, clearance inf).
    """
    rows, cols = shape
    xc = x0 + (np.arange(cols) + 0.5) * res
    yc = y0 + (np.arange(rows) + 0.5) * res
    ii, jj = tmap.cell_of(np.stack(np.meshgrid(xc, yc), axis=-1))  # (rows, cols) each
    mr, mc = tmap.shape
    inside = (ii >= 0) & (ii < mr) & (jj >= 0) & (jj < mc)
    ii, jj = np.clip(ii, 0, mr - 1), np.clip(jj, 0, mc - 1)
    fill = {"height": np.nan, "slope": np.nan, "roughness": np.nan, "clearance": np.inf}

    def take(a: np.ndarray, name: str) -> np.ndarray:
        return np.where(inside, a[ii, jj], np.asarray(fill.get(name, 0), dtype=a.dtype))

    layers = {name: take(a, name) for name, a in tmap.layers().items()}
    return TraversabilityMap(
        x0=float(x0), y0=float(y0), res=float(res),
        height=layers["height"], slope=layers["slope"], roughness=layers["roughness"],
        clearance=layers["clearance"], T_geo=layers["T_geo"], T_sem=layers["T_sem"], conf=layers["conf"],
        T=layers["T"], class_id=layers["class"], count=layers["count"], known=layers["known"],
    )


def seen_cells(
    truth: TerrainTruth, T_wc: np.ndarray, K: np.ndarray, width: int, height: int, chunk: int = 16
) -> np.ndarray:
    """Ground-truth cells (rows, cols) bool whose centre on the true surface projects into a frame.

    ``T_wc`` (N, 4, 4) camera-to-world (OpenCV camera, world ENU), ``K`` (3, 3) or (N, 3, 3) in
    pixels of ``width`` x ``height`` images.  Occlusion is ignored (top-down survey).
    """
    rows, cols = truth.height.shape
    xc = truth.x0 + (np.arange(cols) + 0.5) * truth.res
    yc = truth.y0 + (np.arange(rows) + 0.5) * truth.res
    X, Y = np.meshgrid(xc, yc)
    pts = np.stack([X.ravel(), Y.ravel(), np.nan_to_num(truth.height.ravel().astype(np.float64))], axis=1)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    Ks = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(T_wc), 3, 3))
    seen = np.zeros(len(pts), dtype=bool)
    for start in range(0, len(T_wc), chunk):  # chunks of frames bound memory; cells are vectorised
        Tc = T_wc[start:start + chunk]
        R_cw = np.transpose(Tc[:, :3, :3], (0, 2, 1))
        p_cam = np.einsum("fij,nj->fni", R_cw, pts) - np.einsum("fij,fj->fi", R_cw, Tc[:, :3, 3])[:, None, :]
        uvw = np.einsum("fij,fnj->fni", Ks[start:start + chunk], p_cam)
        z = uvw[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[..., 0] / z, uvw[..., 1] / z
        ok = (p_cam[..., 2] > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        seen |= ok.any(axis=0)
    return seen.reshape(rows, cols)


def binary_metrics(T: np.ndarray, label: np.ndarray, threshold: float = 0.5) -> dict[str, float | None]:
    """``macc, aacc, auc, mse`` of scores ``T`` (M,) in [0, 1] against boolean ``label`` (M,).

    A cell is predicted traversable when ``T > threshold``.  mACC averages the accuracies of the
    classes present; AUC is None unless both are present.
    """
    T = np.asarray(T, dtype=np.float64).ravel()
    label = np.asarray(label, dtype=bool).ravel()
    if T.shape != label.shape:
        raise InputError(f"scores {T.shape} and labels {label.shape} differ in size")
    if len(T) == 0:
        return {"macc": None, "aacc": None, "auc": None, "mse": None}
    if not np.isfinite(T).all():
        raise InputError(f"traversability scores contain {int((~np.isfinite(T)).sum())} NaN/inf values")
    pred = T > threshold
    correct = pred == label
    per_class = [float(correct[label == c].mean()) for c in (False, True) if (label == c).any()]
    n_pos, n_neg = int(label.sum()), int((~label).sum())
    auc = None
    if n_pos and n_neg:
        ranks = rankdata(T)  # average ranks: ties count half
        auc = float((ranks[label].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))
    return {
        "macc": float(np.mean(per_class)),
        "aacc": float(correct.mean()),
        "auc": auc,
        "mse": float(np.mean((T - label) ** 2)),
    }


def evaluate_traversability_arrays(
    T_geo: np.ndarray, T_fusion: np.ndarray, known: np.ndarray, traversable: np.ndarray, seen: np.ndarray
) -> dict[str, float | None]:
    """The :data:`TRAV_METRIC_KEYS` dict from scores already on the ground-truth grid (rows, cols).

    ``T_geo`` / ``T_fusion`` are the α = 1 and fused T; unknown cells (``known`` False) count as 0.
    """
    shape = np.shape(traversable)
    for name, a in (("T_geo", T_geo), ("T_fusion", T_fusion), ("known", known), ("seen", seen)):
        if np.shape(a) != shape:
            raise InputError(f"{name} has shape {np.shape(a)}, ground truth has {shape}")
    seen = np.asarray(seen, dtype=bool)
    known = np.asarray(known, dtype=bool)
    label = np.asarray(traversable, dtype=bool)[seen]
    out: dict[str, float | None] = {}
    for prefix, T in (("trav_geo", T_geo), ("trav_fusion", T_fusion)):
        scores = np.where(known, np.nan_to_num(np.asarray(T, dtype=np.float64), nan=0.0), 0.0)[seen]
        for key, value in binary_metrics(scores, label).items():
            out[f"{prefix}_{key}"] = value
    out["trav_coverage"] = float(known[seen].mean()) if seen.any() else None
    return out


def evaluate_traversability(
    tmap: TraversabilityMap,
    truth: TerrainTruth,
    seen: np.ndarray | None = None,
    alpha: float | None = None,
) -> dict[str, float | None]:
    """Table III metrics of ``tmap`` against ``truth`` over ``seen`` cells (default: every cell).

    The map is resampled onto the ground-truth grid by cell centres.  Fusion uses ``tmap.T`` or,
    with ``alpha``, T recomputed from the map's layers; geometry-only is α = 1.
    """
    shape = truth.traversable.shape
    if seen is None:
        seen = np.ones(shape, dtype=bool)
    on_gt = resample_map(tmap, truth.x0, truth.y0, truth.res, shape)
    fusion = on_gt.T if alpha is None else with_alpha(on_gt, alpha)
    return evaluate_traversability_arrays(with_alpha(on_gt, 1.0), fusion, on_gt.known, truth.traversable, seen)
