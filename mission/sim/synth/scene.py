"""Procedural terrain scenes for the synthetic survey generator.

A :class:`SynthScene` is a height field with terrain classes and a lit texture on the DESIGN.md
grid: layers are ``(rows, cols)`` indexed ``[row, col]``, rows along +y (north), cols along +x
(east); cell (i, j) covers x in [x0 + j res, x0 + (j+1) res), y in [y0 + i res, y0 + (i+1) res).
Heights are world ENU z in metres.  Everything is drawn from one ``numpy.random.Generator``
seeded by ``(seed, kind)``, so a scene is a pure function of its arguments.

Kinds: ``culvert`` (a road embankment with a culvert opening at its toe and a drainage ditch),
``vent`` (a ground-level ventilation shaft by a building in a paved yard among structures) and
``field`` (an open field with an open hatch).  Every scene has exactly one opening (class 10):
the hidden-space entrance.  Around it lie paved and soil areas, grass, gravel and rock fields
with real relief, water, vegetation and vehicles.  With ``safe_area=True`` a flat open patch of
paved/soil/grass lies within ~15 m of the entrance with a clear corridor to it; with
``safe_area=False`` everything within ``hazard_radius_m`` of the entrance is a hazard.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from scipy import ndimage

from mission.sim.synth.noise import blob_mask, fbm, smoothstep, speckle, value_noise
from perception.errors import InputError

__all__ = ["SynthScene", "SceneKind", "SCENE_KINDS", "make_scene", "HAZARD_RADIUS_M"]

SceneKind = Literal["culvert", "vent", "field"]
SCENE_KINDS: tuple[str, ...] = ("culvert", "vent", "field")

#: With ``safe_area=False`` no traversable ground is left within this distance of the entrance.
HAZARD_RADIUS_M = 25.0

PAVED, SOIL, GRASS, GRAVEL, ROCK, WATER, VEG, STRUCT, VEHICLE, OPENING = range(1, 11)


@dataclass(frozen=True, eq=False)
class SynthScene:
    """A synthetic terrain on the DESIGN.md grid (see module docstring).

    ``height`` (rows, cols) float32 metres (ENU z); ``class_id`` (rows, cols) uint8 terrain
    class ids; ``albedo`` (rows, cols, 3) uint8 RGB reflectance; ``radiance`` (rows, cols, 3)
    uint8 RGB as the camera sees it (albedo times Lambertian shading with cast shadows from
    ``sun_dir``).  ``entrance_xyz`` (3,) ENU metres is the centroid of the opening's surface
    (class 10 cells), ``entrance_normal`` (3,) the unit direction the opening faces,
    ``entrance_size_m`` (width, height).  ``ground_z`` is the ground level around the entrance.
    """

    kind: str
    seed: int
    x0: float
    y0: float
    res: float
    height: np.ndarray
    class_id: np.ndarray
    albedo: np.ndarray
    radiance: np.ndarray
    entrance_xyz: np.ndarray
    entrance_normal: np.ndarray
    entrance_size_m: tuple[float, float]
    ground_z: float
    sun_dir: np.ndarray
    safe_area: bool
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` world metres."""
        rows, cols = self.shape
        return self.x0, self.x0 + cols * self.res, self.y0, self.y0 + rows * self.res

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (cols,) and y (rows,) of the cell centres."""
        rows, cols = self.shape
        return self.x0 + (np.arange(cols) + 0.5) * self.res, self.y0 + (np.arange(rows) + 0.5) * self.res

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear terrain height (...) at world points ``xy`` (..., 2); NaN outside the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        c = (xy[..., 0] - self.x0) / self.res - 0.5
        r = (xy[..., 1] - self.y0) / self.res - 0.5
        out = ndimage.map_coordinates(self.height, [r.ravel(), c.ravel()], order=1, mode="nearest").reshape(r.shape)
        rows, cols = self.shape
        inside = (c >= -0.5) & (c <= cols - 0.5) & (r >= -0.5) & (r <= rows - 0.5)
        return np.where(inside, out, np.nan)

    def class_at(self, xy: np.ndarray) -> np.ndarray:
        """Class id (...) of the cell holding each world point ``xy`` (..., 2); 0 outside."""
        xy = np.asarray(xy, dtype=np.float64)
        j = np.floor((xy[..., 0] - self.x0) / self.res).astype(int)
        i = np.floor((xy[..., 1] - self.y0) / self.res).astype(int)
        rows, cols = self.shape
        ok = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        out = np.zeros(i.shape, np.uint8)
        out[ok] = self.class_id[i[ok], j[ok]]
        return out


# ------------------------------------------------------------------ construction canvas


class _Canvas:
    """Mutable layers while a scene is laid out; frozen into a :class:`SynthScene` at the end."""

    def __init__(self, rng: np.random.Generator, size_m: tuple[float, float], res: float) -> None:
        self.rng = rng
        self.res = res
        self.cols = int(round(size_m[0] / res))
        self.rows = int(round(size_m[1] / res))
        self.x0 = -self.cols * res / 2
        self.y0 = -self.rows * res / 2
        shape = (self.rows, self.cols)
        self.X = (self.x0 + (np.arange(self.cols, dtype=np.float32) + 0.5) * res)[None, :].repeat(self.rows, 0)
        self.Y = (self.y0 + (np.arange(self.rows, dtype=np.float32) + 0.5) * res)[:, None].repeat(self.cols, 1)
        self.height = np.zeros(shape, np.float32)
        self.cls = np.full(shape, GRASS, np.uint8)
        self.reserved = np.zeros(shape, bool)  # layout features: no hazards, no safe area
        self.protected = np.zeros(shape, bool)  # safe area + access corridor: no hazards
        self.marking = np.zeros(shape, np.float32)  # paint on paved ground (0..1)
        self.joints = np.zeros(shape, np.float32)  # slab joints / seams (0..1, darkens)
        self.tint = np.zeros(shape + (3,), np.float32)  # object colours (vehicles, roofs)
        self.tint_mask = np.zeros(shape, bool)
        self.rock_relief = np.zeros(shape, np.float32)  # height of stamped rocks above the ground

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    def window(self, cx: float, cy: float, radius: float) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray] | None:
        """Slices of the cells within ``radius`` (square) of (cx, cy) and their offsets (m)."""
        j0 = int(np.floor((cx - radius - self.x0) / self.res))
        j1 = int(np.ceil((cx + radius - self.x0) / self.res)) + 1
        i0 = int(np.floor((cy - radius - self.y0) / self.res))
        i1 = int(np.ceil((cy + radius - self.y0) / self.res)) + 1
        j0, i0 = max(j0, 0), max(i0, 0)
        j1, i1 = min(j1, self.cols), min(i1, self.rows)
        if j0 >= j1 or i0 >= i1:
            return None
        sl = (slice(i0, i1), slice(j0, j1))
        return sl, self.X[sl] - np.float32(cx), self.Y[sl] - np.float32(cy)

    def disk(self, cx: float, cy: float, r: float) -> np.ndarray:
        return (self.X - cx) ** 2 + (self.Y - cy) ** 2 < r * r

    def local(self, ox: float, oy: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates (u, v) of every cell in a frame at (ox, oy) rotated by ``angle`` (rad)."""
        c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
        dx, dy = self.X - np.float32(ox), self.Y - np.float32(oy)
        return c * dx + s * dy, -s * dx + c * dy

    def free(self, mask: np.ndarray, margin_m: float = 0.0) -> bool:
        """Whether ``mask`` avoids reserved and protected cells (dilated by ``margin_m``)."""
        blocked = self.reserved | self.protected
        if margin_m > 0:
            k = int(np.ceil(margin_m / self.res))
            blocked = cv2.dilate(blocked.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
        return not np.any(blocked & mask)


def _box(u: np.ndarray, v: np.ndarray, hu: float, hv: float) -> np.ndarray:
    return (np.abs(u) < hu) & (np.abs(v) < hv)


def _rot(dx: np.ndarray, dy: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    return c * dx + s * dy, -s * dx + c * dy


# ------------------------------------------------------------------ objects


def _stamp_vehicle(c: _Canvas, cx: float, cy: float, angle: float, force: bool = False) -> bool:
    """A car-sized box ~4.2 x 1.8 x 1.5 m with a cabin; False if it does not fit (unless ``force``)."""
    rng = c.rng
    length, width = rng.uniform(3.9, 4.6), rng.uniform(1.7, 1.9)
    w = c.window(cx, cy, length)
    if w is None:
        return False
    sl, dx, dy = w
    u, v = _rot(dx, dy, angle)
    body = _box(u, v, length / 2, width / 2)
    if not body.any() or (not force and not c.free(_full(c, sl, body), 0.3)):
        return False
    cabin = _box(u - length * 0.05, v, length * 0.27, width / 2 - 0.12)
    ground = float(np.median(c.height[sl][body]))
    h = np.where(cabin, rng.uniform(1.40, 1.55), rng.uniform(0.85, 1.0)).astype(np.float32)
    c.height[sl] = np.where(body, ground + h, c.height[sl])
    c.cls[sl][body] = VEHICLE
    palette = np.array(
        [[225, 225, 228], [170, 172, 178], [40, 42, 48], [150, 30, 30], [35, 60, 130], [200, 200, 190]], np.float32
    )
    colour = palette[rng.integers(len(palette))]
    windows = cabin & ~_box(u - length * 0.05, v, length * 0.18, width / 2 - 0.3)
    tint = np.where(windows[..., None], np.asarray([30, 35, 45], dtype=np.float32), colour)
    c.tint[sl] = np.where(body[..., None], tint, c.tint[sl])
    c.tint_mask[sl] |= body
    c.reserved[sl] |= body
    return True


def _full(c: _Canvas, sl: tuple[slice, slice], m: np.ndarray) -> np.ndarray:
    out = np.zeros(c.shape, bool)
    out[sl] = m
    return out


def _stamp_bush(c: _Canvas, cx: float, cy: float, radius: float, height: float) -> bool:
    """A bush or tree crown: a lumpy dome ``height`` m above the ground."""
    w = c.window(cx, cy, radius * 1.3)
    if w is None:
        return False
    sl, dx, dy = w
    r = np.sqrt(dx * dx + dy * dy) / radius
    lumps = value_noise(c.rng, r.shape, max(0.5 / c.res, 2.0)) * 0.12
    crown = r < 1.0 + lumps
    if not crown.any() or not c.free(_full(c, sl, crown), 0.2):
        return False
    dome = height * np.sqrt(np.clip(1.0 - (r / (1.0 + lumps)) ** 2, 0, 1)) ** 0.7 * (1 + 0.6 * lumps)
    c.height[sl] = np.where(crown, np.maximum(c.height[sl], c.height[sl] + dome.astype(np.float32) + 0.3), c.height[sl])
    c.cls[sl][crown] = VEG
    c.reserved[sl] |= crown
    return True


def _stamp_rocks(c: _Canvas, region: np.ndarray, density_m2: float) -> None:
    """Rocks 0.2-0.8 m high, 0.3-0.9 m radius, scattered over ``region`` (bool (rows, cols))."""
    rng = c.rng
    idx = np.flatnonzero(region)
    if idx.size == 0:
        return
    n = int(idx.size * c.res * c.res * density_m2)
    for k in rng.choice(idx, size=max(n, 1), replace=idx.size < n):
        i, j = divmod(int(k), c.cols)
        cx, cy = float(c.X[i, j]), float(c.Y[i, j])
        rad, hgt = rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.8)
        w = c.window(cx, cy, rad * 1.5)
        if w is None:
            continue
        sl, dx, dy = w
        u, v = _rot(dx, dy, rng.uniform(0, np.pi))
        r = np.sqrt((u / rad) ** 2 + (v / (rad * rng.uniform(0.6, 1.0))) ** 2)
        bump = (hgt * np.clip(1 - r * r, 0, 1) ** 0.6).astype(np.float32)
        bump *= 1 + 0.25 * value_noise(rng, bump.shape, max(0.25 / c.res, 1.5))
        bump = np.maximum(bump, 0) * region[sl]
        c.rock_relief[sl] = np.maximum(c.rock_relief[sl], bump)


def _pond(c: _Canvas, cx: float, cy: float, rx: float, ry: float) -> bool:
    w = c.window(cx, cy, max(rx, ry) * 1.6 + 1.5)
    if w is None:
        return False
    sl, dx, dy = w
    ang = c.rng.uniform(0, np.pi)
    water = blob_mask(c.rng, dx, dy, rx, ry, ang)
    bank = ndimage.binary_dilation(water, iterations=int(round(1.2 / c.res)))
    if not water.any() or not c.free(_full(c, sl, bank), 0.3):
        return False
    level = float(c.height[sl][water].min()) - c.rng.uniform(0.25, 0.4)
    dist = ndimage.distance_transform_edt(~water) * c.res
    lowering = (1.0 - smoothstep(0.0, 1.2, dist)) * 0.2
    c.height[sl] = np.where(water, level, c.height[sl] - lowering.astype(np.float32) * bank)
    c.cls[sl][water] = WATER
    c.cls[sl][bank & ~water & (c.cls[sl] == GRASS)] = SOIL
    c.reserved[sl] |= bank
    return True


def _patch(c: _Canvas, cx: float, cy: float, rx: float, ry: float, cls: int) -> np.ndarray | None:
    """An irregular region of class ``cls`` (gravel or rock field); returns its full mask."""
    w = c.window(cx, cy, max(rx, ry) * 1.6)
    if w is None:
        return None
    sl, dx, dy = w
    m = blob_mask(c.rng, dx, dy, rx, ry, c.rng.uniform(0, np.pi), wobble=0.5)
    full = _full(c, sl, m)
    if not m.any() or not c.free(full, 0.5):
        return None
    c.cls[full] = cls
    c.reserved |= full
    if cls == GRAVEL:
        c.height[sl] += np.where(m, 0.03 * value_noise(c.rng, m.shape, max(0.3 / c.res, 1.5)) + 0.04, 0).astype(
            np.float32
        )
    return full


# ------------------------------------------------------------------ layouts per kind


@dataclass
class _Entrance:
    xy: tuple[float, float]
    normal: tuple[float, float, float]
    size: tuple[float, float]
    approach: float  # direction (rad, ENU from +x) in which the safe area may lie
    approach_spread: float  # half-width of that sector (rad)


def _road_markings(u: np.ndarray, v: np.ndarray, half_width: float) -> np.ndarray:
    edge = (np.abs(np.abs(v) - (half_width - 0.35)) < 0.08).astype(np.float32)
    centre = ((np.abs(v) < 0.07) & (np.mod(u, 9.0) < 3.0)).astype(np.float32)
    return np.maximum(edge, centre)


def _layout_culvert(c: _Canvas, ex: float, ey: float, safe: bool) -> _Entrance:
    rng = c.rng
    phi = rng.uniform(0, 2 * np.pi)  # v axis (into the embankment) direction
    u, v = c.local(ex, ey, phi - np.pi / 2)  # u along the embankment, v into it
    H = rng.uniform(2.6, 3.6)
    run = H / np.tan(np.radians(rng.uniform(29, 35)))
    top = rng.uniform(9.0, 11.0)
    far = 2 * run + top
    prof = H * np.clip(np.minimum(v, far - v) / run, 0, 1)
    prof = cv2.GaussianBlur(prof, (0, 0), 0.25 / c.res)
    c.height += prof
    body = (v > -0.2) & (v < far + 0.2)
    c.reserved |= (v > -1.0) & (v < far + 1.0)
    c.cls[body] = GRASS
    road_hw = top / 2 - 1.0
    vc = run + top / 2
    on_top = np.abs(v - vc) < top / 2
    c.cls[on_top] = GRAVEL  # shoulders (ballast when no safe area)
    if safe:
        road = np.abs(v - vc) < road_hw
        c.cls[road] = PAVED
        c.marking = np.maximum(c.marking, _road_markings(u, v - vc, road_hw) * road)
    # the culvert: a dark recess through the toe of the face, concrete wing walls and headwall
    w_open = rng.uniform(1.4, 2.0)
    h_open = rng.uniform(1.1, 1.5)
    floor = -0.15
    depth = run * min(1.0, (h_open + 0.35) / H) + 0.4
    hole = (np.abs(u) < w_open / 2) & (v > -0.35) & (v < depth)
    wing = (np.abs(u) < w_open / 2 + 0.35) & (v > -0.35) & (v < depth + 0.4) & ~hole
    base = c.height - prof
    c.height[hole] = base[hole] + floor
    c.height[wing] = np.maximum(c.height[wing], base[wing] + np.minimum(prof[wing] + 0.25, h_open + 0.35))
    c.cls[hole] = OPENING
    c.cls[wing] = STRUCT
    # drainage ditch along the toe, leaving the apron in front of the culvert dry
    side = rng.choice([-1.0, 1.0])
    ditch = (side * u > 3.5) & (v > -2.6) & (v < -0.9)
    level = base[ditch].min() - 0.35 if ditch.any() else -0.35
    dist = ndimage.distance_transform_edt(~ditch) * c.res
    bank = (dist < 1.0) & ~ditch & (v < -0.2)
    c.height -= ((1.0 - smoothstep(0.0, 1.0, dist)) * 0.2 * bank).astype(np.float32)
    c.height[ditch] = level
    c.cls[ditch] = WATER
    c.cls[bank & (c.cls == GRASS)] = SOIL
    c.reserved |= ditch | bank
    apron = (np.abs(u) < 2.2) & (v > -2.8) & (v <= -0.35)
    c.cls[apron] = SOIL
    c.reserved |= apron
    # parked vehicles on the road
    if safe:
        for _ in range(rng.integers(1, 3)):
            uu = rng.uniform(6, 25) * rng.choice([-1.0, 1.0])
            vv = vc + rng.choice([-1.0, 1.0]) * road_hw / 2
            a = phi - np.pi / 2
            x = ex + np.cos(a) * uu - np.sin(a) * vv
            y = ey + np.sin(a) * uu + np.cos(a) * vv
            _stamp_vehicle(c, x, y, a, force=True)
    normal = (-np.cos(phi), -np.sin(phi), 0.0)
    return _Entrance((ex, ey), normal, (w_open, h_open), phi + np.pi, np.radians(55))


def _layout_vent(c: _Canvas, ex: float, ey: float, safe: bool) -> _Entrance:
    rng = c.rng
    phi = rng.uniform(0, 2 * np.pi)
    u, v = c.local(ex, ey, phi)
    yard = _box(u - rng.uniform(-3, 3), v - 4.0, rng.uniform(15, 20), rng.uniform(12, 16))
    c.cls[yard] = PAVED
    c.joints = np.maximum(
        c.joints, ((np.abs(np.mod(u, 4.0) - 2.0) > 1.93) | (np.abs(np.mod(v, 4.0) - 2.0) > 1.93)) * yard
    )
    # the main building: its wall 0.8-1.5 m behind the vent (v < 0 side)
    gap = rng.uniform(0.8, 1.5)
    bw, bd = rng.uniform(10, 16), rng.uniform(7, 10)
    buildings = [(rng.uniform(-3, 3), -(gap + bd / 2), bw, bd)]
    for _ in range(rng.integers(2, 5)):
        ang = rng.uniform(np.pi * 0.9, np.pi * 2.1)  # behind and to the sides, not on the approach side
        dist = rng.uniform(14, 26)
        buildings.append((np.cos(ang) * dist, np.sin(ang) * dist, rng.uniform(6, 14), rng.uniform(5, 10)))
    for bu, bv, w, d in buildings:
        fp = _box(u - bu, v - bv, w / 2, d / 2)
        if np.any(fp & c.reserved):
            continue
        ground = float(np.median(c.height[fp])) if fp.any() else 0.0
        h = rng.uniform(3.0, 5.5)
        parapet = fp & ~_box(u - bu, v - bv, w / 2 - 0.35, d / 2 - 0.35)
        roof = np.full(c.shape, ground + h, np.float32) + 0.35 * parapet
        for _ in range(rng.integers(1, 4)):  # HVAC units and roof vents (structure)
            hu, hv = rng.uniform(-w / 2 + 1.5, w / 2 - 1.5), rng.uniform(-d / 2 + 1.5, d / 2 - 1.5)
            unit = _box(u - bu - hu, v - bv - hv, rng.uniform(0.5, 1.1), rng.uniform(0.5, 1.1))
            roof += (unit & fp) * np.float32(rng.uniform(0.6, 1.2))
        c.height[fp] = roof[fp]
        c.cls[fp] = STRUCT
        grey = rng.uniform(120, 190)
        c.tint[fp] = np.asarray([grey, grey * rng.uniform(0.95, 1.02), grey * rng.uniform(0.9, 1.0)], dtype=np.float32)
        c.tint_mask |= fp
        c.joints = np.maximum(c.joints, parapet * 0.6)
        c.reserved |= _box(u - bu, v - bv, w / 2 + 0.5, d / 2 + 0.5)
    # the vent: a grated shaft in the ground with a metal frame
    s = rng.uniform(1.1, 1.5)
    shaft = _box(u, v, s / 2, s / 2)
    c.height[shaft] = c.height[shaft] - np.float32(rng.uniform(0.5, 0.9))
    c.cls[shaft] = OPENING
    grille = (np.abs(np.mod(u, 0.25) - 0.125) < 0.035).astype(np.float32)
    c.marking = np.maximum(c.marking, grille * shaft * 0.5)
    c.reserved |= _box(u, v, s / 2 + 0.6, s / 2 + 0.6)
    if safe:
        for _ in range(rng.integers(1, 3)):
            ang = phi + rng.uniform(np.pi * 1.1, np.pi * 1.9)
            d = rng.uniform(10, 18)
            _stamp_vehicle(c, ex + np.cos(ang) * d, ey + np.sin(ang) * d, phi + rng.uniform(-0.2, 0.2))
    return _Entrance((ex, ey), (0.0, 0.0, 1.0), (s, s), phi + np.pi / 2, np.radians(60))


def _layout_field(c: _Canvas, ex: float, ey: float, safe: bool) -> _Entrance:
    rng = c.rng
    phi = rng.uniform(0, 2 * np.pi)
    u, v = c.local(ex, ey, phi)
    # a dirt track curving past the hatch
    off = rng.uniform(3.5, 6.0) * rng.choice([-1.0, 1.0])
    curve = 0.015 * rng.uniform(-1, 1) * u * u
    track_v = v - off - curve
    track = np.abs(track_v) < 1.6
    c.cls[track] = SOIL
    ruts = (np.abs(np.abs(track_v) - 0.8) < 0.18).astype(np.float32)
    c.height -= (0.03 * ruts * track).astype(np.float32)
    c.joints = np.maximum(c.joints, 0.5 * ruts * track)
    # the hatch: a raised concrete collar around an open square shaft
    s = rng.uniform(0.9, 1.2)
    collar = _box(u, v, s / 2 + 0.3, s / 2 + 0.3)
    shaft = _box(u, v, s / 2, s / 2)
    ground = float(np.median(c.height[collar]))
    c.height[collar] = ground + 0.12
    c.height[shaft] = ground - 1.2
    c.cls[collar] = STRUCT
    c.cls[shaft] = OPENING
    c.tint[collar] = np.asarray([175, 172, 165], dtype=np.float32)
    c.tint_mask |= collar & ~shaft
    lid = _box(u - (s + 0.6), v, s / 2 + 0.05, s / 2 + 0.05)  # the opened lid lying beside it
    c.height[lid] = ground + 0.05
    c.cls[lid] = STRUCT
    c.tint[lid] = np.asarray([85, 80, 75], dtype=np.float32)
    c.tint_mask |= lid
    c.joints = np.maximum(c.joints, lid * (np.abs(np.mod(u + v, 0.3) - 0.15) < 0.04))
    c.reserved |= _box(u - s / 2, v, s + 1.0, s / 2 + 0.8)
    return _Entrance((ex, ey), (0.0, 0.0, 1.0), (s, s), rng.uniform(0, 2 * np.pi), np.pi)


_LAYOUTS: dict[str, Callable[[_Canvas, float, float, bool], _Entrance]] = {
    "culvert": _layout_culvert,
    "vent": _layout_vent,
    "field": _layout_field,
}


# ------------------------------------------------------------------ safe area and hazards


def _place_safe_area(c: _Canvas, ent: _Entrance) -> dict[str, Any]:
    """A flat open disk 4.5-6 m in radius, 7-11 m from the entrance, with a corridor to it."""
    rng = c.rng
    ex, ey = ent.xy
    for attempt in range(200):
        spread = ent.approach_spread * (1 + attempt / 100)
        ang = ent.approach + rng.uniform(-spread, spread)
        d = rng.uniform(7.0, 11.0) + attempt / 50
        r = rng.uniform(4.5, 6.0) if attempt < 100 else 4.0
        sx, sy = ex + np.cos(ang) * d, ey + np.sin(ang) * d
        disk = c.disk(sx, sy, r)
        if not np.any(disk & c.reserved) and disk.sum() * c.res**2 > 0.9 * np.pi * r * r:
            break
    else:
        raise InputError(f"scene {ent}: no room for a safe area near the entrance")
    # corridor from the safe area towards the entrance apron (stops 1.5 m short of the opening)
    ax, ay = ex + ent.normal[0] * 1.5, ey + ent.normal[1] * 1.5
    if ent.normal[2] > 0.5:  # openings in the ground: approach from the safe-area side
        ax, ay = ex + np.cos(ang) * 1.6, ey + np.sin(ang) * 1.6
    seg = np.array([sx - ax, sy - ay], np.float32)
    L = float(np.hypot(*seg))
    t = np.clip(((c.X - ax) * seg[0] + (c.Y - ay) * seg[1]) / (L * L), 0, 1)
    dist = np.hypot(c.X - ax - t * seg[0], c.Y - ay - t * seg[1])
    corridor = (dist < 1.5) & ~c.reserved
    c.protected |= c.disk(sx, sy, r + 1.0) | corridor
    return {"centre_xy": [float(sx), float(sy)], "radius_m": float(r)}


def _scatter(c: _Canvas, ex: float, ey: float, size_m: tuple[float, float], safe: bool) -> dict[str, int]:
    """Gravel and rock fields, ponds, bushes/trees and vehicles over the whole scene."""
    rng = c.rng
    area = size_m[0] * size_m[1]
    counts = {"gravel": 0, "rock": 0, "water": 0, "vegetation": 0, "vehicle": 0}

    def position(near: bool) -> tuple[float, float]:
        if near:
            a, d = rng.uniform(0, 2 * np.pi), rng.uniform(6.0, HAZARD_RADIUS_M)
            return ex + np.cos(a) * d, ey + np.sin(a) * d
        return rng.uniform(c.x0, c.x0 + c.cols * c.res), rng.uniform(c.y0, c.y0 + c.rows * c.res)

    rock_regions = np.zeros(c.shape, bool)
    for kind, per_km2, near_n in (("rock", 900, 3), ("gravel", 700, 2), ("water", 350, 1)):
        n = max(int(area * per_km2 / 1e6), near_n + 1)
        for k in range(n * 3):
            if counts[kind] >= n:
                break
            x, y = position(k < near_n * 3 and counts[kind] < near_n)
            if kind == "water":
                ok = _pond(c, x, y, rng.uniform(2.5, 6.0), rng.uniform(1.8, 4.0))
            else:
                m = _patch(c, x, y, rng.uniform(3.0, 7.0), rng.uniform(2.5, 5.0), ROCK if kind == "rock" else GRAVEL)
                ok = m is not None
                if ok and kind == "rock":
                    rock_regions |= m
            counts[kind] += int(ok)
    _stamp_rocks(c, rock_regions, 0.45)
    n_veg = max(int(area * 6000 / 1e6), 6)
    for k in range(n_veg * 3):
        if counts["vegetation"] >= n_veg:
            break
        x, y = position(k < 30)
        tree = rng.random() < 0.35
        r = rng.uniform(1.8, 3.2) if tree else rng.uniform(0.7, 1.6)
        h = rng.uniform(2.8, 4.0) if tree else rng.uniform(0.8, 1.8)
        counts["vegetation"] += int(_stamp_bush(c, x, y, r, h))
        if not tree and rng.random() < 0.4:  # shrub clusters
            for _ in range(rng.integers(1, 4)):
                _stamp_bush(
                    c, x + rng.normal(0, 1.5), y + rng.normal(0, 1.5), rng.uniform(0.5, 1.1), rng.uniform(0.7, 1.4)
                )
    if safe:
        n_cars = max(int(area * 500 / 1e6), 2)
        for k in range(n_cars * 8):
            if counts["vehicle"] >= n_cars:
                break
            x, y = position(k < 6)
            i, j = int((y - c.y0) / c.res), int((x - c.x0) / c.res)
            on_hard = 0 <= i < c.rows and 0 <= j < c.cols and c.cls[i, j] in (PAVED, SOIL)
            if k < n_cars * 4 and not on_hard:  # park on paved or soil ground first
                continue
            counts["vehicle"] += int(_stamp_vehicle(c, x, y, rng.uniform(0, np.pi)))
    return counts


def _remove_safe_ground(c: _Canvas, ex: float, ey: float, radius: float) -> None:
    """Turn every traversable-looking cell within ``radius`` of the entrance into a hazard."""
    rng = c.rng
    gy, gx = np.gradient(c.height, c.res)
    flat = np.hypot(gx, gy) < np.tan(np.radians(25))
    ragged = radius + 3.0 + 3.0 * np.clip(fbm(rng, c.shape, 6.0 / c.res, 2), -1, 1)  # never inside ``radius``
    region = (np.hypot(c.X - ex, c.Y - ey) < ragged) & np.isin(c.cls, (PAVED, SOIL, GRASS)) & flat
    n = fbm(rng, c.shape, 7.0 / c.res, 3)
    lo, hi = np.quantile(n[region], [0.25, 0.7]) if region.any() else (0, 0)
    water = region & (n < lo)
    veg = region & (n > hi)
    rocks = region & ~water & ~veg
    lab, nlab = ndimage.label(water)
    if nlab:
        mins = ndimage.minimum(c.height, lab, index=np.arange(1, nlab + 1))
        c.height[water] = np.asarray(mins, np.float32)[lab[water] - 1] - 0.3
    c.cls[water] = WATER
    canopy = (1.2 + 0.8 * fbm(rng, c.shape, 1.5 / c.res, 3)).clip(0.5, 2.5)
    c.height[veg] += canopy[veg]
    c.cls[veg] = VEG
    c.cls[rocks] = ROCK
    _stamp_rocks(c, rocks, 0.9)


# ------------------------------------------------------------------ texture and light


_CLASS_COLOURS: dict[
    int, tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float]]
] = {
    # class: (colour a, colour b, (low, mid, high, speckle) modulation amplitudes)
    PAVED: ((92, 93, 96), (118, 116, 110), (0.07, 0.05, 0.08, 0.16)),
    SOIL: ((122, 94, 66), (156, 126, 90), (0.10, 0.10, 0.12, 0.12)),
    GRASS: ((66, 104, 42), (112, 132, 62), (0.14, 0.12, 0.16, 0.18)),
    GRAVEL: ((146, 141, 132), (176, 166, 146), (0.05, 0.08, 0.16, 0.30)),
    ROCK: ((118, 106, 90), (142, 130, 112), (0.08, 0.10, 0.14, 0.20)),
    WATER: ((38, 58, 68), (50, 72, 78), (0.05, 0.03, 0.02, 0.02)),
    VEG: ((38, 70, 32), (66, 98, 44), (0.10, 0.18, 0.28, 0.18)),
    STRUCT: ((150, 148, 144), (172, 168, 160), (0.04, 0.05, 0.06, 0.10)),
    VEHICLE: ((180, 180, 180), (180, 180, 180), (0.01, 0.01, 0.02, 0.03)),
    OPENING: ((16, 16, 18), (24, 23, 22), (0.10, 0.10, 0.15, 0.15)),
}


