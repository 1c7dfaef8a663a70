"""OpenCV reproductions of IP-Basic's ``fill_in_fast`` and ``fill_in_multiscale``, written
from their published steps: the parity references of the tests and the timing references of
benchmarks/bm_densify.py. One float32 map at a time, OpenCV's own borders throughout."""

from __future__ import annotations

import cv2
import numpy as np

T = np.float32(0.1)


def diamond(radius: int) -> np.ndarray:
    i = np.abs(np.arange(-radius, radius + 1))
    return (i[:, None] + i[None, :] <= radius).astype(np.uint8)


def fill_in_fast_cv(
    depth: np.ndarray,
    max_depth: float = 15.0,
    extrapolate: bool = False,
    blur: str = "gaussian",
    sigma: float | None = None,
    kernel: np.ndarray | None = None,
    sigma_color: float = 1.5,
    sigma_space: float = 2.0,
    before_blur: list[np.ndarray] | None = None,
) -> np.ndarray:
    """IP-Basic's ``fill_in_fast`` with OpenCV, on one float32 map.

    Written from the algorithm's steps: invert, dilation by ``kernel`` (default the 7x7
    diamond), 5x5 close, fill from a 7x7 dilation, optional top extrapolation and 31x31
    fill, 5x5 median, then the Gaussian written where valid or the bilateral filter (d = 5)
    written everywhere, invert back. OpenCV's own borders throughout. ``before_blur``
    collects the map the blur saw.
    """
    md = np.float32(max_depth)
    d = np.where(depth > T, md - depth, depth).astype(np.float32)
    d = cv2.dilate(d, diamond(3) if kernel is None else kernel.astype(np.uint8))
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    d = np.where(d < T, cv2.dilate(d, np.ones((7, 7), np.uint8)), d)
    if extrapolate:
        top = np.argmax(d > T, axis=0)
        top_value = d[top, np.arange(d.shape[1])]
        d = np.where(np.arange(d.shape[0])[:, None] < top[None, :], top_value[None, :], d)
        d = np.where(d < T, cv2.dilate(d, np.ones((31, 31), np.uint8)), d)
    d = cv2.medianBlur(d, 5)
    if before_blur is not None:
        before_blur.append(d)
    if blur == "gaussian":
        d = np.where(d > T, cv2.GaussianBlur(d, (5, 5), sigma or 0), d)
    elif blur == "bilateral":
        d = cv2.bilateralFilter(d, 5, sigma_color, sigma_space)
    return np.where(d > T, md - d, d).astype(np.float32)


def cross(size: int) -> np.ndarray:
    k = np.zeros((size, size), np.uint8)
    k[size // 2, :] = 1
    k[:, size // 2] = 1
    return k


def _top(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    first = np.argmax(valid, axis=0)  # 0 for a column without a valid pixel
    return np.arange(valid.shape[0])[:, None] >= first[None, :], first


def fill_in_multiscale_cv(
    depth: np.ndarray,
    max_depth: float = 100.0,
    kernels: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    bins: tuple[float, float] = (15.0, 30.0),
    extrapolate: bool = False,
    blur: str = "bilateral",
    sigma_color: float = 0.5,
    sigma_space: float = 2.0,
    before_blur: list[np.ndarray] | None = None,
) -> np.ndarray:
    """IP-Basic's ``fill_in_multiscale`` with OpenCV on one float32 map, written from its
    published steps (bins before the inversion; per-bin dilations, near written last;
    close 5x5; masked median; top mask; 9x9 fill; extrapolation or a second top mask; six
    masked 5x5 fills; masked median; the blur; inversion back)."""
    near_k, med_k, far_k = kernels or (cross(7), cross(5), cross(3))
    md = np.float32(max_depth)
    d = depth.astype(np.float32)
    near = (d > T) & (d <= bins[0])
    med = (d > bins[0]) & (d <= bins[1])
    far = d > bins[1]
    s1 = np.where(d > T, md - d, d).astype(np.float32)
    s2 = s1.copy()
    for mask, k in ((far, far_k), (med, med_k), (near, near_k)):
        dilated = cv2.dilate(s1 * mask, k.astype(np.uint8))
        s2 = np.where(dilated > T, dilated, s2)
    s3 = cv2.morphologyEx(s2, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    s4 = np.where(s3 > T, cv2.medianBlur(s3, 5), s3)
    top, _ = _top(s4 > T)
    s5 = np.where(~(s4 > T) & top, cv2.dilate(s4, np.ones((9, 9), np.uint8)), s4)
    top, first = _top(s5 > T)
    if extrapolate:
        s7 = np.where(top, s5, s5[first, np.arange(s5.shape[1])][None, :])
        top = np.ones_like(top)
    else:
        s7 = s5
    for _ in range(6):
        s7 = np.where((s7 < T) & top, cv2.dilate(s7, np.ones((5, 5), np.uint8)), s7)
    valid = (s7 > T) & top
    s7 = np.where(valid, cv2.medianBlur(s7, 5), s7)
    if before_blur is not None:
        before_blur.append(s7)
    if blur == "gaussian":
        s7 = np.where((s7 > T) & top, cv2.GaussianBlur(s7, (5, 5), 0), s7)
    elif blur == "bilateral":
        s7 = np.where(valid, cv2.bilateralFilter(s7, 5, sigma_color, sigma_space), s7)
    return np.where(s7 > T, md - s7, s7).astype(np.float32)
