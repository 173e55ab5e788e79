"""Report figures drawn with OpenCV: ortho mosaic, semantic map, top view, side view.

Every function returns an RGB uint8 image (H, W, 3) and writes nothing.  Map layers are
``[row, col]`` with rows along +y (DESIGN.md), so images are flipped to put north up and east
right.  World positions are local ENU metres; ``xy`` arrays are (N, 2), ``xyz`` (N, 3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from perception.ortho import CLASS_COLOURS, legend, semantic_map_rgb
from perception.types import TraversabilityMap

__all__ = [
    "ZoneMark",
    "BranchMark",
    "ortho_figure",
    "semantic_figure",
    "top_view_figure",
    "side_view_figure",
    "terrain_profile",
    "placeholder_figure",
]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BLACK = (0, 0, 0)
_WHITE = (255, 255, 255)
_GREY = (110, 110, 110)
_REACHABLE = (40, 210, 60)
_UNREACHABLE = (235, 50, 40)
_SELECTED = (255, 230, 0)
_TARGET = (255, 0, 255)
_FLIGHT = (240, 240, 240)
_TRAJ = (0, 200, 255)
#: Colours of the branches not flown (DDTO alternatives), in rank order.
_BRANCH_COLOURS = ((255, 150, 40), (200, 90, 255), (255, 90, 150), (150, 255, 120), (120, 160, 255))


@dataclass(frozen=True)
class ZoneMark:
    """What the top view needs of a zone: rank, ``xy`` (2,) ENU m, J, T, reachable, UGV path (N, 2)."""

    rank: int
    xy: np.ndarray
    J: float
    T: float
    reachable: bool
    ugv_path_xy: np.ndarray
    selected: bool = False


@dataclass(frozen=True)
class BranchMark:
    """One DDTO branch: the zone ``rank`` it serves, knot times ``t`` (M,) s and positions ``pos``
    (M, 3) world ENU m, ``leaves_knot`` the knot where it leaves the branches still undecided (its
    branch point), and whether it is the branch the mission flies."""

    rank: int
    t: np.ndarray
    pos: np.ndarray
    leaves_knot: int
    flown: bool = False


def _branch_colour(branches: Sequence[BranchMark], b: BranchMark) -> tuple[int, int, int]:
    if b.flown:
        return _TRAJ
    others = [o.rank for o in sorted(branches, key=lambda o: o.rank) if not o.flown]
    return _BRANCH_COLOURS[others.index(b.rank) % len(_BRANCH_COLOURS)]


# ----------------------------------------------------------------- small drawing helpers


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5, colour=_BLACK,
          thickness: int = 1, halo: tuple[int, int, int] | None = None) -> None:
    if halo is not None:
        cv2.putText(img, text, org, _FONT, scale, halo, thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, colour, thickness, cv2.LINE_AA)


def _titled(img: np.ndarray, title: str, subtitle: str = "") -> np.ndarray:
    """``img`` on a white canvas with a title band above (and an optional grey subtitle)."""
    band = 30 if not subtitle else 50
    pad = 10
    h, w = img.shape[:2]
    out = np.full((h + band + pad, w + 2 * pad, 3), 255, np.uint8)
    out[band:band + h, pad:pad + w] = img
    _text(out, title, (pad, 22), 0.6)
    if subtitle:
        _text(out, subtitle, (pad, 42), 0.42, _GREY)
    return out


def _hstack(images: Sequence[np.ndarray], gap: int = 8) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    parts = []
    for k, img in enumerate(images):
        pad = np.full((h, img.shape[1], 3), 255, np.uint8)
        pad[:img.shape[0]] = img
        parts.append(pad)
        if k < len(images) - 1:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
    return np.hstack(parts)


def _map_scale(shape: tuple[int, int], min_size_px: int) -> int:
    return max(1, int(np.ceil(min_size_px / max(shape))))


def _north_up(layer_rgb: np.ndarray, scale: int) -> np.ndarray:
    """Grid image (rows along +y) flipped north-up and enlarged ``scale`` times (nearest)."""
    img = np.flipud(layer_rgb)
    return np.ascontiguousarray(cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale),
                                           interpolation=cv2.INTER_NEAREST))


def _nice_step(span: float, target_ticks: int = 5) -> float:
    """A 1/2/5 × 10^k step giving about ``target_ticks`` ticks over ``span``."""
    raw = max(span, 1e-9) / target_ticks
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if m * mag >= raw:
            return float(m * mag)
    return float(10 * mag)


def _scale_bar(img: np.ndarray, px_per_m: float) -> None:
    """Scale bar (bottom left) and north arrow (top right), drawn in place."""
    h, w = img.shape[:2]
    length_m = _nice_step(w / px_per_m * 0.25, 1)
    length_px = int(round(length_m * px_per_m))
    x0, y0 = 12, h - 14
    cv2.rectangle(img, (x0 - 6, y0 - 22), (x0 + length_px + 50, y0 + 8), _WHITE, -1)
    cv2.line(img, (x0, y0), (x0 + length_px, y0), _BLACK, 3)
    for x in (x0, x0 + length_px):
        cv2.line(img, (x, y0 - 5), (x, y0 + 5), _BLACK, 2)
    _text(img, f"{length_m:g} m", (x0 + length_px + 10, y0 + 5), 0.45)
    ax, ay = w - 22, 14
    cv2.arrowedLine(img, (ax, ay + 30), (ax, ay), _WHITE, 4, cv2.LINE_AA, tipLength=0.35)
    cv2.arrowedLine(img, (ax, ay + 30), (ax, ay), _BLACK, 2, cv2.LINE_AA, tipLength=0.35)
    _text(img, "N", (ax - 6, ay + 48), 0.5, _BLACK, 1, _WHITE)


def placeholder_figure(title: str, message: str, size: tuple[int, int] = (600, 160)) -> np.ndarray:
    """A grey panel saying why a figure is missing (e.g. the run stopped before that stage)."""
    w, h = size
    img = np.full((h, w, 3), 235, np.uint8)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (180, 180, 180), 2)
    _text(img, message, (16, h // 2 + 5), 0.5, (90, 90, 90))
    return _titled(img, title)


# ----------------------------------------------------------------- map figures


def ortho_figure(tmap: TraversabilityMap, mosaic_rgb: np.ndarray, n_frames: int, min_size_px: int = 600) -> np.ndarray:
    """The ortho mosaic (rows, cols, 3) on the map grid (:func:`perception.ortho.ortho_mosaic`),
    north up, with a scale bar; cells no frame saw are black."""
    s = _map_scale(tmap.shape, min_size_px)
    img = _north_up(mosaic_rgb, s)
    _scale_bar(img, s / tmap.res)
    return _titled(img, "Ortho mosaic", f"{n_frames} frames projected on the height map, {tmap.res:g} m cells")


def semantic_figure(tmap: TraversabilityMap, min_size_px: int = 600) -> np.ndarray:
    """Semantic class map (north up) with a legend of the classes present."""
    s = _map_scale(tmap.shape, min_size_px)
    img = _north_up(semantic_map_rgb(tmap.class_id, tmap.known), s)
    _scale_bar(img, s / tmap.res)
    present = sorted(int(c) for c in np.unique(tmap.class_id[tmap.known]) if int(c) in CLASS_COLOURS)
    leg = legend(present or None)
    return _titled(_hstack([img, leg]), "Semantic map", "terrain class per cell (black: unknown)")


class _WorldCanvas:
    """Maps world ENU (x, y) onto a north-up canvas covering ``extent`` = (xmin, xmax, ymin, ymax)."""

    def __init__(self, extent: tuple[float, float, float, float], px_per_m: float) -> None:
        self.xmin, self.xmax, self.ymin, self.ymax = extent
        self.k = px_per_m
        self.w = int(np.ceil((self.xmax - self.xmin) * px_per_m))
        self.h = int(np.ceil((self.ymax - self.ymin) * px_per_m))

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = (xy[:, 0] - self.xmin) * self.k
        v = (self.ymax - xy[:, 1]) * self.k
        return np.round(np.stack([u, v], axis=1)).astype(np.int32)


def _map_background(tmap: TraversabilityMap, rgb: np.ndarray | None) -> np.ndarray:
    """Grid-shaped RGB background: ``rgb`` (rows, cols, 3) where known, else T as a dim greyscale."""
    if rgb is None:
        t8 = (np.clip(np.nan_to_num(tmap.T), 0, 1) * 255).astype(np.uint8)
        rgb = cv2.cvtColor(cv2.applyColorMap(t8, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    out = np.where(tmap.known[..., None], rgb, np.array([90, 90, 90], np.uint8)).astype(np.uint8)
    # Dim the photo so overlays stand out.
    return (out.astype(np.float32) * 0.75 + 30).clip(0, 255).astype(np.uint8)


def top_view_figure(
    tmap: TraversabilityMap,
    zones: Sequence[ZoneMark],
    *,
    background_rgb: np.ndarray | None = None,
    target_xyz: np.ndarray | None = None,
    flight_xy: np.ndarray | None = None,
    trajectory_pos: np.ndarray | None = None,
    trunk_knots: int | None = None,
    footprint_radius_m: float = 0.6,
    branches: Sequence[BranchMark] = (),
    approach_m: float | None = None,
    size_px: int = 800,
) -> np.ndarray:
    """Zones, UGV paths, survey flight track and landing trajectory over the map, north up.

    ``background_rgb`` (rows, cols, 3) on the map grid (e.g. the ortho mosaic; default T);
    ``flight_xy`` (N, 2) camera positions; ``trajectory_pos`` (M, 3) landing trajectory knots.
    ``branches``: every DDTO branch, each with a diamond where it leaves the others (the flown one
    drawn last, over ``trajectory_pos``).  ``approach_m``: the UGV approach circle about the
    target, with each UGV path's last gap to the entrance dashed.  The view covers the map and
    everything drawn on it.
    """
    rows, cols = tmap.shape
    xs = [tmap.x0, tmap.x0 + cols * tmap.res]
    ys = [tmap.y0, tmap.y0 + rows * tmap.res]
    for arr in (flight_xy, None if trajectory_pos is None else np.asarray(trajectory_pos)[:, :2],
                *(np.asarray(b.pos)[:, :2] for b in branches)):
        if arr is not None and len(arr):
            a = np.asarray(arr, dtype=np.float64)
            xs += [float(a[:, 0].min()), float(a[:, 0].max())]
            ys += [float(a[:, 1].min()), float(a[:, 1].max())]
    pad = 2.0
    extent = (min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad)
    px_per_m = size_px / max(extent[1] - extent[0], extent[3] - extent[2])
    cv = _WorldCanvas(extent, px_per_m)
    img = np.full((cv.h, cv.w, 3), 200, np.uint8)
    bg = np.flipud(_map_background(tmap, background_rgb))
    (u0, v0), (u1, v1) = cv.px(np.array([[tmap.x0, tmap.y0 + rows * tmap.res], [tmap.x0 + cols * tmap.res, tmap.y0]]))
    u0c, v0c, u1c, v1c = max(u0, 0), max(v0, 0), min(u1, cv.w), min(v1, cv.h)
    if u1 > u0 and v1 > v0:
        big = cv2.resize(bg, (u1 - u0, v1 - v0), interpolation=cv2.INTER_NEAREST)
        img[v0c:v1c, u0c:u1c] = big[v0c - v0:v1c - v0, u0c - u0:u1c - u0]
    lw = max(2, int(round(size_px / 400)))

    if flight_xy is not None and len(flight_xy) >= 2:
        pts = cv.px(flight_xy)
        cv2.polylines(img, [pts], False, _FLIGHT, 1, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), 2, _FLIGHT, -1, cv2.LINE_AA)
    r_px = max(3, int(round(footprint_radius_m * px_per_m)))
    ordered = sorted(zones, key=lambda z: (z.selected, -z.rank))  # best and selected drawn last
    for z in ordered:
        colour = _REACHABLE if z.reachable else _UNREACHABLE
        c = tuple(int(v) for v in cv.px(z.xy)[0])
        cv2.circle(img, c, r_px, _BLACK, lw + 2, cv2.LINE_AA)
        cv2.circle(img, c, r_px, colour, lw, cv2.LINE_AA)
        if z.selected:
            cv2.circle(img, c, r_px + 3 * lw, _SELECTED, lw, cv2.LINE_AA)
    for z in ordered:  # paths over the circles: they are short next to a nearby entrance
        if len(z.ugv_path_xy) >= 2:
            colour = _SELECTED if z.selected else (_REACHABLE if z.reachable else _UNREACHABLE)
            cv2.polylines(img, [cv.px(z.ugv_path_xy)], False, _BLACK, lw + 2, cv2.LINE_AA)
            cv2.polylines(img, [cv.px(z.ugv_path_xy)], False, colour, lw, cv2.LINE_AA)
    t_xy = None if target_xyz is None else np.asarray(target_xyz, dtype=np.float64).reshape(-1)[:2]
    if approach_m is not None and t_xy is not None and approach_m > 0:
        c = tuple(int(v) for v in cv.px(t_xy)[0])
        a_px = int(round(approach_m * px_per_m))
        cv2.circle(img, c, a_px, _BLACK, lw + 1, cv2.LINE_AA)
        cv2.circle(img, c, a_px, _TARGET, max(1, lw - 1), cv2.LINE_AA)
        _text(img, f"UGV approach {approach_m:g} m", (c[0] - a_px, c[1] - a_px - 6), 0.45, _TARGET, 1, _BLACK)
        for z in ordered:  # the last gap, from the UGV's goal to the entrance: dashed
            if len(z.ugv_path_xy) >= 1 and z.reachable:
                _dashed(img, cv.px(z.ugv_path_xy[-1])[0], cv.px(t_xy)[0], _TARGET, lw)
    placed: list[tuple[int, int, int, int]] = []
    for z in sorted(zones, key=lambda z: z.rank):
        c = tuple(int(v) for v in cv.px(z.xy)[0])
        _place_label(img, f"#{z.rank}", c, r_px + 3 * lw, placed)
    if trajectory_pos is not None and len(trajectory_pos) >= 2:
        pts = cv.px(np.asarray(trajectory_pos)[:, :2])
        cv2.polylines(img, [pts], False, _BLACK, lw + 2, cv2.LINE_AA)
        cv2.polylines(img, [pts], False, _TRAJ, lw, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), lw, _TRAJ, -1, cv2.LINE_AA)
        start = tuple(int(v) for v in pts[0])
        cv2.drawMarker(img, start, _TRAJ, cv2.MARKER_TRIANGLE_UP, 16, lw, cv2.LINE_AA)
        _text(img, "start", (start[0] + 10, start[1] + 16), 0.45, _TRAJ, 1, _BLACK)
        if trunk_knots is not None and 0 < trunk_knots < len(pts):
            tk = tuple(int(v) for v in pts[trunk_knots])
            cv2.drawMarker(img, tk, _WHITE, cv2.MARKER_DIAMOND, 14, lw, cv2.LINE_AA)
    for b in sorted(branches, key=lambda b: (b.flown, -b.rank)):  # the flown branch on top
        colour = _branch_colour(branches, b)
        pts = cv.px(np.asarray(b.pos)[:, :2])
        width = lw if b.flown else max(1, lw - 1)
        cv2.polylines(img, [pts], False, _BLACK, width + 2, cv2.LINE_AA)
        cv2.polylines(img, [pts], False, colour, width, cv2.LINE_AA)
        if 0 < b.leaves_knot < len(pts):
            k = tuple(int(v) for v in pts[b.leaves_knot])
            cv2.drawMarker(img, k, _BLACK, cv2.MARKER_DIAMOND, 16, lw + 2, cv2.LINE_AA)
            cv2.drawMarker(img, k, colour, cv2.MARKER_DIAMOND, 16, lw, cv2.LINE_AA)
        _text(img, f"#{b.rank}", tuple(int(v) for v in pts[-1] + [6, -6]), 0.45, colour, 1, _BLACK)
    if target_xyz is not None:
        t = tuple(int(v) for v in cv.px(np.asarray(target_xyz, dtype=np.float64).reshape(-1)[:2])[0])
        cv2.drawMarker(img, t, _BLACK, cv2.MARKER_TILTED_CROSS, 22, lw + 2, cv2.LINE_AA)
        cv2.drawMarker(img, t, _TARGET, cv2.MARKER_TILTED_CROSS, 22, lw, cv2.LINE_AA)
    _scale_bar(img, px_per_m)
    legend = _top_view_legend(trunk_knots is not None, branches, approach_m is not None)
    return _hstack([_titled(img, "Zones, UGV paths and trajectory (top view)",
                            "background: ortho mosaic; grey: unknown"), legend])


def _dashed(img: np.ndarray, a: np.ndarray, b: np.ndarray, colour: tuple[int, int, int], lw: int,
            dash_px: int = 6) -> None:
    """A dashed segment from pixel ``a`` to ``b`` (2,), drawn in place."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(np.linalg.norm(b - a) / dash_px))
    for k in range(0, n, 2):
        p = a + (b - a) * k / n
        q = a + (b - a) * min(k + 1, n) / n
        cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q), colour, lw, cv2.LINE_AA)


