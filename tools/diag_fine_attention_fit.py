"""Can attention inside each patch pair tell neighbouring pixels and points apart? A fresh
:class:`~diffreg_ops.models.FineAttention` fit offline on a checkpoint's frozen features.

Runs a checkpoint's learnt path (no verification) on validation pairs and keeps, for each
predicted patch pair, the fine features of its pixels and points, the pixels lifted with
the image's own depth (the module's input) and with the clean depth into the cloud frame
under the true pose (the truth), and the points. The module is fit on the first pairs with
the fine circle loss the model trains with (the model's radii; Adam, minibatches of 256
patch pairs) and tested on the rest: of the ``per_patch`` best pixel-point pairs of every
patch pair, the share whose point lies within 5 cm of the pixel's true point, before (the
checkpoint's own fine matching) and after::

    python tools/diag_fine_attention_fit.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
import torch.nn.functional as F
from _diag import load_run
from diag_dct_oracle import lifted_targets

from diffreg_ops import backproject_pixels, fine_circle_loss
from diffreg_ops.models import FineAttention, dual_softmax, evaluate
from diffreg_ops.models._geometry import gather

FIELDS = ("f2", "pos2", "valid2", "target", "ok", "f3", "pos3", "pixels", "depth", "K", "R", "t")


def collect(args: argparse.Namespace) -> tuple[list[dict[str, torch.Tensor]], Any]:
    """Per validation pair: its patch pairs' tensors (``FIELDS``); and the model's config."""
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    cfg = model.config
    seen: dict[str, Any] = {}
    rows: list[dict[str, torch.Tensor]] = []
    batch, correspondences = data.batch, model._correspondences

    def batch_hook(indices: list[int]) -> Any:
        seen["b"] = batch(indices)
        return seen["b"]

    def keep(e, patch_idx, node_idx, score):  # type: ignore[no-untyped-def]
        out = correspondences(e, patch_idx, node_idx, score)
        _, pixel_sets, point_sets = out
        b = seen["b"]
        n, k, s = pixel_sets.shape
        pixels = e.grid[pixel_sets]  # (B, K, S, 2)
        z = b.depth[:, 0, ::2, ::2].reshape(n, -1)
        z = torch.gather(z, 1, pixel_sets.reshape(n, -1)).reshape(n, k, s)
        flat = pixels.reshape(n, -1, 2)
        pos2 = backproject_pixels(flat, z.reshape(n, -1).clamp_min(1e-3), b.K).reshape(n, k, s, 3)
        target, ok = lifted_targets(b, flat)
        zt = b.depth_gt[:, 0, ::2, ::2].reshape(n, -1)
        zt = torch.gather(zt, 1, pixel_sets.reshape(n, -1)).reshape(n, k, s)
        points = b.points[:, : e.fine_3d.shape[1]]
        for i in range(n):
            rows.append(
                {
                    "f2": gather(e.fine_2d, pixel_sets)[i],
                    "pos2": pos2[i],
                    "valid2": z[i] > 0,
                    "target": target[i].reshape(k, s, 3),
                    "ok": ok[i].reshape(k, s),
                    "f3": gather(e.fine_3d, point_sets)[i],
                    "pos3": gather(points, point_sets)[i],
                    "pixels": pixels[i],
                    "depth": zt[i],
                    "K": b.K[i].expand(k, 3, 3),
                    "R": b.R[i].expand(k, 3, 3),
                    "t": b.t[i].expand(k, 3),
                }
            )
        return out

    data.batch = batch_hook  # type: ignore[method-assign]
    model._correspondences = keep  # type: ignore[method-assign]
    ev = evaluate(model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False)
    s = ev.summary()
    print(
        f"the checkpoint's learnt path: RR {100 * s.registration_recall:.1f}, IR"
        f" {100 * s.inlier_ratio:.1f}",
        flush=True,
    )
    return rows, cfg


def precision(
    y2: torch.Tensor, y3: torch.Tensor, d: dict[str, torch.Tensor], per: int, temp: float
) -> float:
    """Share of the ``per`` best pairs of each patch pair within 5 cm of the pixel's truth."""
    sim = F.normalize(y2, dim=-1) @ F.normalize(y3, dim=-1).transpose(-1, -2)
    scores = dual_softmax(sim, temp).flatten(1)
    top = scores.topk(per, dim=-1).indices
    g = y3.shape[1]
    i, j = top // g, top % g
    tgt = torch.gather(d["target"], 1, i[..., None].expand(-1, -1, 3))
    pts = torch.gather(d["pos3"], 1, j[..., None].expand(-1, -1, 3))
    ok = torch.gather(d["ok"], 1, i)
    return float((((tgt - pts).norm(dim=-1) < 0.05) & ok).float().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True, help="validation folder")
    ap.add_argument("--fit-pairs", type=int, default=150, help="pairs to fit on; the rest test")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--layers", type=int, default=1)
    ap.add_argument("--sigma", type=float, default=0.05)
    ap.add_argument("--lr", type=float, default=1e-3)
    args = ap.parse_args()
    torch.manual_seed(0)
    rows, cfg = collect(args)
    fit, test = (
        {f: torch.cat([r[f] for r in part]) for f in FIELDS}
        for part in (rows[: args.fit_pairs], rows[args.fit_pairs :])
    )
    print(f"{fit['f2'].shape[0]} patch pairs to fit on, {test['f2'].shape[0]} to test", flush=True)
    att = FineAttention(fit["f2"].shape[-1], args.layers, cfg.coarse_heads, args.sigma)
    opt = torch.optim.Adam(att.parameters(), lr=args.lr)

    def run(d: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        y2, y3 = att(
            d["f2"][None], d["pos2"][None], d["f3"][None], d["pos3"][None], d["valid2"][None]
        )
        return y2[0], y3[0]

    def report(step: int) -> None:
        with torch.no_grad():
            c2 = test["f2"] - test["f2"].mean(1, keepdim=True)
            c3 = test["f3"] - test["f3"].mean(1, keepdim=True)
            before = precision(c2, c3, test, cfg.per_patch, cfg.temperature)
            after = precision(*run(test), test, cfg.per_patch, cfg.temperature)
        print(f"step {step}: within 5 cm {100 * before:.1f} -> {100 * after:.1f} %", flush=True)

    report(0)
    n = fit["f2"].shape[0]
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, n, (256,))
        d = {f: v[idx] for f, v in fit.items()}
        y2, y3 = run(d)
        loss = fine_circle_loss(
            F.normalize(y2, dim=-1),
            F.normalize(y3, dim=-1),
            d["pixels"],
            d["depth"],
            d["pos3"],
            d["K"],
            d["R"],
            d["t"],
            pos_radius_3d=cfg.pos_radius_3d,
            neg_radius_3d=cfg.neg_radius_3d,
            pos_radius_2d=cfg.pos_radius_2d,
            neg_radius_2d=cfg.neg_radius_2d,
            squared=cfg.fine_squared,
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 250 == 0:
            print(f"  loss {float(loss):.3f}", flush=True)
        if step % 1000 == 0:
            report(step)


if __name__ == "__main__":
    main()
