"""The hidden-space entrance from evidence: appearance and geometry together.

Segmentation's opening (class 10) points are clustered (as :func:`~.targets.entrance_target` does);
each cluster is then judged on the metric cloud around it:

* **appearance**: the cluster's mean opening probability (dark void, grate) from segmentation;
* **geometry**: enclosure, the share of 8 azimuth sectors of a ring around the cluster whose
  ground rises at least ``min_rise_m`` above it: a shaft is enclosed on all sides, a culvert
  mouth recessed into an embankment on three (wing walls and the slope), while a dark patch on
  flat ground scores 0; a sector that is mostly vegetation, structure or vehicle does not count,
  so a shadow between buildings and bushes or at a wall's foot is no void; or a dark
  face: the cluster itself spans at least ``min_face_m`` of height (a mouth the UGV could drive
  into, seen down its face) with ground rising on at least ``min_slope_share`` of the sectors
  (a slope of earth, not a building or a bush beside a shadow);
* **vetoes**: an opening well above the local ground that is no face in a slope (a roof top, a
  vehicle's roof), or one with vehicle points close around it, is no entrance (vehicle points
  never count as relief).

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
#: vegetation, structure, vehicle: what rises beside a shadow, not the sides of a void in the ground
_NOT_GROUND = (7, 8, 9)


@dataclass(frozen=True)
class OpeningParams:
    """Thresholds (metres unless named): ``ring_m`` inner/outer radius of the neighbourhood,
    ``ground_radius_m`` where the local ground (10th height percentile) is taken."""

    link_m: float = 0.5
    min_points: int = 3
    ring_m: tuple[float, float] = (0.75, 4.0)
    ground_radius_m: float = 10.0
    min_rise_m: float = 0.25
    min_enclosure: float = 0.6
    min_face_m: float = 0.8
    min_slope_share: float = 0.25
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
    enclosure: float
    face_m: float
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
        return OpeningEvidence(target, appearance, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                               "too few points around it to judge")
    zr = cloud.xyz[ring, 2]
    recess = float(np.median(zr) - z_open)
    relief = float(np.percentile(zr, 90) - np.percentile(zr, 10))
    enclosure = _enclosure(cloud.xyz[ring] - rep, np.isin(cloud.class_id[ring], _NOT_GROUND), z_open - rep[2],
                           p.min_rise_m)
    face = float(np.percentile(xyz[:, 2], 90) - np.percentile(xyz[:, 2], 10))
    above = float(z_open - np.percentile(cloud.xyz[near, 2], 10))
    is_face = face >= p.min_face_m and enclosure >= p.min_slope_share
    conf = appearance * (0.5 + 0.5 * max(enclosure, min(1.0, face / 1.5) if is_face else 0.0))
    if vehicle > p.max_vehicle_share:
        verdict = f"on a vehicle ({vehicle:.0%} of its surroundings are vehicle)"
    elif above > p.max_above_ground_m and not is_face:  # a mouth's face in a slope spans its height
        verdict = f"{above:.1f} m above the local ground (a roof or vehicle top)"
    elif enclosure < p.min_enclosure and not is_face:
        verdict = (f"not a void: ground rises {p.min_rise_m:.2f} m around it on only {enclosure:.0%} of sides "
                   f"and its face is {face:.2f} m tall (recess {recess:.2f} m, relief {relief:.2f} m)")
    elif conf < p.min_confidence:
        verdict = f"confidence {conf:.2f} below {p.min_confidence:.2f}"
    else:
        verdict = "credible"
    return OpeningEvidence(target, appearance, recess, relief, enclosure, face, above, vehicle, float(conf),
                           verdict)


def _enclosure(rel: np.ndarray, not_ground: np.ndarray, z_open_rel: float, min_rise_m: float,
               sectors: int = 8) -> float:
    """Share of the azimuth sectors (with points) of ``rel`` (N, 3), positions relative to the
    opening, whose median height rises ``min_rise_m`` above the opening's height ``z_open_rel``
    and whose points are mostly ground (``not_ground`` (N,) marks the others)."""
    k = np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    high, seen = 0, 0
    for s in range(sectors):
        z = rel[k == s, 2]
        if len(z) < 3:
            continue
        seen += 1
        high += int(np.median(z) - z_open_rel >= min_rise_m and not_ground[k == s].mean() < 0.5)
    return high / seen if seen else 0.0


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
            "enclosure": round(e.enclosure, 3), "face_m": round(e.face_m, 3),
            "above_ground_m": round(e.above_ground_m, 3),
            "vehicle_share": round(e.vehicle_share, 3), "confidence": round(e.confidence, 3), "verdict": e.verdict}
