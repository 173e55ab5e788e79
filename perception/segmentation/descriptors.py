"""Per-region colour/texture descriptors for the terrain classifier.

For every label id of a region map the descriptor holds (in this order, ``N_FEATURES`` total):
Lab mean (3) and std (3) (L in 0..100, a/b in -128..127), the share of pixels in 8 log-spaced
gradient-magnitude bins, the 10-bin uniform LBP histogram (P=8, R=1), the mean local std of L
in a 5x5 window, and the region's log area share; then texture at coarser scales and shape
(``N_TEXTURE_FEATURES``): the 10-bin uniform LBP histogram at R=2, the mean band energy
|L - blur(L)| at Gaussian sigmas 1, 2 and 4 px, the mean structure-tensor coherence (straight
edges of roads, roofs and cars versus isotropic grass and gravel), the region's fill of its
bounding box and its elongation (log ratio of the principal axes); then ``N_HEIGHT_FEATURES`` height cues
(:mod:`~perception.segmentation.height_cues`, metres): mean and std of the height above the
local ground, the shares above 0.3 m and 1 m, mean depth below the local closing and the share
below 0.3 m, mean local z roughness, and the share of the region's pixels that had depth.  The
last is 0 (and the other height cues 0) when no metric reconstruction is given, so one model
serves both cases.  Everything is computed on the image as given (the processed resolution),
vectorised with ``bincount``.
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.feature import local_binary_pattern

from perception.errors import InputError
from perception.segmentation.height_cues import HeightCues

__all__ = ["N_FEATURES", "N_COLOUR_FEATURES", "N_TEXTURE_FEATURES", "LEGACY_COLUMNS", "N_HEIGHT_FEATURES",
           "region_descriptors", "region_patches", "drop_height"]

_GRAD_EDGES = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])  # Sobel magnitude of L (0..100 scale)
N_TEXTURE_FEATURES = 10 + 3 + 1 + 2
N_COLOUR_FEATURES = 3 + 3 + (len(_GRAD_EDGES) + 1) + 10 + 1 + 1 + N_TEXTURE_FEATURES
N_HEIGHT_FEATURES = 8
N_FEATURES = N_COLOUR_FEATURES + N_HEIGHT_FEATURES
#: Columns of the descriptor that models made before the texture/shape block was added read (34).
LEGACY_COLUMNS = np.r_[0:N_COLOUR_FEATURES - N_TEXTURE_FEATURES, N_COLOUR_FEATURES:N_FEATURES]


def drop_height(feats: np.ndarray) -> np.ndarray:
    """A copy of descriptors (K, N_FEATURES) as if no reconstruction had been given."""
    out = np.array(feats, np.float32, copy=True)
    out[:, N_COLOUR_FEATURES:] = 0.0
    return out


def _height_features(cues: HeightCues | None, inv: np.ndarray, sel: np.ndarray, k: int) -> np.ndarray:
    """(k, N_HEIGHT_FEATURES) region statistics of ``cues`` over the pixels with depth."""
    if cues is None:
        return np.zeros((k, N_HEIGHT_FEATURES), np.float64)
    ok = cues.valid.reshape(-1)[sel].astype(np.float64)
    n = np.bincount(inv, ok, k)
    nn = np.maximum(n, 1.0)
    above = np.minimum(cues.above.reshape(-1)[sel].astype(np.float64), 10.0)
    below = np.minimum(cues.below.reshape(-1)[sel].astype(np.float64), 5.0)
    rough = np.minimum(cues.rough.reshape(-1)[sel].astype(np.float64), 5.0)

    def mean(x: np.ndarray) -> np.ndarray:
        return np.bincount(inv, x * ok, k) / nn

    m_above = mean(above)
    sd_above = np.sqrt(np.maximum(mean(above * above) - m_above ** 2, 0))
    cols = [m_above, sd_above, mean((above > 0.3).astype(np.float64)), mean((above > 1.0).astype(np.float64)),
            mean(below), mean((below > 0.3).astype(np.float64)), mean(rough),
            n / np.maximum(np.bincount(inv, minlength=k), 1)]
    return np.column_stack(cols)


def _texture_shape(L: np.ndarray, labels: np.ndarray, inv: np.ndarray, sel: np.ndarray, k: int, cnt: np.ndarray
                   ) -> np.ndarray:
    """(k, N_TEXTURE_FEATURES): LBP at R=2, band energies, coherence, bounding-box fill, elongation."""
    lbp2 = local_binary_pattern(np.clip(L * 2.55, 0, 255).astype(np.uint8), 8, 2, "uniform").astype(np.int64)
    lbp_h = np.bincount(inv * 10 + lbp2.reshape(-1)[sel], minlength=k * 10).reshape(k, 10) / cnt[:, None]
    bands = [np.bincount(inv, np.abs(L - cv2.GaussianBlur(L, (0, 0), s)).reshape(-1)[sel], k) / cnt
             for s in (1.0, 2.0, 4.0)]
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    jxx, jyy, jxy = (cv2.GaussianBlur(a, (0, 0), 2.0) for a in (gx * gx, gy * gy, gx * gy))
    coh = np.sqrt((jxx - jyy) ** 2 + 4 * jxy ** 2) / (jxx + jyy + 1e-3)
    coherence = np.bincount(inv, coh.reshape(-1)[sel], k) / cnt
    h, w = labels.shape
    yy, xx = np.divmod(np.flatnonzero(sel), w)
    yy, xx = yy.astype(np.float64), xx.astype(np.float64)
    my, mx = np.bincount(inv, yy, k) / cnt, np.bincount(inv, xx, k) / cnt
    cyy = np.bincount(inv, yy * yy, k) / cnt - my ** 2
    cxx = np.bincount(inv, xx * xx, k) / cnt - mx ** 2
    cxy = np.bincount(inv, xx * yy, k) / cnt - mx * my
    tr, det = cxx + cyy, cxx * cyy - cxy ** 2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    elong = 0.5 * np.log((tr / 2 + disc + 0.1) / (np.maximum(tr / 2 - disc, 0) + 0.1))
    y0, y1 = np.full(k, h, np.float64), np.zeros(k)
    x0, x1 = np.full(k, w, np.float64), np.zeros(k)
    np.minimum.at(y0, inv, yy)
    np.maximum.at(y1, inv, yy)
    np.minimum.at(x0, inv, xx)
    np.maximum.at(x1, inv, xx)
    fill = cnt / ((y1 - y0 + 1) * (x1 - x0 + 1))
    return np.column_stack([lbp_h, *bands, coherence, fill, elong])


def region_descriptors(image: np.ndarray, labels: np.ndarray, cues: HeightCues | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Ids (K,) of the labels >= 0 in ``labels`` (h, w) and their descriptors (K, N_FEATURES) float32.

    ``image`` (h, w, 3) uint8 RGB; ``cues`` the frame's height cues at the same size, if any.
    """
    if image.shape[:2] != labels.shape or image.ndim != 3 or image.dtype != np.uint8:
        raise InputError(f"descriptors: image {image.shape} {image.dtype} does not match labels {labels.shape}")
    if cues is not None and cues.above.shape != labels.shape:
        raise InputError(f"descriptors: height cues {cues.above.shape} do not match labels {labels.shape}")
    flat = labels.reshape(-1)
    sel = flat >= 0
    ids, inv = np.unique(flat[sel], return_inverse=True)
    k = len(ids)
    if k == 0:
        return ids.astype(np.int64), np.zeros((0, N_FEATURES), np.float32)
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= 100.0 / 255.0
    lab[..., 1:] -= 128.0
    L = lab[..., 0]
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    grad_bin = np.digitize(np.hypot(gx, gy) / 8.0, _GRAD_EDGES)
    lbp = local_binary_pattern(np.clip(L * 2.55, 0, 255).astype(np.uint8), 8, 1, "uniform").astype(np.int64)
    mu = cv2.blur(L, (5, 5))
    local_std = np.sqrt(np.maximum(cv2.blur(L * L, (5, 5)) - mu * mu, 0))

    cnt = np.bincount(inv, minlength=k).astype(np.float64)
    px = lab.reshape(-1, 3)[sel].astype(np.float64)
    mean = np.stack([np.bincount(inv, px[:, c], k) for c in range(3)], 1) / cnt[:, None]
    sq = np.stack([np.bincount(inv, px[:, c] ** 2, k) for c in range(3)], 1) / cnt[:, None]
    std = np.sqrt(np.maximum(sq - mean ** 2, 0))
    nb = len(_GRAD_EDGES) + 1
    grad_h = np.bincount(inv * nb + grad_bin.reshape(-1)[sel], minlength=k * nb).reshape(k, nb) / cnt[:, None]
    lbp_h = np.bincount(inv * 10 + lbp.reshape(-1)[sel], minlength=k * 10).reshape(k, 10) / cnt[:, None]
    tex = np.bincount(inv, local_std.reshape(-1)[sel], k) / cnt
    area = np.log(cnt / flat.size)
    feats = np.column_stack([mean, std, grad_h, lbp_h, tex, area, _texture_shape(L, labels, inv, sel, k, cnt),
                             _height_features(cues, inv, sel, k)])
    return ids.astype(np.int64), feats.astype(np.float32)


