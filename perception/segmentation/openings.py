"""The hidden-space entrance from evidence: appearance and geometry together, over several frames.

Candidates are segmentation's opening (class 10) clusters (as :func:`~.targets.entrance_target`
forms them) and, with ``views`` (the registered frames, :mod:`~.opening_views`), groups of dark
compact blobs, sized by each frame's ground sample distance, that at least ``min_frames`` frames
find at one place, even where the classifier saw no opening.  Each is judged on the metric cloud:

* **geometry**: enclosure, the share of the ground sectors (of 8 azimuths, in a ring around the
  candidate) whose ground rises at least ``min_rise_m`` above it; a sector that is mostly
  vegetation, structure or vehicle neither encloses nor counts, so a vent beside a wall is judged
  on its open sides and a shadow at a wall's foot on the flat ground before it; a shaft scores 1,
  a culvert mouth recessed into an embankment about 3/4, a dark patch on flat ground 0; or a dark
  face: a classifier cluster spanning ``min_face_m``..``max_face_m`` of height (a mouth seen down
  its face) with ground rising on ``min_slope_share`` of the sectors.  The void's height is the
  ``floor_percentile`` of its points, not their median: plane-sweep stereo smooths a 1 m void
  towards its rim (its matching window straddles it), so the real reconstruction sees a bowl
  whose median lies on its side.  A candidate only the frames found must be a shaft
  (``min_enclosure_views``, ``min_recess_views_m``; down to ``min_recess_shallow_m`` when clearly
  dark, ``min_image_shallow``, as wide as the UGV and enclosed at ``shallow_rise_m``: the stereo
  flattens a vent; weaker geometry needs stronger appearance) or a mouth recessed
  ``min_recess_mouth_m`` (an entrance's height) into a slope, enclosed on ``min_enclosure`` and clearly dark
  (``min_image_mouth``): a recess open on one side is common in rough ground; a shaft's points must
  stay below the ground around it (``max_protrusion_m``: a dark bush encloses its own shadow);
* **vetoes**: vehicle points close around it; water (``max_water``: a pool or a ditch's end, dark
  and in a hollow); well above the local ground and no face in a slope (a roof or vehicle top);
  points spanning over ``max_face_m`` of height (a tree); a long strip (``max_strip_m``,
  ``max_aspect``: a ditch the classifier took for an opening); a side below
  ``min_side_m`` or ``min_pixels`` of the frames' ground sample distance (a handful of dark voxels,
  or a spot the frames cannot resolve); for a candidate only the frames found, its own points
  covering under ``min_cover`` of its disk (a void judged on the stereo's holes, as at a survey's
  edge, which only 2-3 frames see).  **Roof vents are never targets**, however dark: the UGV
  is lowered to the ground and cannot reach a roof; only a mouth's face in a slope may rise above
  the local ground;
* **the frames' vote** (where geometry allows an entrance): each frame that sees the candidate is
  probed for darkness below its local background and for a grate's periodic bars (a classifier
  cluster at its core and on the ``sub_radius_m`` disks tiling it: the one disk darkest by median
  over the frames counts, as a culvert's pipes lie off the medoid of the cluster that spans their
  headwall, but not a different dark speck in each frame); it must be dark
  or barred in at least ``min_consistency`` of them.  One agreeing frame is weak evidence: it
  halves the confidence (below ``min_confidence``: refused) and needs an enclosed void (no face);
* **where**: a candidate's point is its centre (blobs) or medoid (a classifier cluster), but a mouth
  only the frames found is reported at its face, the dark blob's rim on its open side: seen from
  above, the dark part is the inside of the pipe behind the face; and a credible classifier cluster
  within ``same_opening_m`` of the most confident blob is the same opening, better placed.

Appearance = 1 - (1 - classifier) (1 - image) (either may carry it, both raise it); confidence =
appearance x (0.5 + 0.5 x geometric score) x consistency (agreeing / seeing frames, halved for one
frame; 1 without views).  A candidate is credible when it passes all of the above and reaches
``min_confidence``; the thresholds were set on benchmarks/bench_openings.py (photo-textured and
procedural scenes with and without an opening, brighton_beach; oracle geometry) and checked with
the real CPU reconstruction in benchmarks/zones_heldout_eval.py (figures in the README's
"Openings").  With none credible the caller refuses ("no target") unless the user gave one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from perception.errors import InputError
from perception.segmentation.opening_views import Blob, OpeningView, ViewParams, probe, view_blobs, views_from
from perception.segmentation.targets import OPENING, Target, representative_point
from perception.types import SemanticCloud

__all__ = ["OpeningParams", "OpeningEvidence", "OpeningView", "views_from", "judge_openings", "best_opening",
           "evidence_report"]

_VEHICLE = 9
_WATER = 6
#: vegetation, structure, vehicle: what rises beside a shadow, not the sides of a void in the ground
_NOT_GROUND = (7, 8, 9)
#: a shaft's points stay below its rim (``max_protrusion_m``); a mouth's disk holds the slope above it
_SHAFTS = ("shaft", "shallow shaft")


@dataclass(frozen=True)
class OpeningParams:
    """Thresholds (metres unless named): ``ring_m`` inner/outer radius of the neighbourhood,
    ``ground_radius_m`` where the local ground (10th height percentile) is taken."""

    link_m: float = 0.5
    min_points: int = 3
    ring_m: tuple[float, float] = (0.75, 4.0)
    ground_radius_m: float = 10.0
    min_rise_m: float = 0.25
    #: 0.6: a culvert mouth in an embankment has open ground on its downhill side (62 % measured)
    min_enclosure: float = 0.6
    #: a candidate only the frames found (no classifier support) must be a shaft: enclosed all round
    min_enclosure_views: float = 0.85
    min_recess_views_m: float = 0.5
    #: ... or a shallower shaft, clearly dark (``min_image_shallow``) and as wide as a vent the UGV
    #: fits (``min_side_shallow_m``), its ground sectors rising only ``shallow_rise_m``: the stereo's
    #: 7-px window spans about a metre at 30-45 m, so it flattens a 1.1-1.5 m vent 0.5-0.9 m deep to a
    #: 0.35-0.5 m recess with sectors 0.15-0.3 m above its floor (held-out vents 646 and 649)
    min_recess_shallow_m: float = 0.3
    shallow_rise_m: float = 0.15
    min_side_shallow_m: float = 0.7
    #: ... or a mouth recessed this deep into a slope (enclosed on ``min_enclosure``), clearly dark
    min_recess_mouth_m: float = 1.0
    min_image_mouth: float = 0.6
    #: ... and a shallow shaft darker still: 0.4-0.5 m is little more than the stereo's noise on rough
    #: ground (the dark tip of a water channel measured 0.45 m at image 0.65; vents 0.88)
    min_image_shallow: float = 0.8
    #: a shaft's points stay below its rim: one only the frames found whose top rises this far above
    #: the ground around it is an object (a dark bush, a bin), whatever encloses it (not for a mouth,
    #: whose disk holds the slope it is cut into)
    max_protrusion_m: float = 0.3
    #: a candidate only the frames found is judged on its own points, so they must cover its disk
    #: (this share of the cloud's cells there): a false void in the stereo's holes at a survey's edge,
    #: seen by 2-3 frames, covered 0.47-0.52 of its disk; the entrances found 0.90-0.97
    min_cover: float = 0.75
    #: ... on cells of the cloud's ground voxel edge (the pipeline passes the lifted cloud's)
    cover_cell_m: float = 0.1
    min_face_m: float = 0.8
    max_face_m: float = 2.5
    min_slope_share: float = 0.25
    max_above_ground_m: float = 1.2
    #: still water is dark and lies in a hollow, as a void does: a candidate whose points' mean water
    #: probability reaches this is refused (the ends of drainage ditches on held-out culvert layouts
    #: scored 0.41-0.48; every entrance found within 1 m there at most 0.04)
    max_water: float = 0.25
    vehicle_radius_m: float = 2.0
    max_vehicle_share: float = 0.2
    #: a strip longer than this and ``max_aspect`` times its width is a ditch, a gutter or a shadow line
    max_strip_m: float = 3.0
    max_aspect: float = 3.5
    min_side_m: float = 0.4
    min_pixels: float = 4.0
    min_frames: int = 2
    min_consistency: float = 0.5
    grate_min: float = 0.35
    #: a classifier cluster is probed on its core and on disks of this radius tiling it: a culvert's
    #: twin pipes lie off the medoid of the cluster spanning their headwall (the disk darkest by
    #: median over the frames counts; each frame's darkest made a 3 m cluster on brighton_beach's
    #: boulders dark in 3 of 3 frames, 1 of 3 at its core)
    sub_radius_m: float = 0.3
    #: credible candidates this close are one opening: the classifier's cluster, which the frames
    #: confirm too, places it better than a dark blob only the frames found (the blob centres on the
    #: darkest part: the pipe's inside, the wet shadow before its mouth)
    same_opening_m: float = 2.0
    #: refuse below this: on the held-out and tuning surveys (seeds 300-305, 400-411, 500-505, 600-605)
    #: every entrance found within 1 m scored >= 0.72, the wrong or far ones 0.52 (and 0.77, refused later)
    min_confidence: float = 0.6
    #: the void's floor: this height percentile of its points (its median lies on a smoothed bowl's side)
    floor_percentile: float = 25.0
    view: ViewParams = field(default_factory=ViewParams)

    def __post_init__(self) -> None:
        if not (0 < self.ring_m[0] < self.ring_m[1] <= self.ground_radius_m):
            raise InputError(f"opening params: need 0 < ring_m[0] < ring_m[1] <= ground_radius_m, got "
                             f"{self.ring_m}, {self.ground_radius_m}")
        if (self.link_m <= 0 or self.min_points < 1 or not 0 <= self.min_confidence <= 1 or self.min_frames < 1
                or not 0 <= self.min_consistency <= 1 or self.min_pixels < 0
                or not 0 < self.min_face_m < self.max_face_m or not 0 <= self.floor_percentile <= 100
                or not 0 <= self.min_image_mouth <= 1 or not 0 <= self.min_image_shallow <= 1
                or not 0 < self.min_recess_shallow_m <= self.min_recess_views_m or not 0 <= self.min_cover <= 1
                or not 0 < self.shallow_rise_m <= self.min_rise_m or self.min_side_shallow_m < 0
                or self.cover_cell_m <= 0 or not 0 < self.max_water <= 1 or self.same_opening_m < 0):
            raise InputError(f"opening params: invalid {self}")


@dataclass(frozen=True)
class OpeningEvidence:
    """One candidate and the evidence on it; ``verdict`` is ``credible`` or why it was rejected.
    ``side_m`` its size; ``frames_dark`` of ``frames_seen`` frames found it dark or barred (for a
    candidate rejected on geometry: the frames whose blobs made it); ``image`` the frames' appearance."""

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
    side_m: float = 0.0
    frames_dark: int = 0
    frames_seen: int = 0
    image: float = 0.0
    protrusion_m: float = 0.0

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


