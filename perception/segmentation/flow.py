"""Mask propagation between consecutive frames by dense optical flow (OpenCV DIS).

:class:`ChainedFlowPropagator` (the default) composes the per-frame sampling maps back to the
frame where the labels were last set, in floating point, and samples the labels there once, so
mask boundaries do not random-walk by a rounding step per frame.

For each pixel p of the current frame the backward flow gives its position q in the previous
frame; the label there is carried over when the forward flow at q points back to p (forward–
backward consistency), so occluded, newly visible and badly tracked pixels become unexplained
instead of wrongly labelled.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.errors import InputError
from perception.segmentation.flow_cache import FlowMap, FlowMapCache

__all__ = ["FlowPropagator", "ChainedFlowPropagator", "fb_consistent_backward_map"]

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return np.ascontiguousarray(image, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def fb_consistent_backward_map(
    flow_fwd: np.ndarray, flow_bwd: np.ndarray, max_err_px: float, rel_err: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampling map into the previous frame and its validity.

    ``flow_fwd`` (H, W, 2) previous→current, ``flow_bwd`` (H, W, 2) current→previous, pixels
    (x, y).  Returns ``map_x``, ``map_y`` (H, W) float32 previous-frame coordinates of each
    current pixel and ``valid`` (H, W) bool: inside the previous frame and
    ``|bwd(p) + fwd(p + bwd(p))| <= max_err_px + rel_err |bwd(p)|``.
    """
    H, W = flow_bwd.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    mx = xs + flow_bwd[..., 0]
    my = ys + flow_bwd[..., 1]
    fwd_at_q = cv2.remap(flow_fwd, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    err = np.hypot(flow_bwd[..., 0] + fwd_at_q[..., 0], flow_bwd[..., 1] + fwd_at_q[..., 1])
    mag = np.hypot(flow_bwd[..., 0], flow_bwd[..., 1])
    inside = (mx >= -0.5) & (mx <= W - 0.5) & (my >= -0.5) & (my <= H - 0.5)
    return mx, my, inside & (err <= max_err_px + rel_err * mag)


@dataclass
class FlowPropagator:
    """Carries integer label layers (L, H, W) from the previous frame to the current one.

    ``preset`` is the DIS preset (ultrafast | fast | medium); ``max_err_px`` the forward–backward
    tolerance in pixels of the images passed in; ``cache`` holds maps computed before (the live
    worker's, :mod:`~perception.segmentation.flow_cache`) and receives the new ones.
    """

    preset: str = "medium"
    max_err_px: float = 1.0
    cache: FlowMapCache | None = None

    def __post_init__(self) -> None:
        if self.preset not in _PRESETS:
            raise InputError(f"flow preset {self.preset!r} unknown; choose from {', '.join(_PRESETS)}")
        self._dis = cv2.DISOpticalFlow.create(_PRESETS[self.preset])

    def flows(self, prev: np.ndarray, cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward (prev→cur) and backward (cur→prev) flow (H, W, 2) float32 pixels."""
        g0, g1 = _gray(prev), _gray(cur)
        if g0.shape != g1.shape:
            raise InputError(f"flow: consecutive frames differ in size: {g0.shape} vs {g1.shape}")
        # cv2's stub wrongly rejects None for the in/out flow argument
        return self._dis.calc(g0, g1, None), self._dis.calc(g1, g0, None)  # type: ignore[call-overload]

    def backward_map(self, prev: np.ndarray, cur: np.ndarray) -> FlowMap:
        """:func:`fb_consistent_backward_map` of ``prev`` → ``cur``, from the cache when it has it."""
        fm = self.cache.get(prev, cur) if self.cache is not None else None
        if fm is None:
            fm = FlowMap(*fb_consistent_backward_map(*self.flows(prev, cur), self.max_err_px))
            if self.cache is not None:
                self.cache.put(prev, cur, fm)
        return fm

    def propagate(self, prev: np.ndarray, cur: np.ndarray, layers: np.ndarray) -> np.ndarray:
        """Label layers (L, H, W) int32 of ``cur`` given those of ``prev`` (-1 = none)."""
        fm = self.backward_map(prev, cur)
        mx, my, valid = fm.mx, fm.my, fm.valid
        out = np.empty_like(layers)
        for k, lab in enumerate(layers):
            # float32 holds ids exactly up to 2**24
            warped = cv2.remap(lab.astype(np.float32), mx, my, cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            out[k] = np.where(valid, warped, -1).astype(np.int32)
        return out


class ChainedFlowPropagator(FlowPropagator):
    """Like :class:`FlowPropagator` but samples the labels once, through the composed flow.

    The labels are re-anchored whenever ``propagate`` receives layers other than the ones it
    returned last (discovery edited them at a keyframe).  A pixel stays valid while every
    step of its chain was forward–backward consistent.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        self._last: np.ndarray | None = None

    def propagate(self, prev: np.ndarray, cur: np.ndarray, layers: np.ndarray) -> np.ndarray:
        h, w = layers.shape[1:]
        if layers is not self._last:
            self._ref = layers.copy()
            ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
            self._mx, self._my = xs, ys
            self._valid = np.ones((h, w), np.uint8)
        fm = self.backward_map(prev, cur)
        mx, my, valid = fm.mx, fm.my, fm.valid
        self._mx = cv2.remap(self._mx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        self._my = cv2.remap(self._my, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        chain = cv2.remap(self._valid, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        self._valid = (chain.astype(bool) & valid).astype(np.uint8)
        out = np.empty_like(layers)
        for k, lab in enumerate(self._ref):
            warped = cv2.remap(lab.astype(np.float32), self._mx, self._my, cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            out[k] = np.where(self._valid.astype(bool), warped, -1).astype(np.int32)
        self._last = out
        return out
