"""Does the learned CSD prior say anything about a pose?  Ranking and descent, measured.

On held-out pairs (never trained on), with the learned prior
(:func:`diffreg_ops.models.load_trained_prior`) and the image's own latents:

1. **Ranking.** The CSD residual norm (``CSDOutput.residual_norm``, mean of ``--draws``
   draws of ``(t, eps)``; the same draws for every pose of a pair; over the whole image,
   ``mask`` = 1) of the depth rendered under the true pose, against poses perturbed by
   ``theta`` degrees about a random axis and ``4 theta`` cm along a random direction
   (per pair; 5 deg goes with 20 cm). A pair is ranked right when the truth's norm is the
   lower one.
2. **Descent.** From a perturbation of ``--start-deg`` / ``--start-cm``, the pose is refined
   by CSD alone (``--step-draws`` new ``(t, eps)`` draws at every step), the CSD gradient
   reaching the pose through :func:`diffreg_ops.render_depth` with ``gradient="warp"`` (all
   six DOF) or ``"z"`` (the release's z-buffer gradient). ``csd`` is CSD's injected residual
   (the Jacobian of the prior skipped); ``exact`` is the true gradient of the same denoising
   error, back-propagated through the prior; ``random`` steps along random directions (the
   baseline: what a gradient without information does). The optimiser is ``ngd`` (the
   default: steps of ``--eta`` pose-error units, 1 deg = 4 cm, along the normalised
   gradient, shrinking by ``--decay`` every step) or ``adam``. Also reported: the cosine
   between the first step's descent direction and the direction to the truth.

Writes a table to stdout, and with ``--png`` a plot of the ranking curve::

    python tools/csd_signal.py --root data/synthetic/test --png docs/_static/csd_signal.png
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

import diffreg_ops as dro
from diffreg_ops.data import MatrDataset
from diffreg_ops.metrics import relative_rotation_error, relative_translation_error
from diffreg_ops.models import load_trained_prior
from diffreg_ops.models.train import PreparedPairs, _float32

LADDER = (0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0)  # degrees; translation 4 cm per degree
CM_PER_DEG_UNITS = 25.0  # metres -> pose-error units: 1 deg is worth 4 cm


def _unit(g: torch.Generator, n: int) -> torch.Tensor:
    v = torch.randn(n, 3, generator=g)
    return v / v.norm(dim=1, keepdim=True)


def perturb(
    R: torch.Tensor, t: torch.Tensor, deg: float, cm: float, axis: torch.Tensor, dirs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate the camera by ``deg`` about ``axis`` (left-multiplied) and shift ``t`` by
    ``cm`` along ``dirs``: (B, 3, 3), (B, 3)."""
    dR = dro.axis_angle_to_matrix(axis * math.radians(deg))
    return dR @ R, t + dirs * cm / 100.0


def residuals(
    csd: Any, latents: torch.Tensor, depth: torch.Tensor, draws: int, seed: int
) -> torch.Tensor:
    """(B,) mean residual norm over ``draws`` draws, the same draws for the same seed."""
    B = latents.shape[0]
    z = latents.repeat_interleave(draws, 0)
    d = depth.repeat_interleave(draws, 0)
    out = csd(z, d, mask=torch.ones_like(d), generator=torch.Generator().manual_seed(seed))
    return out.residual_norm.view(B, draws).mean(1)


def ranking(
    csd: Any, to_latents: Any, batch: Any, draws: int, seed: int, size: tuple[int, int]
) -> torch.Tensor:
    """(B, 1 + len(LADDER)) residuals: the truth, then each perturbation of the ladder."""
    B = batch.image.shape[0]
    g = torch.Generator().manual_seed(seed)
    axis, dirs = _unit(g, B), _unit(g, B)
    latents = to_latents(batch.image)
    rows = []
    for deg in (0.0, *LADDER):
        R, t = perturb(batch.R, batch.t, deg, 4.0 * deg, axis, dirs)
        depth = dro.render_depth(batch.points, R, t, batch.K, size)
        rows.append(residuals(csd, latents, depth, draws, seed + 1))
    return torch.stack(rows, 1)


