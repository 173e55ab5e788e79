"""The hidden-space entrance from evidence: appearance and geometry together.

Segmentation's opening (class 10) points are clustered (as :func:`~.targets.entrance_target` does);
each cluster is then judged on the metric cloud around it:

* **appearance**: the cluster's mean opening probability (dark void, grate) from segmentation;
* **geometry**: a recess (the cluster lies below the median of a ring around it, as a shaft or a
  pipe mouth does) or relief beside it (a slope or wall rises within the ring: a culvert in an
  embankment, a vent in a wall);
* **vetoes**: an opening well above the local ground (a roof top, a vehicle's roof), or one with
  vehicle points close around it, is no entrance (vehicle points never count as relief).

Confidence = appearance x (0.5 + 0.5 x geometric score); a cluster is credible when it has
geometric evidence, passes the vetoes and reaches ``min_confidence``.  With none credible the
caller refuses ("no target") unless the user gave one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from perception.errors import InputError
from perception.segmentation.targets import OPENING, Target, representative_point
from perception.types import SemanticCloud

__all__ = ["OpeningParams", "OpeningEvidence", "judge_openings", "best_opening", "evidence_report"]

_VEHICLE = 9


@dataclass(frozen=True)
class OpeningParams:
    """Thresholds (metres unless named): ``ring_m`` inner/outer radius of the neighbourhood,
    ``ground_radius_m`` where the local ground (10th height percentile) is taken."""

    link_m: float = 0.5
    min_points: int = 3
    ring_m: tuple[float, float] = (0.75, 4.0)
    ground_radius_m: float = 10.0
    min_recess_m: float = 0.15
    min_relief_m: float = 0.5
    max_above_ground_m: float = 1.2
    vehicle_radius_m: float = 2.0
    max_vehicle_share: float = 0.2
    min_confidence: float = 0.3

    def __post_init__(self) -> None:
        if not (0 < self.ring_m[0] < self.ring_m[1] <= self.ground_radius_m):
            raise InputError(f"opening params: need 0 < ring_m[0] < ring_m[1] <= ground_radius_m, got "
                             f"{self.ring_m}, {self.ground_radius_m}")
        if self.link_m <= 0 or self.min_points < 1 or not 0 <= self.min_confidence <= 1:
            raise InputError(f"opening params: invalid {self}")


@dataclass(frozen=True)
class OpeningEvidence:
    """One candidate and the evidence on it; ``verdict`` is ``credible`` or why it was rejected."""

    target: Target
    appearance: float
    recess_m: float
    relief_m: float
    above_ground_m: float
    vehicle_share: float
    confidence: float
    verdict: str

    @property
    def credible(self) -> bool:
        return self.verdict == "credible"


def _clusters(cloud: SemanticCloud, p: OpeningParams) -> list[np.ndarray]:
    sel = np.flatnonzero(cloud.class_id == OPENING)
    if len(sel) < p.min_points:
        return []
    pairs = cKDTree(cloud.xyz[sel]).query_pairs(p.link_m, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(sel), len(sel)))
    _, comp = connected_components(g, directed=False)
    return [sel[comp == k] for k in np.flatnonzero(np.bincount(comp) >= p.min_points)]


def _judge(cloud: SemanticCloud, members: np.ndarray, tree: cKDTree, max_points: int, p: OpeningParams
           ) -> OpeningEvidence:
    xyz = cloud.xyz[members]
    rep, method = representative_point(xyz, max_points)
    if cloud.class_prob is not None:
        scores = cloud.class_prob[members].mean(axis=0)
        appearance = float(scores[OPENING])
    else:
        scores, appearance = None, float(cloud.confidence[members].mean())
    vals, cnt = np.unique(cloud.instance_id[members], return_counts=True)
    target = Target(OPENING, int(vals[np.argmax(cnt)]), rep, appearance, method, len(members), scores)
    z_open = float(np.median(xyz[:, 2]))
    near = np.asarray(tree.query_ball_point(rep[:2], p.ground_radius_m), dtype=np.int64)
    near = near[cloud.class_id[near] != OPENING]
    d = np.linalg.norm(cloud.xyz[near, :2] - rep[:2], axis=1)
    close = near[(d >= p.ring_m[0]) & (d <= p.vehicle_radius_m)]
    vehicle = float(np.mean(cloud.class_id[close] == _VEHICLE)) if len(close) else 0.0
    ring = near[(d >= p.ring_m[0]) & (d <= p.ring_m[1]) & (cloud.class_id[near] != _VEHICLE)]
    if len(ring) < 10:
        return OpeningEvidence(target, appearance, 0.0, 0.0, 0.0, 0.0, 0.0, "too few points around it to judge")
    zr = cloud.xyz[ring, 2]
    recess = float(np.median(zr) - z_open)
    relief = float(np.percentile(zr, 90) - np.percentile(zr, 10))
    above = float(z_open - np.percentile(cloud.xyz[near, 2], 10))
    geo = float(np.clip(max(recess / 0.5, (relief - 0.3) / 1.0), 0.0, 1.0))
    conf = appearance * (0.5 + 0.5 * geo)
    if vehicle > p.max_vehicle_share:
        verdict = f"on a vehicle ({vehicle:.0%} of its surroundings are vehicle)"
    elif above > p.max_above_ground_m:
        verdict = f"{above:.1f} m above the local ground (a roof or vehicle top)"
    elif recess < p.min_recess_m and relief < p.min_relief_m:
        verdict = f"no recess ({recess:.2f} m) and no slope or wall beside it ({relief:.2f} m relief)"
    elif conf < p.min_confidence:
        verdict = f"confidence {conf:.2f} below {p.min_confidence:.2f}"
    else:
        verdict = "credible"
    return OpeningEvidence(target, appearance, recess, relief, above, vehicle, float(conf), verdict)


def judge_openings(cloud: SemanticCloud, max_points: int, params: OpeningParams | None = None
                   ) -> list[OpeningEvidence]:
    """Every opening cluster with its evidence, credible ones first, then by descending confidence."""
    p = params or OpeningParams()
    clusters = _clusters(cloud, p)
    if not clusters:
        return []
    tree = cKDTree(cloud.xyz[:, :2])
    out = [_judge(cloud, m, tree, max_points, p) for m in clusters]
    return sorted(out, key=lambda e: (not e.credible, -e.confidence))


def best_opening(cloud: SemanticCloud, max_points: int, params: OpeningParams | None = None
                 ) -> tuple[OpeningEvidence | None, list[OpeningEvidence]]:
    """The most confident credible opening (None when there is none) and every candidate judged."""
    judged = judge_openings(cloud, max_points, params)
    return (judged[0] if judged and judged[0].credible else None), judged


def evidence_report(e: OpeningEvidence) -> dict:
    """The evidence of one candidate for ``report.json`` (metres, shares, confidence, verdict)."""
    return {"xyz": [float(v) for v in e.target.xyz], "points": e.target.n_points,
            "appearance": round(e.appearance, 3), "recess_m": round(e.recess_m, 3), "relief_m": round(e.relief_m, 3),
            "above_ground_m": round(e.above_ground_m, 3), "vehicle_share": round(e.vehicle_share, 3),
            "confidence": round(e.confidence, 3), "verdict": e.verdict}
