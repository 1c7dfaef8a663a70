"""IP-Basic densification: ours vs OpenCV vs a kornia composition, per mode.

python benchmarks/bm_densify.py [--quick] [--modes-only | --compiled] [--json out.json]

Two tables. The first (``freereg``) is described below. The second times every mode at
375x1242 (KITTI) and 480x640, B=1: ``freereg`` (``fill_in_fast``, 7x7 diamond, Gaussian,
depths 0.5-10 m, max_depth 15), ``ip_basic`` (``fill_in_fast`` with IP-Basic's defaults: 5x5
diamond, bilateral, max_depth 100) and ``multiscale`` (``fill_in_multiscale``, its defaults),
the last two on depths 0.5-60 m (KITTI-like, three depth bins), 5 % valid. The OpenCV
references are tests/ipbasic_opencv.py (the tests' parity references). The kornia
compositions use ``kornia.filters.bilateral_blur`` (a square 5x5 window where OpenCV's is a
disc of 13 taps: comparable work, not the same result; its accuracy column shows it).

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

import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import kornia.filters as KF
import kornia.morphology as KM
import numpy as np
import torch
from _harness import Row, measure, parse_args, peak_memory_mb, report

import diffreg_ops as dro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.ipbasic_opencv import cross, diamond, fill_in_multiscale_cv
from tests.ipbasic_opencv import fill_in_fast_cv as fill_fast_ref

MAX_DEPTH = 15.0
T = np.float32(0.1)


DIAMOND_7 = diamond(3)
FULL_5, FULL_7 = np.ones((5, 5), np.uint8), np.ones((7, 7), np.uint8)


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


def sparse_maps(B: int, H: int, W: int, seed: int = 0, far: float = 10.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    d = np.zeros((B, 1, H, W), np.float32)
    m = rng.random(d.shape) < 0.05
    d[m] = rng.uniform(0.5, far, int(m.sum()))
    return torch.from_numpy(d)


# ---------------------------------------------------------------- the modes table

DIAMOND_5 = diamond(2)
_BILATERAL = {"sigma_space": (2.0, 2.0), "border_type": "reflect"}


def _k(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a.astype(np.float32))


def ip_basic_kornia(d: torch.Tensor) -> torch.Tensor:
    """``fill_in_fast`` with IP-Basic's defaults from kornia (bilateral everywhere)."""
    x = torch.where(d > 0.1, 100.0 - d, d)
    x = KM.dilation(x, _k(DIAMOND_5))
    x = KM.closing(x, _K5)
    x = torch.where(x < 0.1, KM.dilation(x, _K7), x)
    x = KF.median_blur(x, (5, 5))
    x = KF.bilateral_blur(x, (5, 5), 1.5, **_BILATERAL)
    return torch.where(x > 0.1, 100.0 - x, x)


