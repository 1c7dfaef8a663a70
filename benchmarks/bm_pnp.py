"""BPnP: speed, accuracy and gradient error, side by side with the PnP layers people use.

    python benchmarks/bm_pnp.py [--quick] [--json out.json] [--cpu-time] [--compiled]

``--compiled`` runs only the compiled-path comparison instead: ``torch.compile`` (inductor)
of a function calling ``bpnp`` at B=16, N=1000, float64, forward+backward, against eager
and the OpenCV loop's forward in the same run, after warm-up; it prints the compile time
(first call) and the largest relative difference from eager (values and gradients).

Peers, all measured in this run on the same problems:
* ``opencv_loop``: a per-sample loop of ``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` (forward only);
* ``kornia_dlt``: ``kornia.geometry.calibration.solve_pnp_dlt`` (forward+backward);
* ``bpnp_scheme``: our own re-implementation of BPnP's scheme (BoChenYS/BPnP): per-sample
  OpenCV solve, backward by the implicit function theorem on the stationarity of the
  depth-scaled residual ``S (u - pi)`` with per-sample autograd Jacobians. It shows both the
  speed and the gradient bias of today's layer.
Problems: world points whose camera depth is 6-8 m, f = 800, 640x480, 1 px pixel noise.
"""

from __future__ import annotations

import math
import sys
import time

import cv2
import numpy as np
import torch
from _harness import Row, measure, parse_args, peak_memory_mb, report
from kornia.geometry.calibration import solve_pnp_dlt

import diffreg_ops as dro


def make_problem(B: int, N: int, dtype: torch.dtype, seed: int = 0, noise: float = 1.0):
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    K = torch.tensor([[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]], dtype=f64)
    R = dro.axis_angle_to_matrix(0.5 * torch.randn(B, 3, generator=g, dtype=f64))
    t = 0.3 * torch.randn(B, 3, generator=g, dtype=f64)
    uv = torch.rand(B, N, 2, generator=g, dtype=f64) * torch.tensor([640.0, 480.0], dtype=f64)
    z = 6.0 + 2.0 * torch.rand(B, N, generator=g, dtype=f64)
    x = dro.backproject_pixels(uv, z, K, R, t)
    uv_obs = uv + noise * torch.randn(uv.shape, generator=g, dtype=f64)
    return [a.to(dtype) for a in (x, uv_obs, K, R, t)]


# ------------------------------------------------------------------ peers


def opencv_loop(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor):
    xs, us, Kn = x.double().numpy(), uv.double().numpy(), K.double().numpy()
    Rs, ts = [], []
    for b in range(x.shape[0]):
        _, rvec, tvec = cv2.solvePnP(xs[b], us[b], Kn, None, flags=cv2.SOLVEPNP_ITERATIVE)
        Rs.append(cv2.Rodrigues(rvec)[0])
        ts.append(tvec[:, 0])
    return torch.from_numpy(np.stack(Rs)), torch.from_numpy(np.stack(ts))


def kornia_pnp(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor):
    Rt = solve_pnp_dlt(x, uv, K.expand(x.shape[0], 3, 3))
    return Rt[..., :3], Rt[..., 3]


def _bpnp_objective(y: torch.Tensor, x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor):
    """BPnP's constraint objective: the depth-scaled residual S (u - pi(y)), S = depth."""
    R = dro.axis_angle_to_matrix(y[:3])
    X = x @ R.T + y[3:]
    proj = (X @ K[:2].T) / X[:, 2:]
    S = X[:, 2:]
    return ((S * (uv - proj)) ** 2).sum()