def _albedo(c: _Canvas) -> np.ndarray:
    """Per-class procedural texture (rows, cols, 3) uint8 with multi-octave detail and speckle."""
    rng, r = c.rng, c.res
    shape = c.shape
    n_lo = fbm(rng, shape, 10.0 / r, 3)
    n_mix = smoothstep(-0.8, 0.8, fbm(rng, shape, 4.0 / r, 3))
    n_mid = fbm(rng, shape, 1.2 / r, 3)
    n_hi = fbm(rng, shape, max(0.35 / r, 1.5), 2)
    sp = speckle(rng, shape)
    sp_rgb = (rng.uniform(-1, 1, shape + (3,)) * 0.04).astype(np.float32)
    out = np.zeros(shape + (3,), np.float32)
    for cls, (ca, cb, (a_lo, a_mid, a_hi, a_sp)) in _CLASS_COLOURS.items():
        m = c.cls == cls
        if not m.any():
            continue
        mix = n_mix[m][:, None]
        base = np.asarray(ca, dtype=np.float32) * (1 - mix) + np.asarray(cb, dtype=np.float32) * mix
        mod = 1 + a_lo * n_lo[m] + a_mid * n_mid[m] + a_hi * n_hi[m] + a_sp * sp[m]
        out[m] = base * mod[:, None] * (1 + sp_rgb[m])
    rocky = c.rock_relief > 0.03
    if rocky.any():  # the rocks themselves: grey, craggy
        g = (132 + 28 * n_mix[rocky]) * (1 + 0.18 * n_hi[rocky] + 0.15 * sp[rocky])
        out[rocky] = g[:, None] * np.asarray([1.0, 0.98, 0.95], dtype=np.float32)
    t = c.tint_mask
    if t.any():
        out[t] = c.tint[t] * (1 + 0.04 * n_hi[t] + 0.06 * sp[t])[:, None]
    paint = c.marking > 0
    if paint.any():
        w = c.marking[paint][:, None]
        white = np.asarray([228, 226, 218], dtype=np.float32) * (1 + 0.05 * sp[paint])[:, None]
        shaft = c.cls[paint] == OPENING
        paint_col = np.where(shaft[:, None], np.asarray([70, 70, 72], dtype=np.float32), white)
        out[paint] = out[paint] * (1 - w) + paint_col * w
    out *= (1 - 0.45 * c.joints)[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def _sun(rng: np.random.Generator) -> np.ndarray:
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(40, 62))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _shading(height: np.ndarray, res: float, sun: np.ndarray, ambient: float = 0.38) -> np.ndarray:
    """Lambertian shading with cast shadows (rows, cols) float32, 1.0 on flat sunlit ground."""
    gy, gx = np.gradient(height.astype(np.float32), res)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    lam = np.clip(n @ sun.astype(np.float32), 0, None)
    # shadow: march towards the sun and compare with the ray's height
    rows, cols = height.shape
    jj, ii = np.meshgrid(np.arange(cols, dtype=np.float32), np.arange(rows, dtype=np.float32))
    horiz = np.hypot(sun[0], sun[1])
    dirx, diry, rise = sun[0] / horiz, sun[1] / horiz, sun[2] / horiz
    lit: np.ndarray = np.ones_like(height, dtype=np.float32)  # cv2 below returns a generic MatLike
    span = float(height.max() - np.median(height)) / rise + 1.0
    step = 1.5
    for k in np.arange(step, span / res + step, step):
        h = cv2.remap(
            height,
            jj + np.float32(dirx * k),
            ii + np.float32(diry * k),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        lit = np.minimum(lit, np.clip((height + 0.02 + rise * k * res - h) / 0.05, 0, 1))
    lit = cv2.GaussianBlur(lit, (0, 0), 0.8)
    return (ambient + (1 - ambient) * lam * lit) / (ambient + (1 - ambient) * sun[2])


# ------------------------------------------------------------------ entry point


def make_scene(
    kind: SceneKind,
    seed: int,
    size_m: tuple[float, float] = (80.0, 60.0),
    res_m: float = 0.1,
    safe_area: bool = True,
) -> SynthScene:
    """Generate a scene of ``kind`` (``size_m`` = (east, north) extent centred on the origin).

    Deterministic: the same arguments give identical arrays.  Raises :class:`InputError` for an
    unknown kind, a non-positive resolution or a scene too small to hold the layout.
    """
    if kind not in _LAYOUTS:
        raise InputError(f"scene kind {kind!r} unknown; choose one of {', '.join(SCENE_KINDS)}")
    if not (0.02 <= res_m <= 0.5):
        raise InputError(f"scene resolution res_m={res_m} outside [0.02, 0.5] m")
    if min(size_m) < 40.0 or max(size_m) > 400.0:
        raise InputError(f"scene size {size_m} m: each side must be within [40, 400] m")
    if int(seed) < 0:
        raise InputError(f"seed must be non-negative, got {seed}")
    rng = np.random.default_rng([int(seed), SCENE_KINDS.index(kind), int(bool(safe_area))])
    c = _Canvas(rng, (float(size_m[0]), float(size_m[1])), float(res_m))

    # gently rolling ground with micro relief, grass with soil patches
    c.height[:] = 0.35 * fbm(rng, c.shape, 30.0 / c.res, 2) + 0.06 * fbm(rng, c.shape, 6.0 / c.res, 2)
    c.height += 0.006 * fbm(rng, c.shape, max(0.4 / c.res, 1.5), 2)
    lim = min(5.0, 0.08 * min(size_m))
    ex, ey = rng.uniform(-lim, lim, 2)
    ground_z = float(c.height[int((ey - c.y0) / c.res), int((ex - c.x0) / c.res)])
    c.height -= np.float32(ground_z)
    soil = fbm(rng, c.shape, 14.0 / c.res, 3) > 0.75
    c.cls[soil] = SOIL

    ent = _LAYOUTS[kind](c, float(ex), float(ey), safe_area)
    safe_info = _place_safe_area(c, ent) if safe_area else None
    counts = _scatter(c, float(ex), float(ey), size_m, safe_area)
    if not safe_area:
        _remove_safe_ground(c, float(ex), float(ey), HAZARD_RADIUS_M)
    c.height += c.rock_relief
    c.cls[(c.rock_relief > 0.03) & (c.cls != ROCK) & ~np.isin(c.cls, (STRUCT, VEHICLE, OPENING, WATER))] = ROCK

    albedo = _albedo(c)
    sun = _sun(rng)
    shade = _shading(c.height, c.res, sun)
    radiance = np.clip(albedo.astype(np.float32) * shade[..., None], 0, 255).astype(np.uint8)

    opening = c.cls == OPENING
    exyz = np.array([c.X[opening].mean(), c.Y[opening].mean(), c.height[opening].mean()], np.float64)
    params: dict[str, Any] = {
        "kind": kind,
        "seed": int(seed),
        "size_m": [float(size_m[0]), float(size_m[1])],
        "res_m": float(res_m),
        "safe_area": safe_info,
        "hazard_radius_m": None if safe_area else HAZARD_RADIUS_M,
        "features": counts,
        "sun_dir_enu": sun.tolist(),
        "entrance_mouth_xy": [float(ex), float(ey)],
    }
    return SynthScene(
        kind=kind,
        seed=int(seed),
        x0=float(c.x0),
        y0=float(c.y0),
        res=float(c.res),
        height=c.height,
        class_id=c.cls,
        albedo=albedo,
        radiance=radiance,
        entrance_xyz=exyz,
        entrance_normal=np.asarray(ent.normal, np.float64),
        entrance_size_m=(float(ent.size[0]), float(ent.size[1])),
        ground_z=0.0,
        sun_dir=sun,
        safe_area=bool(safe_area),
        params=params,
    )