def region_patches(image: np.ndarray, labels: np.ndarray, ids: np.ndarray, n_per_region: int, size_px: int,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """RGB patches (K, n_per_region, size_px, size_px, 3) uint8 centred inside each region ``ids`` (K,).

    The first patch of a region is centred on its most interior pixel (farthest from the region's
    border), the others on pixels spread through it (evenly in raster order, or at random with
    ``rng``), so a patch sees the region's texture and, near its edge, its context.  The image is
    mirrored at its borders.
    """
    if image.shape[:2] != labels.shape or image.ndim != 3 or image.dtype != np.uint8:
        raise InputError(f"patches: image {image.shape} {image.dtype} does not match labels {labels.shape}")
    if n_per_region < 1 or size_px < 4:
        raise InputError(f"patches: n_per_region must be >= 1 and size_px >= 4, got {n_per_region}, {size_px}")
    k = len(ids)
    if k == 0:
        return np.zeros((0, n_per_region, size_px, size_px, 3), np.uint8)
    h, w = labels.shape
    edge = np.zeros((h, w), bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :-1] |= labels[:, 1:] != labels[:, :-1]
    edge[1:] |= labels[1:] != labels[:-1]
    edge[:-1] |= labels[1:] != labels[:-1]
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3).reshape(-1)
    flat = labels.reshape(-1)
    pix = np.flatnonzero(flat >= 0)
    pos = np.searchsorted(ids, flat[pix])
    hit = (pos < k) & (ids[np.minimum(pos, k - 1)] == flat[pix])
    pix, pos = pix[hit], pos[hit]
    order = np.lexsort((pix, pos))  # grouped by region, raster order inside
    pix, pos = pix[order], pos[order]
    start = np.searchsorted(pos, np.arange(k))
    count = np.bincount(pos, minlength=k)
    if (count == 0).any():
        raise InputError(f"patches: region ids {ids[count == 0][:5].tolist()} have no pixels")
    centre = np.empty((k, n_per_region), np.int64)
    best = np.lexsort((-dist[pix], pos))  # per region, most interior first
    centre[:, 0] = pix[best[start]]
    if n_per_region > 1:
        if rng is None:
            q = (np.arange(1, n_per_region) / n_per_region)[None, :]
            off = np.floor(q * count[:, None]).astype(np.int64)
        else:
            off = (rng.random((k, n_per_region - 1)) * count[:, None]).astype(np.int64)
        centre[:, 1:] = pix[start[:, None] + np.minimum(off, count[:, None] - 1)]
    r = size_px // 2
    padded = np.pad(image, ((r, r), (r, r), (0, 0)), mode="symmetric")
    cy, cx = centre // w, centre % w
    d = np.arange(size_px) - r
    return padded[(cy + r)[..., None, None] + d[:, None], (cx + r)[..., None, None] + d[None, :]]
