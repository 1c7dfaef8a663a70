"""IP-Basic densification: ours vs OpenCV ``fill_in_fast`` vs a kornia composition.

python benchmarks/bm_densify.py [--quick] [--json out.json]

Sparse float32 depth maps with 5 % valid pixels (depths 0.5-10 m), max_depth 15, Gaussian
blur (OpenCV's ``sigma=0`` kernel). Implementations, side by side in one run:

* ``ours``: :func:`diffreg_ops.densify_depth` (default preset ``freereg``), forward under
  ``no_grad``; ``ours fwd+bwd``: with a gradient, then ``backward`` of a fixed weighting.
* ``opencv``: IP-Basic's ``fill_in_fast`` steps with OpenCV (``cv2.setNumThreads(1)``),
  one map at a time; forward only (not differentiable). In the fwd+bwd tables it is the
  forward reference the targets are stated against.
* ``kornia``: the same pipeline composed from ``kornia.morphology`` (dilation, closing)
  and ``kornia.filters`` (``median_blur``, ``filter2d`` with OpenCV's kernel), forward and
  forward+backward (autograd).

``max abs diff vs cv2`` is the largest difference from OpenCV on the case's maps (metres),
``valid!=`` the number of pixels whose validity (> 0.1) differs, ``peak MB`` the extra
peak memory of one call (forked child's RSS on CPU).
"""

from __future__ import annotations

import cv2
import kornia.filters as KF
import kornia.morphology as KM
import numpy as np
import torch
from _harness import Row, measure, parse_args, peak_memory_mb, report

import diffreg_ops as dro

MAX_DEPTH = 15.0
T = np.float32(0.1)


def _diamond(radius: int) -> np.ndarray:
    i = np.abs(np.arange(-radius, radius + 1))
    return (i[:, None] + i[None, :] <= radius).astype(np.uint8)


DIAMOND_7 = _diamond(3)
FULL_5, FULL_7 = np.ones((5, 5), np.uint8), np.ones((7, 7), np.uint8)


def fill_in_fast_cv(depth: np.ndarray) -> np.ndarray:
    """IP-Basic ``fill_in_fast`` (gaussian, no extrapolation) with OpenCV on one map."""
    md = np.float32(MAX_DEPTH)
    d = np.where(depth > T, md - depth, depth).astype(np.float32)
    d = cv2.dilate(d, DIAMOND_7)
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, FULL_5)
    d = np.where(d < T, cv2.dilate(d, FULL_7), d)
    d = cv2.medianBlur(d, 5)
    d = np.where(d > T, cv2.GaussianBlur(d, (5, 5), 0), d)
    return np.where(d > T, md - d, d)


_K_DIAMOND = torch.from_numpy(DIAMOND_7.astype(np.float32))
_K5, _K7 = torch.ones(5, 5), torch.ones(7, 7)
_G = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
_G5 = (_G[:, None] * _G[None, :])[None]


def fill_kornia(d: torch.Tensor) -> torch.Tensor:
    """The same pipeline from kornia.morphology + kornia.filters (differentiable)."""
    x = torch.where(d > 0.1, MAX_DEPTH - d, d)
    x = KM.dilation(x, _K_DIAMOND.to(x))
    x = KM.closing(x, _K5.to(x))
    x = torch.where(x < 0.1, KM.dilation(x, _K7.to(x)), x)
    x = KF.median_blur(x, (5, 5))
    x = torch.where(x > 0.1, KF.filter2d(x, _G5.to(x), border_type="reflect"), x)
    return torch.where(x > 0.1, MAX_DEPTH - x, x)


def sparse_maps(B: int, H: int, W: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    d = np.zeros((B, 1, H, W), np.float32)
    m = rng.random(d.shape) < 0.05
    d[m] = rng.uniform(0.5, 10.0, int(m.sum()))
    return torch.from_numpy(d)


def _accuracy(out: torch.Tensor, ref: np.ndarray) -> dict[str, float | int]:
    o = out.detach()[:, 0].numpy()
    return {
        "max abs diff vs cv2 (m)": float(np.abs(o - ref).max()),
        "valid!=": int(((o > 0.1) != (ref > 0.1)).sum()),
    }


def bench_case(H: int, W: int, B: int, min_run_time: float) -> tuple[list[Row], list[Row]]:
    """Time every implementation on ``B`` maps of ``H x W``: (forward rows, fwd+bwd rows)."""
    case, case_fb = f"fwd {H}x{W} B={B}", f"fwd+bwd {H}x{W} B={B}"
    d = sparse_maps(B, H, W)
    dn = d.numpy()
    ref = np.stack([fill_in_fast_cv(dn[b, 0]) for b in range(B)])
    w = torch.randn(B, 1, H, W, generator=torch.Generator().manual_seed(1))

    def ours() -> torch.Tensor:
        with torch.no_grad():
            return dro.densify_depth(d)

    def ours_fb() -> None:
        x = d.clone().requires_grad_()
        (dro.densify_depth(x) * w).sum().backward()

    def opencv() -> list[np.ndarray]:
        return [fill_in_fast_cv(dn[b, 0]) for b in range(B)]

    def kornia_fwd() -> torch.Tensor:
        with torch.no_grad():
            return fill_kornia(d)

    def kornia_fb() -> None:
        x = d.clone().requires_grad_()
        (fill_kornia(x) * w).sum().backward()

    fwd = [
        measure(
            ours,
            case,
            "ours",
            min_run_time,
            **_accuracy(ours(), ref),
            **{"peak MB": peak_memory_mb(ours)},
        ),
        measure(opencv, case, "opencv", min_run_time),
        measure(
            kornia_fwd,
            case,
            "kornia",
            min_run_time,
            **_accuracy(kornia_fwd(), ref),
            **{"peak MB": peak_memory_mb(kornia_fwd)},
        ),
    ]
    fb = [
        measure(ours_fb, case_fb, "ours", min_run_time, **{"peak MB": peak_memory_mb(ours_fb)}),
        measure(opencv, case_fb, "opencv (fwd only)", min_run_time),
        # the largest case's kornia backward takes about 30 s per call
        measure(
            kornia_fb, case_fb, "kornia", min_run_time, **{"peak MB": peak_memory_mb(kornia_fb)}
        ),
    ]
    return fwd, fb


def main() -> None:
    args = parse_args(__doc__ or "")
    cv2.setNumThreads(1)
    sizes = [(480, 640)] if args.quick else [(240, 320), (480, 640), (960, 1280)]
    batches = [1] if args.quick else [1, 8]
    fwd_rows: list[Row] = []
    fb_rows: list[Row] = []
    for H, W in sizes:
        for B in batches:
            fwd, fb = bench_case(H, W, B, args.min_run_time)
            fwd_rows += fwd
            fb_rows += fb
    report("densify_depth (freereg), float32", fwd_rows + fb_rows, args)


if __name__ == "__main__":
    main()