def _place_label(img: np.ndarray, text: str, centre: tuple[int, int], radius: int,
                 placed: list[tuple[int, int, int, int]]) -> None:
    """Put ``text`` beside a marker at the first of eight spots not overlapping earlier labels."""
    (tw, th), _ = cv2.getTextSize(text, _FONT, 0.5, 1)
    cx, cy = centre
    d = radius + 3
    spots = [(cx + d, cy - d), (cx + d, cy + d + th), (cx - d - tw, cy - d), (cx - d - tw, cy + d + th),
             (cx - tw // 2, cy - d - 4), (cx - tw // 2, cy + d + th + 4), (cx + d + 2, cy + th // 2),
             (cx - d - tw - 2, cy + th // 2)]
    for x, y in spots:
        box = (x - 2, y - th - 2, x + tw + 2, y + 3)
        if all(box[2] < b[0] or box[0] > b[2] or box[3] < b[1] or box[1] > b[3] for b in placed):
            break
    else:
        x, y = spots[0]
        box = (x - 2, y - th - 2, x + tw + 2, y + 3)
    placed.append(box)
    _text(img, text, (x, y), 0.5, _WHITE, 1, _BLACK)


def _top_view_legend(with_trunk: bool, branches: Sequence[BranchMark] = (), with_approach: bool = False) -> np.ndarray:
    rows = [("line", _REACHABLE, "reachable zone + UGV path"), ("line", _UNREACHABLE, "unreachable zone"),
            ("ring", _SELECTED, "selected zone + its UGV path"), ("cross", _TARGET, "entrance (target)"),
            ("line", _TRAJ, "landing trajectory (knots)"), ("dots", _FLIGHT, "survey flight (frames)")]
    if with_approach:
        rows.append(("ring", _TARGET, "UGV approach distance"))
    if with_trunk:
        rows.append(("diamond", _WHITE, "end of shared trunk (DDTO)"))
    for b in sorted(branches, key=lambda b: b.rank):
        rows.append(("line", _branch_colour(branches, b),
                     f"branch to #{b.rank}" + (" (flown)" if b.flown else "") + f", leaves knot {b.leaves_knot}"))
    img = np.full((40 + 26 * len(rows), 270, 3), 255, np.uint8)
    for k, (kind, colour, label) in enumerate(rows):
        y = 44 + 26 * k
        box = np.array([[8, y - 14], [36, y + 6]])
        cv2.rectangle(img, tuple(box[0]), tuple(box[1]), (70, 70, 70), -1)
        if kind == "line":
            cv2.line(img, (10, y - 4), (34, y - 4), colour, 3, cv2.LINE_AA)
        elif kind == "ring":
            cv2.circle(img, (22, y - 4), 7, colour, 2, cv2.LINE_AA)
        elif kind == "cross":
            cv2.drawMarker(img, (22, y - 4), colour, cv2.MARKER_TILTED_CROSS, 14, 2)
        elif kind == "diamond":
            cv2.drawMarker(img, (22, y - 4), colour, cv2.MARKER_DIAMOND, 12, 2)
        else:
            for x in (14, 22, 30):
                cv2.circle(img, (x, y - 4), 2, colour, -1)
        _text(img, label, (44, y), 0.42)
    return img


# ----------------------------------------------------------------- side view


def terrain_profile(tmap: TraversabilityMap, xy: np.ndarray) -> np.ndarray:
    """Map height (m, world z) under each point of ``xy`` (N, 2); NaN outside or unknown."""
    i, j = tmap.cell_of(np.asarray(xy, dtype=np.float64))
    rows, cols = tmap.shape
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    out = np.full(len(i), np.nan)
    ii, jj = i[inside], j[inside]
    h = tmap.height[ii, jj].astype(np.float64)
    out[inside] = np.where(tmap.known[ii, jj], h, np.nan)
    return out


class _Axes:
    """A plot area with data→pixel mapping, ticks and labels."""

    def __init__(self, img: np.ndarray, box: tuple[int, int, int, int], xlim: tuple[float, float],
                 ylim: tuple[float, float]) -> None:
        self.img, (self.l, self.t, self.r, self.b) = img, box
        self.xlim, self.ylim = xlim, ylim

    def px(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        (x0, x1), (y0, y1) = self.xlim, self.ylim
        u = self.l + (np.asarray(x, float) - x0) / (x1 - x0) * (self.r - self.l)
        v = self.b - (np.asarray(y, float) - y0) / (y1 - y0) * (self.b - self.t)
        return np.round(np.stack([u, v], axis=-1)).astype(np.int32)

    def frame(self, xlabel: str, ylabel: str) -> None:
        img = self.img
        for value in np.arange(np.ceil(self.xlim[0] / (s := _nice_step(self.xlim[1] - self.xlim[0], 8))) * s,
                               self.xlim[1] + 1e-9, s):
            u = int(self.px(value, self.ylim[0])[0])
            cv2.line(img, (u, self.t), (u, self.b), (232, 232, 232), 1)
            _text(img, f"{round(float(value), 6) + 0.0:g}", (u - 10, self.b + 18), 0.42)
        for value in np.arange(np.ceil(self.ylim[0] / (s := _nice_step(self.ylim[1] - self.ylim[0], 6))) * s,
                               self.ylim[1] + 1e-9, s):
            v = int(self.px(self.xlim[0], value)[1])
            cv2.line(img, (self.l, v), (self.r, v), (232, 232, 232), 1)
            _text(img, f"{round(float(value), 6) + 0.0:g}", (self.l - 42, v + 5), 0.42)
        cv2.rectangle(img, (self.l, self.t), (self.r, self.b), _BLACK, 1)
        _text(img, xlabel, ((self.l + self.r) // 2 - 60, self.b + 40), 0.48)
        _text(img, ylabel, (8, self.t - 10), 0.48)


def side_view_figure(
    tmap: TraversabilityMap,
    t_s: np.ndarray,
    pos: np.ndarray,
    *,
    min_clearance_m: float | None = None,
    branches: Sequence[BranchMark] = (),
    size: tuple[int, int] = (900, 380),
) -> np.ndarray:
    """Altitude of the landing trajectory and the terrain under it, against along-track distance.

    ``t_s`` (N,) knot times; ``pos`` (N, 3) world ENU.  The trajectory is resampled to ~0.25 m
    steps so the terrain profile shows what lies between knots.  ``branches``: the DDTO branches
    not flown are drawn against their own along-track distance, each with a diamond where it
    leaves the others.  Subtitle: duration and the smallest height above terrain along the way.
    """
    pos = np.asarray(pos, dtype=np.float64)
    t_s = np.asarray(t_s, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s_knots[-1])
    n = int(np.clip(total / 0.25, 50, 4000))
    s = np.linspace(0.0, max(total, 1e-6), n)
    # Interpolate along time so hovering segments (no horizontal motion) still resample cleanly.
    t_fine = np.interp(s, s_knots, t_s) if total > 1e-6 else np.linspace(t_s[0], t_s[-1], n)
    p = np.stack([np.interp(t_fine, t_s, pos[:, k]) for k in range(3)], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
    ground = terrain_profile(tmap, p[:, :2])
    agl = p[:, 2] - ground
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    ys = [p[:, 2].min(), p[:, 2].max()] + ([np.nanmin(ground), np.nanmax(ground)] if np.isfinite(ground).any() else [])
    tracks = []
    for b in branches:
        bp = np.asarray(b.pos, dtype=np.float64)
        sb = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(bp[:, :2], axis=0), axis=1))])
        tracks.append((b, sb, bp))
        ys += [float(bp[:, 2].min()), float(bp[:, 2].max())]
    y0, y1 = float(min(ys)), float(max(ys))
    span = max(y1 - y0, 2.0)
    x_max = max([s_knots[-1]] + [float(sb[-1]) for _, sb, _ in tracks] + [1.0])
    ax = _Axes(img, (60, 20, w - 20, h - 55), (0.0, x_max), (y0 - 0.1 * span, y1 + 0.12 * span))
    ax.frame("along-track distance (m)", "altitude, world z (m)")
    known = np.isfinite(ground)
    if known.any():
        # Filled terrain, segment by segment so unknown gaps stay empty.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], known.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            top = ax.px(s[a:b], ground[a:b])
            bottom = ax.px(s[a:b][::-1], np.full(b - a, ax.ylim[0]))
            cv2.fillPoly(img, [np.vstack([top, bottom])], (196, 170, 130), cv2.LINE_AA)
            cv2.polylines(img, [top], False, (120, 90, 50), 2, cv2.LINE_AA)
            if min_clearance_m is not None:
                floor = ax.px(s[a:b], ground[a:b] + min_clearance_m)
                for q in range(0, len(floor) - 1, 6):
                    cv2.line(img, tuple(map(int, floor[q])), tuple(map(int, floor[min(q + 3, len(floor) - 1)])),
                             (255, 140, 0), 1, cv2.LINE_AA)
    for b, sb, bp in tracks:
        if b.flown:
            continue
        colour = _branch_colour(branches, b)
        cv2.polylines(img, [ax.px(sb, bp[:, 2])], False, colour, 2, cv2.LINE_AA)
        _text(img, f"#{b.rank}", tuple(int(v) for v in ax.px(sb[-1], bp[-1, 2]) + [4, -6]), 0.42, colour)
    cv2.polylines(img, [ax.px(s, p[:, 2])], False, (20, 90, 220), 2, cv2.LINE_AA)
    for sk, zk in zip(np.interp(t_s, t_fine, s), pos[:, 2], strict=True):
        cv2.circle(img, tuple(int(v) for v in ax.px(sk, zk)), 3, (20, 90, 220), -1, cv2.LINE_AA)
    for b, sb, bp in tracks:  # branch points over every line
        if 0 < b.leaves_knot < len(bp):
            k = tuple(int(v) for v in ax.px(sb[b.leaves_knot], bp[b.leaves_knot, 2]))
            cv2.drawMarker(img, k, _BLACK, cv2.MARKER_DIAMOND, 14, 3, cv2.LINE_AA)
            cv2.drawMarker(img, k, _branch_colour(branches, b), cv2.MARKER_DIAMOND, 14, 1, cv2.LINE_AA)
    end = tuple(int(v) for v in ax.px(s[-1], p[-1, 2]))
    cv2.drawMarker(img, end, (220, 0, 120), cv2.MARKER_STAR, 18, 2, cv2.LINE_AA)
    # Legend (top right).
    lx, ly = w - 260, 34
    n_other = sum(not b.flown for b in branches)
    bottom = ly + 62 + (18 * n_other + 18 if branches else 0)
    cv2.rectangle(img, (lx - 8, ly - 16), (w - 26, bottom), _WHITE, -1)
    cv2.rectangle(img, (lx - 8, ly - 16), (w - 26, bottom), (200, 200, 200), 1)
    yy = ly + 58
    for b in sorted(branches, key=lambda b: b.rank):
        if b.flown:
            continue
        cv2.line(img, (lx, yy - 4), (lx + 24, yy - 4), _branch_colour(branches, b), 2)
        _text(img, f"branch to #{b.rank} (not flown)", (lx + 32, yy), 0.42)
        yy += 18
    if branches:
        cv2.drawMarker(img, (lx + 12, yy - 4), _BLACK, cv2.MARKER_DIAMOND, 12, 1)
        _text(img, "leaves the other branches", (lx + 32, yy), 0.42)
    cv2.line(img, (lx, ly - 4), (lx + 24, ly - 4), (20, 90, 220), 2)
    _text(img, "trajectory altitude", (lx + 32, ly), 0.42)
    cv2.rectangle(img, (lx, ly + 10), (lx + 24, ly + 20), (196, 170, 130), -1)
    _text(img, "terrain (height map)", (lx + 32, ly + 20), 0.42)
    if min_clearance_m is not None:
        cv2.line(img, (lx, ly + 36), (lx + 24, ly + 36), (255, 140, 0), 1)
        _text(img, f"terrain + {min_clearance_m:g} m floor", (lx + 32, ly + 40), 0.42)
    sub = f"duration {t_s[-1] - t_s[0]:.1f} s, ground track {total:.1f} m"
    if np.isfinite(agl).any():
        sub += (f"; height above terrain: start {agl[np.isfinite(agl)][0]:.1f} m, "
                f"min {np.nanmin(agl):.1f} m, end {agl[np.isfinite(agl)][-1]:.1f} m")
    return _titled(img, "Landing trajectory (side view)", sub)