def _top(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    first = valid.to(torch.uint8).argmax(dim=2, keepdim=True)
    rows = torch.arange(valid.shape[2]).view(1, 1, -1, 1)
    return rows >= first, first


def multiscale_kornia(d: torch.Tensor) -> torch.Tensor:
    """``fill_in_multiscale`` (its defaults, no extrapolation) from kornia."""
    x = torch.where(d > 0.1, 100.0 - d, d)
    s2 = x
    bins = [d > 30.0, (d > 15.0) & (d <= 30.0), (d > 0.1) & (d <= 15.0)]
    for mask, size in zip(bins, (3, 5, 7), strict=True):
        dilated = KM.dilation(x * mask, _k(cross(size)))
        s2 = torch.where(dilated > 0.1, dilated, s2)
    s3 = KM.closing(s2, _K5)
    s4 = torch.where(s3 > 0.1, KF.median_blur(s3, (5, 5)), s3)
    top, _ = _top(s4 > 0.1)
    s7 = torch.where((s4 <= 0.1) & top, KM.dilation(s4, torch.ones(9, 9)), s4)
    top, _ = _top(s7 > 0.1)
    for _ in range(6):
        s7 = torch.where((s7 < 0.1) & top, KM.dilation(s7, _K5), s7)
    valid = (s7 > 0.1) & top
    s7 = torch.where(valid, KF.median_blur(s7, (5, 5)), s7)
    s7 = torch.where(valid, KF.bilateral_blur(s7, (5, 5), 0.5, **_BILATERAL), s7)
    return torch.where(s7 > 0.1, 100.0 - s7, s7)


Mode = tuple[
    Callable[[torch.Tensor], torch.Tensor],
    Callable[[np.ndarray], np.ndarray],
    Callable[[torch.Tensor], torch.Tensor],
    float,
]
MODES: dict[str, Mode] = {
    "freereg": (lambda x: dro.densify_depth(x), fill_fast_ref, fill_kornia, 10.0),
    "ip_basic": (
        lambda x: dro.densify_depth(x, preset="ip_basic"),
        lambda a: fill_fast_ref(a, 100.0, kernel=DIAMOND_5, blur="bilateral"),
        ip_basic_kornia,
        60.0,
    ),
    "multiscale": (
        lambda x: dro.densify_depth_multiscale(x),
        fill_in_multiscale_cv,
        multiscale_kornia,
        60.0,
    ),
}


def bench_mode(name: str, H: int, W: int, min_run_time: float) -> list[Row]:
    ours_fn, cv_fn, kornia_fn, far = MODES[name]
    case = f"{name} {H}x{W}"
    d = sparse_maps(1, H, W, seed=3, far=far)
    dn = d[0, 0].numpy()
    ref = cv_fn(dn)[None]
    w = torch.randn(1, 1, H, W, generator=torch.Generator().manual_seed(1))

    def ours() -> torch.Tensor:
        with torch.no_grad():
            return ours_fn(d)

    def ours_fb() -> None:
        x = d.clone().requires_grad_()
        (ours_fn(x) * w).sum().backward()

    def kornia_fwd() -> torch.Tensor:
        with torch.no_grad():
            return kornia_fn(d)

    def kornia_fb() -> None:
        x = d.clone().requires_grad_()
        (kornia_fn(x) * w).sum().backward()

    return [
        measure(ours, f"fwd {case}", "ours", min_run_time, **_accuracy(ours(), ref)),
        measure(lambda: cv_fn(dn), f"fwd {case}", "opencv", min_run_time),
        measure(kornia_fwd, f"fwd {case}", "kornia", min_run_time, **_accuracy(kornia_fwd(), ref)),
        measure(ours_fb, f"fwd+bwd {case}", "ours", min_run_time),
        measure(lambda: cv_fn(dn), f"fwd+bwd {case}", "opencv (fwd only)", min_run_time),
        measure(kornia_fb, f"fwd+bwd {case}", "kornia", min_run_time),
    ]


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
    ref = np.stack([fill_fast_ref(dn[b, 0]) for b in range(B)])
    w = torch.randn(B, 1, H, W, generator=torch.Generator().manual_seed(1))

    def ours() -> torch.Tensor:
        with torch.no_grad():
            return dro.densify_depth(d)

    def ours_fb() -> None:
        x = d.clone().requires_grad_()
        (dro.densify_depth(x) * w).sum().backward()

    def opencv() -> list[np.ndarray]:
        return [fill_fast_ref(dn[b, 0]) for b in range(B)]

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


def bench_compiled(H: int, W: int, B: int, min_run_time: float) -> list[Row]:
    """``freereg`` forward under ``no_grad``: eager, ``torch.compile`` (inductor, after
    its first call; the ``compile s`` column is that call) and OpenCV."""
    import time

    case = f"fwd {H}x{W} B={B}"
    d = sparse_maps(B, H, W)
    dn = d.numpy()
    ref = np.stack([fill_fast_ref(dn[b, 0]) for b in range(B)])

    def eager() -> torch.Tensor:
        with torch.no_grad():
            return dro.densify_depth(d)

    compiled_fn = torch.compile(dro.densify_depth)

    def compiled() -> torch.Tensor:
        with torch.no_grad():
            return compiled_fn(d)

    t0 = time.perf_counter()
    first = compiled()
    compile_s = time.perf_counter() - t0
    return [
        measure(eager, case, "ours", min_run_time, **_accuracy(eager(), ref)),
        measure(
            compiled,
            case,
            "ours compiled",
            min_run_time,
            **_accuracy(first, ref),
            **{"compile s": round(compile_s, 1)},
        ),
        measure(lambda: [fill_fast_ref(dn[b, 0]) for b in range(B)], case, "opencv", min_run_time),
    ]


def main() -> None:
    if "--compiled" in sys.argv:
        sys.argv.remove("--compiled")
        args = parse_args(__doc__ or "")
        cv2.setNumThreads(1)
        rows = [row for B in (1, 8) for row in bench_compiled(120, 160, B, args.min_run_time)]
        report("densify_depth (freereg) forward, eager vs compiled, float32", rows, args)
        return
    modes_only = "--modes-only" in sys.argv
    if modes_only:
        sys.argv.remove("--modes-only")
    args = parse_args(__doc__ or "")
    cv2.setNumThreads(1)
    mode_rows = [
        row
        for H, W in ([(480, 640)] if args.quick else [(375, 1242), (480, 640)])
        for name in MODES
        for row in bench_mode(name, H, W, args.min_run_time)
    ]
    report("densify modes, float32, B=1", mode_rows, args)
    if modes_only:
        return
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
