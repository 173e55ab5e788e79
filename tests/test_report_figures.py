"""Top and side views: every DDTO branch, the knot where it leaves the others, the UGV approach."""

from __future__ import annotations

import numpy as np

from mission.report.figures import _BRANCH_COLOURS, _TRAJ, BranchMark, ZoneMark, side_view_figure, top_view_figure
from perception.types import TraversabilityMap


def _tmap() -> TraversabilityMap:
    rows, cols = 60, 60
    z = np.zeros((rows, cols), np.float32)
    T = z + 0.8
    return TraversabilityMap(x0=-5.0, y0=-5.0, res=0.25, height=z, slope=z, roughness=z, clearance=z + 2,
                             T_geo=T, T_sem=T, conf=z + 1, T=T, class_id=np.full((rows, cols), 2, np.uint8),
                             count=np.ones((rows, cols), np.int32), known=np.ones((rows, cols), bool))


def _branches() -> list[BranchMark]:
    t = np.arange(11.0)
    s = np.linspace(0.0, 1.0, 11)[:, None]
    trunk = np.array([0.0, 8.0, 12.0]) + s * np.array([0.0, -6.0, -5.0])   # shared until knot 6
    out = []
    for rank, end in ((1, (-2.0, 0.0, 5.0)), (2, (3.0, 0.0, 5.0))):
        pos = trunk.copy()
        pos[6:] = pos[6] + np.linspace(0.0, 1.0, 5)[:, None] * (np.asarray(end) - pos[6])
        out.append(BranchMark(rank=rank, t=t, pos=pos, leaves_knot=6, flown=rank == 1))
    return out


def _count(img: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int(np.all(img == np.asarray(colour, np.uint8), axis=-1).sum())


def test_top_view_draws_each_branch_its_branch_point_and_the_approach():
    tmap, br = _tmap(), _branches()
    zones = [ZoneMark(rank=1, xy=np.array([-2.0, 0.0]), J=0.9, T=0.9, reachable=True,
                      ugv_path_xy=np.array([[-2.0, 0.0], [-0.5, 1.0]]), selected=True)]
    target = np.array([0.0, 2.0, 0.0])
    plain = top_view_figure(tmap, zones, target_xyz=target, trajectory_pos=br[0].pos, size_px=400)
    full = top_view_figure(tmap, zones, target_xyz=target, trajectory_pos=br[0].pos, branches=br,
                           approach_m=5.0, size_px=400)
    other = _BRANCH_COLOURS[0]  # the branch not flown, in the first alternative colour
    assert _count(plain, other) == 0 and _count(full, other) > 50
    assert _count(full, (255, 0, 255)) > _count(plain, (255, 0, 255)) + 100   # approach circle + last gap
    # The branch point is marked (both branches leave at knot 6, the flown one's diamond on top):
    # without it (leaves_knot 0) fewer pixels take the flown branch's colour.
    unmarked = [BranchMark(b.rank, b.t, b.pos, 0, b.flown) for b in br]
    no_diamond = top_view_figure(tmap, zones, target_xyz=target, trajectory_pos=br[0].pos, branches=unmarked,
                                 approach_m=5.0, size_px=400)
    assert _count(full, _TRAJ) > _count(no_diamond, _TRAJ) + 10


def test_side_view_draws_the_branches_not_flown():
    tmap, br = _tmap(), _branches()
    flown = br[0]
    plain = side_view_figure(tmap, flown.t, flown.pos, min_clearance_m=3.0)
    full = side_view_figure(tmap, flown.t, flown.pos, min_clearance_m=3.0, branches=br)
    other = _BRANCH_COLOURS[0]
    assert _count(plain, other) == 0 and _count(full, other) > 30
    assert plain.shape == full.shape