class BPnPScheme(torch.autograd.Function):
    """Forward: OpenCV per sample. Backward: IFT on the depth-scaled residual's stationarity,
    with per-sample autograd Jacobians (6 passes for d g/d y, 6 for d g/d theta)."""

    @staticmethod
    def forward(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        R, t = opencv_loop(x, uv, K)
        y = torch.cat([dro.matrix_to_axis_angle(R), t], -1).to(x.dtype)
        return y

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[no-untyped-def]
        ctx.save_for_backward(*inputs, output)

    @staticmethod
    def backward(ctx, grad_y: torch.Tensor):  # type: ignore[no-untyped-def]
        x, uv, K, y = ctx.saved_tensors
        gx, guv = torch.zeros_like(x), torch.zeros_like(uv)
        for b in range(x.shape[0]):
            with torch.enable_grad():
                yb = y[b].detach().requires_grad_()
                xb, ub = x[b].detach().requires_grad_(), uv[b].detach().requires_grad_()
                obj = _bpnp_objective(yb, xb, ub, K)
                (g,) = torch.autograd.grad(obj, yb, create_graph=True)
                rows_y, rows_x, rows_u = [], [], []
                for i in range(6):
                    dy, dx, du = torch.autograd.grad(g[i], [yb, xb, ub], retain_graph=True)
                    rows_y.append(dy)
                    rows_x.append(dx.flatten())
                    rows_u.append(du.flatten())
            Hy, Hx, Hu = torch.stack(rows_y), torch.stack(rows_x), torch.stack(rows_u)
            v = torch.linalg.solve(Hy, grad_y[b])
            gx[b] = -(v @ Hx).reshape_as(x[b])
            guv[b] = -(v @ Hu).reshape_as(uv[b])
        return gx, guv, None


def bpnp_scheme(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor):
    y = BPnPScheme.apply(x, uv, K)
    return dro.axis_angle_to_matrix(y[:, :3]), y[:, 3:]


def ours(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor, hessian: str = "exact"):
    sol = dro.bpnp(x, uv, K, hessian=hessian)
    return sol.R, sol.t


# ------------------------------------------------------------------ measurements


def fwd_bwd(fn, x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor):
    def run() -> None:
        xr, ur = x.detach().requires_grad_(), uv.detach().requires_grad_()
        R, t = fn(xr, ur, K)
        (R.sum() + t.sum()).backward()

    return run


def accuracy(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor) -> dict:
    rot = dro.rotation_angle_between(R.double(), R_gt.double())
    trans = (
        100 * (t.double() - t_gt.double()).norm(dim=-1) / t_gt.double().norm(dim=-1).clamp_min(1e-9)
    )
    return {
        "rot_err_median_deg": float(rot.median()),
        "rot_err_max_deg": float(rot.max()),
        "t_err_median_pct": float(trans.median()),
    }


def gradient_error(fn, ref, x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor) -> float:
    """``||g - g_fd|| / ||g_fd||`` for a probe loss of (R, t): ``g`` is ``fn``'s autograd
    gradient wrt (points_3d, points_2d), ``g_fd`` the central differences (h = 1e-6) of the
    forward ``ref``, over every input coordinate."""
    g = torch.Generator().manual_seed(1)
    pR = torch.randn(3, 3, generator=g, dtype=torch.float64)
    pt = torch.randn(3, generator=g, dtype=torch.float64)

    def loss(R: torch.Tensor, t: torch.Tensor) -> float:
        return float((R * pR).sum() + (t * pt).sum())

    xr, ur = x.clone().requires_grad_(), uv.clone().requires_grad_()
    R, t = fn(xr, ur, K)
    gx, gu = torch.autograd.grad((R * pR).sum() + (t * pt).sum(), [xr, ur])
    analytic = torch.cat([gx.flatten(), gu.flatten()])
    flat = torch.cat([x.flatten(), uv.flatten()])
    fd = torch.empty_like(flat)
    h = 1e-6
    for i in range(flat.numel()):
        e = torch.zeros_like(flat)
        e[i] = h
        vals = []
        for sgn in (1.0, -1.0):
            z = flat + sgn * e
            vals.append(loss(*ref(z[: x.numel()].view_as(x), z[x.numel() :].view_as(uv), K)))
        fd[i] = (vals[0] - vals[1]) / (2 * h)
    return float((analytic - fd).norm() / fd.norm())


def compiled_path(args) -> None:  # type: ignore[no-untyped-def]
    """bpnp compiled by inductor (the solver's per-iteration step is one graph between
    its host syncs) against eager and the OpenCV loop, B=16 N=1000 float64."""
    x, uv, K, _, _ = make_problem(16, 1000, torch.float64)
    compiled = torch.compile(ours)
    start = time.perf_counter()
    fwd_bwd(compiled, x, uv, K)()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    fwd_bwd(compiled, x, uv, K)()  # (a recompile would show here)
    second_s = time.perf_counter() - start

    def values_and_grads(fn):  # type: ignore[no-untyped-def]
        xr, ur = x.clone().requires_grad_(), uv.clone().requires_grad_()
        R, t = fn(xr, ur, K)
        gx, gu = torch.autograd.grad((R * torch.arange(9.0).view(3, 3)).sum() + t.sum(), [xr, ur])
        return [R, t, gx, gu]

    diff = max(
        float((a - b).abs().max().detach() / b.abs().max().detach())
        for a, b in zip(values_and_grads(compiled), values_and_grads(ours), strict=True)
    )
    case, mrt = "B=16 N=1000 float64", args.min_run_time
    rows = [
        measure(lambda: opencv_loop(x, uv, K), case, "opencv_loop fwd", mrt),
        measure(fwd_bwd(ours, x, uv, K), case, "ours eager", mrt),
        measure(fwd_bwd(compiled, x, uv, K), case, "ours compiled", mrt),
        measure(lambda: compiled(x, uv, K), case, "ours compiled fwd", mrt),
    ]
    report("bpnp compiled (inductor) vs eager, forward+backward", rows, args, baseline="ours eager")
    cv = rows[0].median_ms
    print(
        f"\nvs the OpenCV loop's forward: eager {rows[1].median_ms / cv:.2f}x, compiled "
        f"{rows[2].median_ms / cv:.2f}x; compile time {compile_s:.1f} s (first call), "
        f"second call {second_s:.3f} s; largest relative difference from eager {diff:.1e}"
    )


def main() -> None:
    compiled = "--compiled" in sys.argv[1:]
    args = parse_args(__doc__ or "", [a for a in sys.argv[1:] if a != "--compiled"])
    if compiled:
        compiled_path(args)
        return
    rows: list[Row] = []
    acc_rows: list[Row] = []
    if args.quick:
        grid = [(1, 100), (16, 1000)]
    else:
        grid = [(B, N) for B in (1, 16, 64) for N in (100, 1000, 10000)]
    for dtype in (torch.float64, torch.float32):
        for B, N in grid:
            x, uv, K, R_gt, t_gt = make_problem(B, N, dtype)
            case = f"B={B} N={N} {str(dtype)[6:]}"
            mrt = args.min_run_time
            rows.append(measure(lambda x=x, uv=uv, K=K: ours(x, uv, K), case, "ours fwd", mrt))
            rows.append(measure(fwd_bwd(ours, x, uv, K), case, "ours", mrt))
            gn = lambda a, b, c: ours(a, b, c, "gauss_newton")
            rows.append(measure(fwd_bwd(gn, x, uv, K), case, "ours gauss_newton", mrt))
            rows.append(
                measure(lambda x=x, uv=uv, K=K: opencv_loop(x, uv, K), case, "opencv_loop fwd", mrt)
            )
            rows.append(measure(fwd_bwd(kornia_pnp, x, uv, K), case, "kornia_dlt", mrt))
            if B * N <= 16 * 1000:  # per-sample autograd Jacobians: too slow beyond
                rows.append(measure(fwd_bwd(bpnp_scheme, x, uv, K), case, "bpnp_scheme", mrt))
            if dtype == torch.float64 and N == 1000 and B == 16:
                for name, fn in (
                    ("ours", ours),
                    ("opencv_loop", opencv_loop),
                    ("kornia_dlt", kornia_pnp),
                ):
                    R, t = fn(x, uv, K)
                    acc_rows.append(
                        Row(case, name, math.nan, math.nan, 0, accuracy(R, t, R_gt, t_gt))
                    )
    report(
        "bpnp forward+backward (impl without 'fwd': forward+backward)", rows, args, baseline="ours"
    )

    # gradient error on a small problem (per-sample schemes are slow), and accuracy
    xs, us, Ks, _, _ = make_problem(1, 30 if args.quick else 60, torch.float64, seed=3)
    grad_rows = []
    for name, fn, own in (
        ("ours", ours, ours),
        ("ours gauss_newton", lambda a, b, c: ours(a, b, c, "gauss_newton"), ours),
        ("kornia_dlt", kornia_pnp, kornia_pnp),
        ("bpnp_scheme", bpnp_scheme, opencv_loop),
    ):
        errs = {
            "vs_fd_of_exact_minimiser": gradient_error(fn, ours, xs, us, Ks),
            "vs_fd_of_own_forward": gradient_error(fn, own, xs, us, Ks),
        }
        grad_rows.append(Row(f"B=1 N={xs.shape[1]} f64", name, math.nan, math.nan, 0, errs))
    report("gradient relative error (autograd vs central differences)", grad_rows, args)
    report("accuracy (B=16, N=1000, float64, 1 px noise)", acc_rows, args, baseline="ours")

    # RANSAC: time and success rate vs cv2.solvePnPRansac, B=16, N=1000, f64
    ransac_rows = []
    for frac in (0.3, 0.5):
        x, uv, K, R_gt, _ = make_problem(16, 1000, torch.float64, seed=7)
        g = torch.Generator().manual_seed(8)
        out = torch.rand(16, 1000, generator=g) < frac
        junk = torch.rand(16, 1000, 2, generator=g, dtype=torch.float64) * torch.tensor(
            [640.0, 480.0], dtype=torch.float64
        )
        uv = torch.where(out[..., None], junk, uv)
        case = f"B=16 N=1000 {int(100 * frac)}% outliers"

        def ours_ransac(x=x, uv=uv, K=K):
            return dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(0))

        def cv_ransac(x=x, uv=uv, K=K):
            Rs = []
            for b in range(16):
                _, rvec, _, _ = cv2.solvePnPRansac(
                    x[b].numpy(), uv[b].numpy(), K.numpy(), None, reprojectionError=8.0,
                    iterationsCount=1000, confidence=0.999,
                )  # fmt: skip
                Rs.append(cv2.Rodrigues(rvec)[0])
            return torch.from_numpy(np.stack(Rs))

        ok_ours = float((dro.rotation_angle_between(ours_ransac().R, R_gt) < 1.0).double().mean())
        ok_cv = float((dro.rotation_angle_between(cv_ransac(), R_gt) < 1.0).double().mean())
        ransac_rows.append(measure(ours_ransac, case, "ours", args.min_run_time, success=ok_ours))
        ransac_rows.append(
            measure(cv_ransac, case, "opencv_ransac", args.min_run_time, success=ok_cv)
        )
    report("pnp_ransac vs cv2.solvePnPRansac (success: rotation error < 1 deg)", ransac_rows, args)

    if not getattr(args, "quick", False):
        x, uv, K, _, _ = make_problem(16, 100_000, torch.float32, seed=5)
        mem = peak_memory_mb(fwd_bwd(ours, x, uv, K))
        print(f"\npeak memory, ours forward+backward, B=16 N=100000 float32: {mem:.0f} MiB")


if __name__ == "__main__":
    main()
