"""Depth projection and rendering of point clouds: ours vs a plain torch z-buffer and the
per-point loop of the paper authors' release.

python benchmarks/bm_render.py [--quick] [--json out.json]

Points fill the view of a 480x640 camera (f = 500) at depths 1-8 m (about one point per
pixel at N = 300k), float32, a camera-frame pose with gradients on R and t. Side by side:

* ``ours``: :func:`diffreg_ops.project_depth` (one ``scatter_reduce`` of packed
  (depth, index) keys, custom backward); ``fwd+bwd`` back-propagates a fixed weighting of
  the map to points, R and t (``grad to R, t only``: the points are data, as for CSD).
* ``torch z-buffer``: what one writes with plain torch: transform, project, round,
  ``scatter_reduce(amin)`` into an ``inf`` buffer, autograd backward (which spreads the
  gradient over all points tied with the minimum).
* ``per-point loop``: the release's renderer, a Python loop over points with a hard
  z-buffer (forward only, N = 30k, B = 1: it takes seconds).
* ``render_depth warp`` / ``z``: the full chain CSD uses (z-buffer + ``freereg``
  densification), forward + backward with the warp gradient (all six pose DOF) or the
  z-only gradient, reported beside the projection.

``peak MB`` is the extra peak memory of one call (forked child's RSS on CPU).
"""

from __future__ import annotations

import math

import torch
from _harness import Row, measure, parse_args, peak_memory_mb, report

import diffreg_ops as dro

H, W = 480, 640
K = torch.tensor([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])


def cloud(B: int, N: int, seed: int = 0) -> torch.Tensor:
    """World points filling the camera's view (identity pose), depths 1-8 m."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(B, N, 2, generator=g) * torch.tensor([W, H]) - 0.5
    z = 1.0 + 7.0 * torch.rand(B, N, 1, generator=g)
    return dro.backproject_pixels(uv, z[..., 0], K)


def torch_zbuffer(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """A plain torch hard z-buffer with autograd through ``scatter_reduce(amin)``."""
    B = points.shape[0]
    x = points @ R.transpose(1, 2) + t[:, None]
    z = x[..., 2]
    u = torch.round(K[0, 0] * x[..., 0] / z + K[0, 2])
    v = torch.round(K[1, 1] * x[..., 1] / z + K[1, 2])
    ok = (z > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    base = torch.arange(B).view(B, 1) * (H * W)
    pix = torch.where(ok, base + v.long() * W + u.long(), B * H * W)
    zk = torch.where(ok, z, torch.full_like(z, math.inf))
    buf = torch.full((B * H * W + 1,), math.inf).scatter_reduce(
        0, pix.reshape(-1), zk.reshape(-1), "amin"
    )
    depth = buf[:-1].view(B, 1, H, W)
    return torch.where(torch.isinf(depth), torch.zeros_like(depth), depth)


def loop_zbuffer(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The release's approach: a Python loop over points, a hard z-buffer."""
    depth = torch.zeros(H, W)
    x = points[0] @ R[0].T + t[0]
    for p in x:
        if p[2] <= 1e-3:
            continue
        u = int(torch.round(K[0, 0] * p[0] / p[2] + K[0, 2]))
        v = int(torch.round(K[1, 1] * p[1] / p[2] + K[1, 2]))
        if 0 <= u < W and 0 <= v < H and (depth[v, u] == 0 or p[2] < depth[v, u]):
            depth[v, u] = p[2]
    return depth


def bench_case(B: int, N: int, min_run_time: float, with_loop: bool) -> list[Row]:
    pts = cloud(B, N)
    R0 = dro.axis_angle_to_matrix(torch.tensor([[0.01, -0.02, 0.005]]).expand(B, 3))
    t0 = torch.tensor([[0.02, -0.01, 0.05]]).expand(B, 3).contiguous()
    w = torch.randn(B, 1, H, W, generator=torch.Generator().manual_seed(1))
    case, case_fb = f"fwd B={B} N={N // 1000}k", f"fwd+bwd B={B} N={N // 1000}k"

    def leaves() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (
            pts.clone().requires_grad_(),
            R0.clone().requires_grad_(),
            t0.clone().requires_grad_(),
        )

    def ours() -> torch.Tensor:
        with torch.no_grad():
            return dro.project_depth(pts, R0, t0, K, (H, W))

    def ours_fb() -> None:
        p, R, t = leaves()
        (dro.project_depth(p, R, t, K, (H, W)) * w).sum().backward()

    def ours_fb_pose() -> None:
        _, R, t = leaves()
        (dro.project_depth(pts, R, t, K, (H, W)) * w).sum().backward()

    def plain() -> torch.Tensor:
        with torch.no_grad():
            return torch_zbuffer(pts, R0, t0)

    def plain_fb() -> None:
        p, R, t = leaves()
        (torch_zbuffer(p, R, t) * w).sum().backward()

    def render_fb(gradient: str) -> None:
        p, R, t = leaves()
        (dro.render_depth(p, R, t, K, (H, W), gradient=gradient) * w).sum().backward()

    occupied = float((ours() > 0).double().mean())
    rows = [
        measure(
            ours,
            case,
            "ours",
            min_run_time,
            occupancy=occupied,
            **{"peak MB": peak_memory_mb(ours)},
        ),
        measure(plain, case, "torch z-buffer", min_run_time, **{"peak MB": peak_memory_mb(plain)}),
        measure(ours_fb, case_fb, "ours", min_run_time, **{"peak MB": peak_memory_mb(ours_fb)}),
        measure(
            plain_fb,
            case_fb,
            "torch z-buffer",
            min_run_time,
            **{"peak MB": peak_memory_mb(plain_fb)},
        ),
        measure(ours_fb_pose, case_fb, "ours (grad to R, t only)", min_run_time),
    ]
    for gradient in ("warp", "z"):
        fn = lambda g=gradient: render_fb(g)
        rows.append(
            measure(
                fn,
                case_fb,
                f"render_depth {gradient}",
                min_run_time,
                **{"peak MB": peak_memory_mb(fn)},
            )
        )
    if with_loop:
        with torch.no_grad():
            rows.append(
                measure(lambda: loop_zbuffer(pts, R0, t0), case, "per-point loop", min_run_time)
            )
    return rows


def main() -> None:
    args = parse_args(__doc__ or "")
    grid = [(1, 300_000)] if args.quick else [(1, 30_000), (1, 300_000), (8, 300_000)]
    rows: list[Row] = []
    for B, N in grid:
        rows += bench_case(B, N, args.min_run_time, with_loop=(B, N) == (1, 30_000))
    report("project_depth / render_depth, 480x640, float32", rows, args)


if __name__ == "__main__":
    main()
