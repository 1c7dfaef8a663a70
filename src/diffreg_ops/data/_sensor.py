"""Where a structured-light depth sensor loses depth: blobs, depth edges, projector shadow.

One consumer, :func:`~diffreg_ops.data.raycast.render_arrays`, which adds the axial noise
and the isolated dropped pixels itself and takes from here the three kinds of holes that a
Kinect-like sensor leaves in its depth maps. Each is a boolean ``(H, W)`` mask of lost
pixels, computed from the clean (noise-free, float64, metres) depth:

1. **Blobs** (:func:`blob_holes`): surfaces that return no pattern (dark, glossy, thin)
   and the sensor's matching failures lose depth in patches, not in isolated pixels. A
   smooth random field (white noise low-passed by a Gaussian of ``sigma`` pixels, through
   the FFT on a canvas padded by ``3 sigma`` so that blobs do not wrap around the image
   border) is normalised to unit variance by the filter's own energy (Parseval) and
   thresholded at the standard normal's ``1 - fraction`` quantile: on average ``fraction``
   of the pixels, in blobs of about ``sigma`` radius, and the count varies from frame to
   frame as it does on a sensor.
2. **Depth edges** (:func:`edge_holes`): the correlation window straddles a silhouette and
   the sensor returns nothing (or a flying pixel, which drivers discard). Two 4-neighbours
   whose depths differ by more than ``jump`` times the nearer one form a jump; every pixel
   within ``width`` pixels (Chebyshev) of a jump, on either side, is lost. The threshold is
   relative: a plane's depth changes from one pixel to the next by about ``z / (f h)`` of
   itself (``h`` its distance from the camera centre), a few percent for a floor seen from
   1.5 m up to 10 m away at 120x160, so only planes seen still more obliquely, which a
   sensor loses too, count as edges.
3. **Projector shadow** (:func:`shadow_holes`): the pattern comes from a projector
   ``baseline`` metres to the camera's right (``+x``); a point the projector cannot see
   gets no pattern. In the rectified geometry the point of pixel ``u`` at depth ``z`` lies
   on projector column ``u - fx b / z``; it is hidden when a pixel to its right on the same
   row maps to the same or a smaller projector column (it lies on the same projector ray,
   nearer). A running minimum from the right gives all rows at once. The band left of a
   foreground object is ``fx b (1 / z_near - 1 / z_far)`` pixels wide, so it scales with
   the resolution through ``fx``, and surfaces the projector sees edge-on shadow themselves.

Nothing here draws random numbers except :func:`blob_holes`, from the generator it is given;
edges and shadows are functions of the geometry.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

__all__ = ["blob_holes", "edge_holes", "shadow_holes"]


def blob_holes(
    shape: tuple[int, int], fraction: float, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """``(H, W)`` bool mask: on average ``fraction`` of the pixels, in smooth blobs.

    ``sigma`` is the Gaussian's standard deviation in pixels; ``fraction`` in ``[0, 1)``.
    """
    H, W = shape
    if fraction <= 0.0:
        return np.zeros(shape, dtype=bool)
    pad = math.ceil(3.0 * sigma)
    h, w = H + 2 * pad, W + 2 * pad
    gain = np.exp(
        -2.0 * (math.pi * sigma) ** 2
        * (np.fft.fftfreq(h)[:, None] ** 2 + np.fft.fftfreq(w)[None, :] ** 2)
    )  # fmt: skip
    white = rng.standard_normal((h, w))
    field = np.fft.ifft2(np.fft.fft2(white) * gain).real[pad : pad + H, pad : pad + W]
    std = math.sqrt(float(np.mean(gain**2)))  # the filtered field's std (Parseval)
    return field > std * NormalDist().inv_cdf(1.0 - fraction)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` dilated by a ``(2 radius + 1)``-pixel square (separable: rows, then columns)."""
    out = mask.copy()
    for axis in (0, 1):
        grown = out.copy()
        n = out.shape[axis]
        for r in range(1, min(radius, n - 1) + 1):
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, n - r), slice(r, n)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def edge_holes(depth: np.ndarray, width: int, jump: float) -> np.ndarray:
    """``(H, W)`` bool mask of the pixels within ``width`` pixels of a depth jump.

    ``depth`` is ``(H, W)`` in metres, 0 where there is no return (such pixels take part in
    no jump); a jump is a pair of 4-neighbours whose depths differ by more than ``jump``
    times the nearer one.
    """
    edge = np.zeros(depth.shape, dtype=bool)
    if width < 1:
        return edge
    for axis in (0, 1):
        a = depth[:-1] if axis == 0 else depth[:, :-1]
        b = depth[1:] if axis == 0 else depth[:, 1:]
        near = np.minimum(a, b)
        is_jump = (near > 0) & (np.abs(a - b) > jump * near)
        if axis == 0:
            edge[:-1] |= is_jump
            edge[1:] |= is_jump
        else:
            edge[:, :-1] |= is_jump
            edge[:, 1:] |= is_jump
    return _dilate(edge, width - 1)


def shadow_holes(depth: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """``(H, W)`` bool mask of the pixels that a projector ``baseline`` m to the right cannot see.

    ``depth`` is ``(H, W)`` in metres (0: no return, which hides nothing); ``fx`` the focal
    length in pixels.
    """
    H, W = depth.shape
    if baseline <= 0.0:
        return np.zeros(depth.shape, dtype=bool)
    valid = depth > 0
    disparity = np.divide(fx * baseline, depth, out=np.zeros_like(depth), where=valid)
    column = np.where(valid, np.arange(W, dtype=np.float64)[None, :] - disparity, np.inf)
    # the smallest projector column among the pixels strictly to the right of each pixel
    right = np.minimum.accumulate(column[:, ::-1], axis=1)[:, ::-1]
    right = np.concatenate([right[:, 1:], np.full((H, 1), np.inf)], axis=1)
    return valid & (right <= column)