def _step_direction(
    csd: Any,
    latents: torch.Tensor,
    batch: Any,
    R0: torch.Tensor,
    t0: torch.Tensor,
    w: torch.Tensor,
    dt: torch.Tensor,
    *,
    kind: str,
    gradient: str,
    draws: int,
    gen: torch.Generator,
    size: tuple[int, int],
) -> torch.Tensor:
    """(B, 6) minus the gradient wrt ``(w, dt)`` in pose-error units (deg, 4 cm); for
    ``random``, a random direction."""
    B = w.shape[0]
    if kind == "random":
        return torch.randn(B, 6, generator=gen)
    w = w.detach().requires_grad_(True)
    dt = dt.detach().requires_grad_(True)
    R = dro.axis_angle_to_matrix(w) @ R0
    depth = dro.render_depth(batch.points, R, t0 + dt, batch.K, size, gradient=gradient)
    depth = depth.repeat_interleave(draws, 0)
    # exact: the whole image's residual, back-propagated through the prior (``csd`` is the
    # op with jacobian="full"); csd: the injected residual on the rendered pixels
    mask = torch.ones_like(depth) if kind == "exact" else None
    loss = csd(latents, depth, mask=mask, generator=gen).loss
    gw, gt = torch.autograd.grad(loss, (w, dt))
    # the gradient wrt coordinates (w in deg, dt in units of 4 cm) is (gw pi / 180, gt / 25)
    return -torch.cat([gw * (math.pi / 180.0), gt / CM_PER_DEG_UNITS], 1)