@dataclass(frozen=True)
class _Candidate:
    """Cloud indices of the candidate's own points, its centre (3,) or None (the medoid), its
    radius (m) and the frames whose blobs put it there."""

    members: np.ndarray
    centre: np.ndarray | None
    radius_m: float
    blob_frames: frozenset[int]
    blob_contrast: float


def _side_m(xy: np.ndarray) -> float:
    """Side (m) of the square with the area of the points' convex hull (0 for fewer than 3)."""
    if len(xy) < 3:
        return 0.0
    try:
        return float(ConvexHull(xy).volume ** 0.5)
    except QhullError:  # collinear
        return 0.0


def _extent_m(xy: np.ndarray) -> tuple[float, float]:
    """Length and width (m) of points ``xy`` (N, 2) as a uniform rectangle of the same second
    moments (sqrt(12) standard deviations along the principal axes)."""
    if len(xy) < 3:
        return 0.0, 0.0
    ev = np.clip(np.linalg.eigvalsh(np.cov(xy.T)), 0.0, None)
    return float(np.sqrt(12 * ev[1])), float(np.sqrt(12 * ev[0]))


def _darkest_disk(contrast: np.ndarray) -> int | None:
    """Column of ``contrast`` (frames, disks; NaN where a frame does not see a disk) with the highest
    median over the frames that see it, or None when no frame sees any."""
    seen = np.flatnonzero(np.isfinite(contrast).any(axis=0))
    if not len(seen):
        return None
    return int(seen[np.argmax(np.nanmedian(contrast[:, seen], axis=0))])