def descent(
    csd: Any,
    to_latents: Any,
    batch: Any,
    *,
    deg: float,
    cm: float,
    steps: int,
    kind: str,
    gradient: str,
    seed: int,
    size: tuple[int, int],
    optimizer: str = "ngd",
    eta: float = 0.2,
    decay: float = 0.9,
    rot_weight: float = 1.0,
    lr_rot: float = 2e-3,
    lr_t: float = 5e-3,
    draws: int = 1,
    fixed: bool = False,
) -> tuple[torch.Tensor, ...]:
    """RRE (deg) and RTE (m) before and after ``steps`` CSD steps, and the cosine between
    the first descent direction and the direction to the truth: five (B,) tensors.

    ``ngd``: ``x <- x + eta decay^k d / |d|`` in pose-error units (w in degrees, dt in
    units of 4 cm), ``d`` the step direction with its rotation part scaled by
    ``rot_weight`` (a diagonal preconditioner); ``adam``: Adam on ``(w, dt)`` with the
    learning rates ``lr_rot`` (radians) and ``lr_t`` (metres). ``fixed`` reuses the same
    ``draws`` draws of ``(t, eps)`` at every step, so that the descent minimises one fixed
    sample of the residual (the one the ranking compares)."""
    B = batch.image.shape[0]
    g = torch.Generator().manual_seed(seed)
    axis, dirs = _unit(g, B), _unit(g, B)
    R0, t0 = perturb(batch.R, batch.t, deg, cm, axis, dirs)
    to_truth = -torch.cat([axis * deg, dirs * cm / 100.0 * CM_PER_DEG_UNITS], 1)
    w = torch.zeros(B, 3, requires_grad=True)
    dt = torch.zeros(B, 3, requires_grad=True)
    opt = torch.optim.Adam([{"params": [w], "lr": lr_rot}, {"params": [dt], "lr": lr_t}])
    latents = to_latents(batch.image).repeat_interleave(draws, 0)
    gen = torch.Generator().manual_seed(seed + 1)
    cosine = torch.zeros(B)
    for k in range(steps):
        if fixed:
            gen = torch.Generator().manual_seed(seed + 1)
        d = _step_direction(
            csd,
            latents,
            batch,
            R0,
            t0,
            w,
            dt,
            kind=kind,
            gradient=gradient,
            draws=draws,
            gen=gen,
            size=size,
        )
        d[:, :3] *= rot_weight
        if k == 0:
            cosine = torch.nn.functional.cosine_similarity(d, to_truth, dim=1)
        if optimizer == "adam":
            opt.zero_grad()
            w.grad = -d[:, :3] * (math.pi / 180.0)
            dt.grad = -d[:, 3:] / CM_PER_DEG_UNITS
            opt.step()
            continue
        step = eta * decay**k * d / d.norm(dim=1, keepdim=True).clamp_min(1e-30)
        with torch.no_grad():
            w += step[:, :3] * (math.pi / 180.0)
            dt += step[:, 3:] / CM_PER_DEG_UNITS
    with torch.no_grad():
        R1, t1 = dro.axis_angle_to_matrix(w) @ R0, t0 + dt

    def err(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return relative_rotation_error(R, batch.R), relative_translation_error(t, batch.t)

    return (*err(R0, t0), *err(R1, t1), cosine)


def plot(path: Path, ladder: tuple[float, ...], med: list[float], frac: list[float]) -> None:
    """Two panels: median relative residual increase, and the fraction ranked right."""
    from PIL import Image, ImageDraw

    W, H, pad = 720, 300, 48
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    panels = (
        ("median (r_pert / r_true - 1), %", [100 * m for m in med]),
        ("pairs ranked right, %", [100 * f for f in frac]),
    )
    pw = (W - 3 * pad) // 2
    for k, (title, ys) in enumerate(panels):
        x0, y0, x1, y1 = pad + k * (pw + pad), pad, pad + k * (pw + pad) + pw, H - pad
        d.rectangle((x0, y0, x1, y1), outline="black")
        d.text((x0, 8), title, fill="black")
        fmt = ".0f" if k else ".2g"
        lo, hi = (0.0, 100.0) if k else (min(0.0, min(ys)), max(ys) * 1.1 or 1.0)
        xs = [x0 + (x1 - x0) * (v / max(ladder)) for v in ladder]
        pts = [(x, y1 - (y1 - y0) * (y - lo) / (hi - lo)) for x, y in zip(xs, ys, strict=True)]
        d.line(pts, fill=(31, 119, 180), width=2)
        for (x, y), v, y_val in zip(pts, ladder, ys, strict=True):
            d.ellipse((x - 3, y - 3, x + 3, y + 3), fill=(31, 119, 180))
            d.text((x - 8, y1 + 4), f"{v:g}", fill="black")
            d.text((x + 4, y - 14), format(y_val, fmt), fill="gray")
        d.text((x0, y1 + 20), "perturbation: deg (and 4 cm per deg)", fill="black")
        d.text((x0 - 40, y0), format(hi, fmt), fill="black")
        d.text((x0 - 40, y1 - 10), format(lo, fmt), fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", default=None, help="prior folder (default: the shipped one)")
    ap.add_argument("--root", default="data/synthetic/test", help="held-out folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--pairs", type=int, default=0, help="first N pairs (0: all)")
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--draws", type=int, default=16)
    ap.add_argument("--t-range", type=float, nargs=2, default=(0.02, 0.5))
    ap.add_argument("--weighting", default="sds")
    ap.add_argument("--steps", type=int, default=12, help="descent steps (0: no descent)")
    ap.add_argument("--step-draws", type=int, default=8, help="(t, eps) draws per step")
    ap.add_argument("--fixed-draws", action="store_true", help="the same step draws at every step")
    ap.add_argument("--start-deg", type=float, default=3.0)
    ap.add_argument("--start-cm", type=float, default=10.0)
    ap.add_argument("--optimizer", choices=("ngd", "adam"), default="ngd")
    ap.add_argument("--eta", type=float, default=0.2, help="ngd first step, pose-error units")
    ap.add_argument("--decay", type=float, default=0.9, help="ngd step decay per step")
    ap.add_argument(
        "--rot-weight", type=float, default=1.0, help="scale of the step's rotation part"
    )
    ap.add_argument("--lr-rot", type=float, default=2e-3, help="Adam lr, radians")
    ap.add_argument("--lr-t", type=float, default=5e-3, help="Adam lr, metres")
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["exact:warp", "exact:z", "csd:warp", "csd:z", "random:warp"],
        help="descents: csd (the injected residual), exact (the residual's true gradient, "
        "through the prior) or random (random directions), with render_depth's warp or z "
        "gradient",
    )
    ap.add_argument("--num-points", type=int, default=2048)
    ap.add_argument("--png", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    prior, to_latents, alphas = load_trained_prior(args.prior)
    ops = {
        jac: dro.ControlSideScoreDistillation(
            prior, alphas, t_range=tuple(args.t_range), weighting=args.weighting, jacobian=jac
        )
        for jac in ("skip", "full")
    }
    csd = ops["skip"]
    data = PreparedPairs(MatrDataset(args.root, args.split, image_scale=1.0), args.num_points, 1)
    n = len(data) if args.pairs <= 0 else min(args.pairs, len(data))
    batches = [
        _float32([data[i] for i in range(s, min(s + args.batch, n))])
        for s in range(0, n, args.batch)
    ]
    size = tuple(batches[0].image.shape[-2:])
    print(f"{n} pairs of {args.root}; draws {args.draws}, t_range {tuple(args.t_range)}")

    t0 = time.perf_counter()
    res = torch.cat(
        [ranking(csd, to_latents, b, args.draws, 17 * i, size) for i, b in enumerate(batches)]
    )
    rel = res[:, 1:] / res[:, :1] - 1
    med = rel.median(0).values.tolist()
    frac = (res[:, 1:] > res[:, :1]).float().mean(0).tolist()
    print(f"ranking ({time.perf_counter() - t0:.0f} s):")
    print(f"{'deg / cm':>10s} {'ranked right':>13s} {'median rel. increase':>21s}")
    for v, f, m in zip(LADDER, frac, med, strict=True):
        print(f"{v:5.1f}/{4 * v:<4.0f} {100 * f:12.1f}% {100 * m:20.2f}%")
    report: dict[str, Any] = {
        "pairs": n,
        "draws": args.draws,
        "t_range": list(args.t_range),
        "ladder_deg": list(LADDER),
        "ranked_right": frac,
        "median_relative_increase": med,
    }
    if args.png:
        plot(Path(args.png), LADDER, med, frac)

    for mode in args.modes if args.steps > 0 else []:
        kind, gradient = mode.split(":")
        t0 = time.perf_counter()
        errs = [
            descent(
                ops["full" if kind == "exact" else "skip"],
                to_latents,
                b,
                deg=args.start_deg,
                cm=args.start_cm,
                steps=args.steps,
                kind=kind,
                gradient=gradient,
                seed=31 * i,
                size=size,
                optimizer=args.optimizer,
                eta=args.eta,
                decay=args.decay,
                rot_weight=args.rot_weight,
                lr_rot=args.lr_rot,
                lr_t=args.lr_t,
                draws=args.step_draws,
                fixed=args.fixed_draws,
            )
            for i, b in enumerate(batches)
        ]
        rre0, rte0, rre1, rte1, cos = (torch.cat([e[k] for e in errs]) for k in range(5))
        # pose error as one number: RRE in degrees + RTE in units of 4 cm per degree
        before, after = rre0 + rte0 * CM_PER_DEG_UNITS, rre1 + rte1 * CM_PER_DEG_UNITS
        better = (after < before).float().mean().item()
        sec = time.perf_counter() - t0
        print(
            f"descent {mode}, {args.optimizer}, {args.steps} steps ({sec:.0f} s): "
            f"lowered the pose error on {100 * better:.1f}% of pairs; median RRE "
            f"{rre0.median():.2f} -> {rre1.median():.2f} deg, RTE {100 * rte0.median():.1f} -> "
            f"{100 * rte1.median():.1f} cm; first step towards the truth: cosine mean "
            f"{cos.mean():.2f}, > 0 on {100 * (cos > 0).float().mean():.0f}% of pairs"
        )
        report[f"descent_{mode}"] = {
            "steps": args.steps,
            "optimizer": args.optimizer,
            "rot_weight": args.rot_weight,
            "step_draws": args.step_draws,
            "fixed_draws": args.fixed_draws,
            "lowered": better,
            "rre_before": rre0.median().item(),
            "rre_after": rre1.median().item(),
            "rte_before": rte0.median().item(),
            "rte_after": rte1.median().item(),
            "cosine_mean": cos.mean().item(),
            "cosine_positive": (cos > 0).float().mean().item(),
        }
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