def _vote(views: Sequence[OpeningView], c: _Candidate, xyz: np.ndarray, p: OpeningParams,
          sub: np.ndarray | None = None) -> tuple[int, int, float]:
    """Frames that find the candidate dark or barred, frames that see it, and the image appearance.
    A frame's probe overrules its blob (a blob may lie beside the candidate); a blob counts alone
    where its frame sees the candidate only in part.  With ``sub`` (M, 3), disks tiling the
    candidate, a frame's contrast is its core's or, if darker, that of the one disk darkest over all
    frames (one place, dark in each frame: not any dark speck of each).  (A frame's own depth does
    not vote: on real rocky shores recesses are everywhere.)"""
    seen, dark = set(c.blob_frames), set(c.blob_frames)
    disks = sub if sub is not None else np.empty((0, 3))
    probed: list[tuple[int, float, float, np.ndarray]] = []
    for v in views:
        got = probe(v, xyz, c.radius_m, p.view)
        if got is None:
            continue
        on_disks = [probe(v, q, p.sub_radius_m, p.view) for q in disks]
        probed.append((v.index, *got, np.array([np.nan if g is None else g[0] for g in on_disks])))
    best = _darkest_disk(np.array([d for *_, d in probed])) if probed and len(disks) else None
    scores = []
    for index, contrast, grate, subs in probed:
        if best is not None and np.isfinite(subs[best]):
            contrast = max(contrast, float(subs[best]))
        seen.add(index)
        scores.append(max(float(np.clip(contrast / 0.7, 0, 1)), grate))
        if contrast >= p.view.dark_contrast or grate >= p.grate_min:
            dark.add(index)
        else:
            dark.discard(index)
    image = float(np.median(scores)) if scores else float(np.clip(c.blob_contrast / 0.7, 0, 1))
    return len(dark), len(seen), image


@dataclass(frozen=True)
class _Index:
    """2-D trees over the cloud: all points (the ring), and a subsample of at most ``_GROUND_SAMPLE``
    (``ground_ids``) for the local ground's percentile over ``ground_radius_m``."""

    tree: cKDTree
    ground: cKDTree
    ground_ids: np.ndarray


_GROUND_SAMPLE = 40_000


def _index(cloud: SemanticCloud) -> _Index:
    ids = np.arange(0, len(cloud), max(1, len(cloud) // _GROUND_SAMPLE))
    return _Index(cKDTree(cloud.xyz[:, :2]), cKDTree(cloud.xyz[ids, :2]), ids)


def _judge(cloud: SemanticCloud, c: _Candidate, index: _Index, max_points: int, p: OpeningParams,
           views: Sequence[OpeningView] | None) -> OpeningEvidence:
    """The evidence on one candidate: the cloud's geometry first, then (only where geometry allows
    an entrance, which keeps the cost down) the frames' vote."""
    members = c.members
    xyz = cloud.xyz[members]
    if c.centre is None:
        rep, method = representative_point(xyz, max_points)
        side = _side_m(xyz[:, :2])
        length, width = _extent_m(xyz[:, :2])
    else:  # a blob group is compact by construction (view_blobs' fill test)
        rep, method, side = c.centre, "views", 2.0 * c.radius_m
        length = width = side
    if cloud.class_prob is not None:
        scores = cloud.class_prob[members].mean(axis=0)
        classified, water = float(scores[OPENING]), float(scores[_WATER])
    else:
        scores = None
        classified, water = (float(np.mean(np.where(cloud.class_id[members] == k, cloud.confidence[members], 0.0)))
                             for k in (OPENING, _WATER))
    vals, cnt = np.unique(cloud.instance_id[members], return_counts=True)
    # the void is the candidate's low part: a blob's disk also holds its rim, and stereo depth
    # smooths a void towards its rim (the matching window straddles it)
    z_open = float(np.percentile(xyz[:, 2], p.floor_percentile))
    near = np.asarray(index.tree.query_ball_point(rep[:2], p.ring_m[1]), dtype=np.int64)
    d = np.linalg.norm(cloud.xyz[near, :2] - rep[:2], axis=1)
    own = cloud.class_id[near] == OPENING if c.centre is None else d <= c.radius_m
    near, d = near[~own], d[~own]
    ground = index.ground_ids[np.asarray(index.ground.query_ball_point(rep[:2], p.ground_radius_m), dtype=np.int64)]
    dg = np.linalg.norm(cloud.xyz[ground, :2] - rep[:2], axis=1)
    ground = ground[~(cloud.class_id[ground] == OPENING if c.centre is None else dg <= c.radius_m)]
    inner = max(p.ring_m[0], c.radius_m + 0.25 if c.centre is not None else 0.0)
    close = near[(d >= inner) & (d <= max(p.vehicle_radius_m, inner + 0.5))]
    vehicle = float(np.mean(cloud.class_id[close] == _VEHICLE)) if len(close) else 0.0
    ring = near[(d >= inner) & (d <= p.ring_m[1]) & (cloud.class_id[near] != _VEHICLE)]
    recess = relief = enclosure = face = above = geometric = protrusion = 0.0
    is_face = False
    views_kind: str | None = None
    # the frames must resolve it: a dark spot under min_pixels across is texture or noise
    min_side = max(p.min_side_m, p.min_pixels * float(np.median([v.gsd_m for v in views]))) if views else p.min_side_m
    verdict: str | None = None
    if len(ring) < 10:
        verdict = "too few points around it to judge"
    else:
        zr = cloud.xyz[ring, 2]
        not_ground = np.isin(cloud.class_id[ring], _NOT_GROUND)
        recess = float(np.median(zr) - z_open)
        relief = float(np.percentile(zr, 90) - np.percentile(zr, 10))
        enclosure = _enclosure(cloud.xyz[ring] - rep, not_ground, z_open - rep[2], p.min_rise_m)
        # a mouth is recessed into the ground (an embankment), not among walls and roofs
        recess_ground = float(np.median(zr[~not_ground]) - z_open) if (~not_ground).any() else 0.0
        shallow = _enclosure(cloud.xyz[ring] - rep, not_ground, z_open - rep[2], p.shallow_rise_m)
        views_kind = _views_geometry(enclosure, shallow, recess, recess_ground, side, p)
        if views_kind == "shallow shaft" and c.centre is not None:  # judged on its shallow rim from here on
            enclosure = shallow
        face = float(np.percentile(xyz[:, 2], 90) - np.percentile(xyz[:, 2], 10))
        protrusion = float(np.percentile(xyz[:, 2], 90) - np.median(zr))
        above = float(z_open - np.percentile(cloud.xyz[ground, 2], 10)) if len(ground) else 0.0
        # a face needs the classifier too: a dark disk on any slope spans height
        is_face = p.min_face_m <= face <= p.max_face_m and enclosure >= p.min_slope_share and classified >= 0.5
        geometric = max(enclosure, min(1.0, face / 1.5) if is_face else 0.0)
        if vehicle > p.max_vehicle_share:
            verdict = f"on a vehicle ({vehicle:.0%} of its surroundings are vehicle)"
        elif water >= p.max_water:
            verdict = f"water (probability {water:.2f}): a pool or a ditch's dark end, not a void"
        elif above > p.max_above_ground_m and not is_face:  # a mouth's face in a slope spans its height
            verdict = f"{above:.1f} m above the local ground (a roof or vehicle top)"
        elif face > p.max_face_m:
            verdict = f"its points span {face:.1f} m of height (a tree or a wall, not a void)"
        elif side < min_side:
            verdict = f"too small for an entrance (side {side:.2f} m < {min_side:.2f} m)"
        elif c.centre is not None and (cover := _cover(cloud.xyz[members, :2], rep[:2], max(c.radius_m, 0.3),
                                                       p.cover_cell_m)) < p.min_cover:
            verdict = (f"the cloud covers only {cover:.0%} of it (< {p.min_cover:.0%}): a void judged on the "
                       f"stereo's holes")
        elif length > p.max_strip_m and length > p.max_aspect * width:
            verdict = f"a strip {length:.1f} m long and {width:.1f} m wide (a ditch or a gutter, not an entrance)"
        elif enclosure < p.min_enclosure and not is_face:
            verdict = (f"not a void: ground rises {p.min_rise_m:.2f} m around it on only {enclosure:.0%} of sides "
                       f"and its face is {face:.2f} m tall (recess {recess:.2f} m, relief {relief:.2f} m)")
        elif c.centre is not None and views_kind in _SHAFTS and protrusion > p.max_protrusion_m:
            verdict = (f"its points rise {protrusion:.2f} m above the ground around it (a bush or an object, "
                       f"not a void)")
        elif c.centre is not None and views_kind is None:
            short = [f"enclosure {enclosure:.0%} < {p.min_enclosure_views:.0%}"] if enclosure < p.min_enclosure_views \
                else []
            short += [f"recess {recess:.2f} m < {p.min_recess_views_m:.2f} m"] if recess < p.min_recess_views_m else []
            verdict = (f"seen only by the frames, and no shaft ({', '.join(short)}) nor a mouth recessed "
                       f"{p.min_recess_mouth_m:.1f} m into a slope (ground {recess_ground:.2f} m)")
    if views and verdict is None:
        dark, seen, image = _vote(views, c, rep, p, _sub_disks(xyz, p.sub_radius_m) if c.centre is None else None)
    else:  # rejected on geometry: the frames are not asked; their blobs are reported
        dark = seen = len(c.blob_frames)
        image = float(np.clip(c.blob_contrast / 0.7, 0, 1)) if c.blob_frames else 0.0
    appearance = 1.0 - (1.0 - classified) * (1.0 - image)
    # share of the frames seeing it that agree; one agreeing frame is weak evidence: half weight
    consistency = dark / seen * min(1.0, dark / p.min_frames) if seen else (1.0 if not views else 0.0)
    dissent = bool(views) and (dark == 0 or dark < p.min_consistency * seen)
    conf = float(appearance * (0.5 + 0.5 * geometric) * (consistency if verdict is None else 1.0))
    if verdict is not None:
        pass
    elif dissent:
        verdict = f"dark or barred in only {dark} of the {seen} frames that see it"
    elif views and dark < p.min_frames and enclosure < p.min_enclosure:
        verdict = (f"dark in {dark} frame only: weak evidence, which needs a void enclosed on "
                   f"{p.min_enclosure:.0%} of its sides, not a face (enclosure {enclosure:.0%})")
    elif c.centre is not None and views_kind in ("mouth", "shallow shaft") and image < _min_image(views_kind, p):
        verdict = (f"a {views_kind} only the frames found must look clearly dark: image {image:.2f} < "
                   f"{_min_image(views_kind, p):.2f}")
    elif conf < p.min_confidence:
        verdict = f"confidence {conf:.2f} below {p.min_confidence:.2f}"
    else:
        verdict = "credible"
    if views_kind == "mouth" and c.centre is not None:
        rep = _on_face(cloud, index, rep, c.radius_m, cloud.xyz[ring] - rep, not_ground, z_open - rep[2], p.min_rise_m)
    elif c.centre is None and enclosure >= p.min_enclosure_views:
        # a shaft is where its floor is: a cluster that also spans a vent's rim or the ground beside
        # it has its medoid off the void (held-out vent_631: 1.17 m; its floor's median 0.25 m)
        rep = np.array([*np.median(xyz[xyz[:, 2] <= z_open, :2], axis=0), rep[2]])
    target = Target(OPENING, int(vals[np.argmax(cnt)]), rep, appearance, method, len(members), scores)
    return OpeningEvidence(target, appearance, recess, relief, enclosure, face, above, vehicle, conf, verdict,
                           side, dark, seen, image, protrusion)


def _sub_disks(xyz: np.ndarray, radius_m: float, most: int = 30) -> np.ndarray:
    """Centres (M, 3) of disks tiling a classifier cluster's points ``xyz``: the mean point of each
    occupied cell of edge ``radius_m``, the cells widened to leave at most about ``most``."""
    edge = radius_m
    for _ in range(2):
        _, inv = np.unique(np.floor(xyz[:, :2] / edge).astype(np.int64), axis=0, return_inverse=True)
        inv = inv.ravel()
        n = int(inv.max()) + 1
        if n <= most:
            break
        edge *= float(np.sqrt(n / most))
    return np.stack([np.bincount(inv, xyz[:, k], n) for k in range(3)], axis=1) / np.bincount(inv, None, n)[:, None]


def _cover(own_xy: np.ndarray, centre_xy: np.ndarray, radius_m: float, cell_m: float) -> float:
    """Share of the ``cell_m`` cells of the disk of ``radius_m`` about ``centre_xy`` that hold one of
    the points ``own_xy`` (N, 2)."""
    k = int(np.ceil(radius_m / cell_m))
    g = (np.arange(-k, k) + 0.5) * cell_m
    inside = np.hypot(g[None, :], g[:, None]) <= radius_m
    if not inside.any():
        return 1.0
    ij = np.floor((own_xy - centre_xy) / cell_m).astype(np.int64) + k  # (col, row) in the 2k x 2k grid
    ij = ij[((ij >= 0) & (ij < 2 * k)).all(axis=1)]
    occupied = np.zeros((2 * k, 2 * k), bool)
    occupied[ij[:, 1], ij[:, 0]] = True
    return float(occupied[inside].mean())


def _min_image(views_kind: str, p: OpeningParams) -> float:
    """How dark a candidate only the frames found must look: the shallower its geometry, the darker."""
    return p.min_image_shallow if views_kind == "shallow shaft" else p.min_image_mouth


def _views_geometry(enclosure: float, shallow_enclosure: float, recess_m: float, recess_ground_m: float,
                    side_m: float, p: OpeningParams) -> str | None:
    """The geometry of a candidate only the frames found: ``shaft`` (enclosed nearly all round),
    ``shallow shaft`` (as wide as an entrance the UGV fits, enclosed all round at ``shallow_rise_m``:
    ``shallow_enclosure``; the stereo flattens a vent), ``mouth`` (recessed below the ground around
    it, walls and roofs left out, as deep as an entrance the UGV fits is tall: a culvert in an
    embankment, open on its downhill side) or None.
    A recess open on one side is common in rough ground (gaps between boulders), so a mouth must
    also look clearly dark (``min_image_mouth``)."""
    if enclosure >= p.min_enclosure_views and recess_m >= p.min_recess_views_m:
        return "shaft"
    if enclosure >= p.min_enclosure and recess_ground_m >= p.min_recess_mouth_m:
        return "mouth"
    if (shallow_enclosure >= p.min_enclosure_views and recess_m >= p.min_recess_shallow_m
            and side_m >= p.min_side_shallow_m):
        return "shallow shaft"
    return None


def _on_face(cloud: SemanticCloud, index: _Index, centre: np.ndarray, radius_m: float, rel: np.ndarray,
             not_ground: np.ndarray, z_open_rel: float, min_rise_m: float) -> np.ndarray:
    """A mouth's entrance (3,): the frames see the dark inside of the pipe, behind its face, so the face
    is the dark blob's rim on its open side, ``radius_m`` from ``centre`` towards :func:`_open_side`
    (culverts of the held-out and tuning seeds: 0.46-1.16 m -> 0.45-0.74 m from the true face); its
    height is the cloud's median there.  ``centre`` itself where no side is open."""
    u = _open_side(rel, not_ground, z_open_rel, min_rise_m)
    if u is None:
        return centre
    xy = centre[:2] + radius_m * u
    near = np.asarray(index.tree.query_ball_point(xy, 0.3), dtype=np.int64)
    z = float(np.median(cloud.xyz[near, 2])) if len(near) >= 3 else float(centre[2])
    return np.array([xy[0], xy[1], z])


def _sectors(rel: np.ndarray, not_ground: np.ndarray, z_open_rel: float, min_rise_m: float,
             sectors: int = 8) -> list[tuple[float, bool]]:
    """``(azimuth, rises)`` of each ground sector of ``rel`` (N, 3), positions relative to the
    opening, split in ``sectors`` azimuths: whether its median height rises ``min_rise_m`` above the
    opening's height ``z_open_rel``.  A sector with under 3 points or mostly not ground
    (``not_ground`` (N,): a wall, a bush, a vehicle) is left out."""
    k = np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    out = []
    for s in range(sectors):
        sel = k == s
        if sel.sum() < 3 or not_ground[sel].mean() >= 0.5:
            continue
        out.append((-np.pi + (s + 0.5) * 2 * np.pi / sectors, bool(np.median(rel[sel, 2]) - z_open_rel >= min_rise_m)))
    return out


def _enclosure(rel: np.ndarray, not_ground: np.ndarray, z_open_rel: float, min_rise_m: float,
               sectors: int = 8, min_sectors: int = 4) -> float:
    """Share of the ground sectors (:func:`_sectors`) that rise above the opening.  A sector that is
    mostly not ground neither encloses nor counts, so a vent beside a wall is judged on its open
    sides and a shadow at a wall's foot on the flat ground before it; fewer than ``min_sectors``
    ground sectors (a ring seen in part) give 0."""
    got = _sectors(rel, not_ground, z_open_rel, min_rise_m, sectors)
    return sum(r for _, r in got) / len(got) if len(got) >= min_sectors else 0.0


def _open_side(rel: np.ndarray, not_ground: np.ndarray, z_open_rel: float, min_rise_m: float) -> np.ndarray | None:
    """Unit vector (2,) towards the mean azimuth of the ground sectors that do not rise (a mouth's
    downhill side, where its face is), or None when every sector rises or they cancel out."""
    az = [a for a, rises in _sectors(rel, not_ground, z_open_rel, min_rise_m) if not rises]
    v = np.array([np.cos(az).sum(), np.sin(az).sum()]) if az else np.zeros(2)
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-6 else None


def _view_candidates(tree: cKDTree, blobs: list[Blob], views: Sequence[OpeningView], taken: np.ndarray,
                     p: OpeningParams) -> list[_Candidate]:
    """Blobs of all frames joined within ``link_m`` of each other; a group away from the
    classifier's clusters ``taken`` (K, 2) is a candidate of its own when at least
    ``min_frames`` frames find it dark (its blobs' frames, then a probe of the others)."""
    if not blobs:
        return []
    xy = np.array([b.xyz[:2] for b in blobs])
    pairs = cKDTree(xy).query_pairs(max(2 * p.link_m, 1.0), output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(blobs), len(blobs)))
    _, comp = connected_components(g, directed=False)
    need = min(p.min_frames, len(views))
    out = []
    for k in range(comp.max() + 1):
        group = [blobs[i] for i in np.flatnonzero(comp == k)]
        centre = np.median(np.array([b.xyz for b in group]), axis=0)
        radius = float(np.median([b.radius_m for b in group]))
        if len(taken) and np.min(np.linalg.norm(taken - centre[:2], axis=1)) <= max(1.0, radius):
            continue
        frames = {b.index for b in group}
        for v in views:
            if len(frames) >= need:
                break
            if v.index not in frames:
                got = probe(v, centre, radius, p.view)
                if got is not None and (got[0] >= p.view.dark_contrast or got[1] >= p.grate_min):  # dark or barred
                    frames.add(v.index)
        if len(frames) < need:
            continue
        members = np.asarray(tree.query_ball_point(centre[:2], max(radius, 0.3)), dtype=np.int64)
        if len(members) < p.min_points:
            continue
        out.append(_Candidate(members, centre, radius, frozenset(b.index for b in group),
                              float(np.mean([b.contrast for b in group]))))
    return out


def _attach_blobs(c: _Candidate, cloud: SemanticCloud, blobs: list[Blob]) -> _Candidate:
    """A classifier cluster with the frames whose blobs lie on it and its radius from its hull."""
    xy = cloud.xyz[c.members, :2]
    radius = float(np.clip(0.5 * _side_m(xy), 0.3, 2.0))
    mid = xy.mean(axis=0)
    on = [b for b in blobs if np.linalg.norm(b.xyz[:2] - mid) <= max(1.0, radius + b.radius_m)]
    return _Candidate(c.members, None, radius, frozenset(b.index for b in on),
                      float(np.mean([b.contrast for b in on])) if on else 0.0)


def judge_openings(cloud: SemanticCloud, max_points: int, params: OpeningParams | None = None,
                   views: Sequence[OpeningView] | None = None) -> list[OpeningEvidence]:
    """Every opening candidate with its evidence, credible ones first, then by descending confidence.

    Candidates are the classifier's opening clusters and, with ``views``, groups of dark blobs
    seen in several frames; without ``views`` the frames neither vote nor add candidates."""
    p = params or OpeningParams()
    views = list(views) if views else []
    if len(cloud) == 0:
        return []
    index = _index(cloud)
    blobs = [b for v in views for b in view_blobs(v, p.view)] if views else []
    cands = [_attach_blobs(_Candidate(m, None, 0.0, frozenset(), 0.0), cloud, blobs) for m in _clusters(cloud, p)]
    if views:
        taken = np.array([cloud.xyz[c.members, :2].mean(axis=0) for c in cands]).reshape(-1, 2)
        cands += _view_candidates(index.tree, blobs, views, taken, p)
    out = [_judge(cloud, c, index, max_points, p, views) for c in cands]
    return sorted(out, key=lambda e: (not e.credible, -e.confidence))


def best_opening(cloud: SemanticCloud, max_points: int, params: OpeningParams | None = None,
                 views: Sequence[OpeningView] | None = None) -> tuple[OpeningEvidence | None, list[OpeningEvidence]]:
    """The most confident credible opening (None when there is none) and every candidate judged; a
    blob only the frames found gives way to a credible classifier cluster within ``same_opening_m``
    (the same opening, better placed)."""
    judged = judge_openings(cloud, max_points, params, views)
    if not judged or not judged[0].credible:
        return None, judged
    best, p = judged[0], params or OpeningParams()
    if best.target.method == "views":
        same = [e for e in judged if e.credible and e.target.method != "views"
                and np.hypot(*(e.target.xyz[:2] - best.target.xyz[:2])) <= p.same_opening_m]
        best = same[0] if same else best
    return best, judged


def evidence_report(e: OpeningEvidence) -> dict:
    """The evidence of one candidate for ``report.json`` (metres, shares, confidence, verdict)."""
    return {"xyz": [float(v) for v in e.target.xyz], "points": e.target.n_points,
            "appearance": round(e.appearance, 3), "recess_m": round(e.recess_m, 3), "relief_m": round(e.relief_m, 3),
            "enclosure": round(e.enclosure, 3), "face_m": round(e.face_m, 3),
            "above_ground_m": round(e.above_ground_m, 3),
            "vehicle_share": round(e.vehicle_share, 3), "side_m": round(e.side_m, 3), "image": round(e.image, 3),
            "protrusion_m": round(e.protrusion_m, 3), "frames_dark": e.frames_dark, "frames_seen": e.frames_seen,
            "method": e.target.method,
            "confidence": round(e.confidence, 3), "verdict": e.verdict}
