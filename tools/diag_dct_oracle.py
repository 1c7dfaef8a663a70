"""How far a DCT head that moves a matched point among its neighbours could go: an oracle.

Each fine match's point ``x`` (learnt path, no verification) is replaced by one of:

- ``--mode knn``: the one of its ``--k`` nearest cloud points that lies nearest to the
  match's pixel lifted with the ground-truth depth under the true pose (what a perfect
  :class:`~diffreg_ops.NeighbourCorrespondenceTuning` could choose);
- ``--mode reach``: that lifted point itself where it lies within ``--reach`` metres of ``x``
  (a perfect offset of bounded length);
- ``--mode feat``: the one of its ``--k`` nearest points whose fine feature is most similar
  to the pixel's (no oracle, no training: what the features already know), or their softmax
  expectation at temperature ``--tau`` when it is > 0.

The result is paired against a cached evaluation of the same checkpoint on the same pairs
(``tools/ablation.py --cache``)::

    python tools/diag_dct_oracle.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240 --mode knn --k 16 \\
        --baseline CACHE/res240_8192-XXXX.pkl
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
from _diag import load_run, paired_summary

from diffreg_ops.camera import backproject_pixels, transform_points
from diffreg_ops.models import evaluate, knn, set_features
from diffreg_ops.models._geometry import gather


def lifted_targets(b: Any, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, M, 3) each pixel lifted with the clean depth into the cloud's frame; (B, M) valid."""
    fine = b.depth_gt[:, 0, ::2, ::2]
    u, v = (pixels[..., 0] / 2).round().long(), (pixels[..., 1] / 2).round().long()
    z = fine[torch.arange(fine.shape[0])[:, None], v, u]
    ok = z > 0
    cam = backproject_pixels(pixels, torch.where(ok, z, torch.ones_like(z)), b.K)
    R_inv = b.R.transpose(-1, -2)
    return transform_points(cam, R_inv, -(R_inv @ b.t[..., None])[..., 0]), ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True, help="validation folder")
    ap.add_argument("--mode", choices=["knn", "reach", "feat"], default="knn")
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--reach", type=float, default=0.05)
    ap.add_argument("--tau", type=float, default=0.0)
    ap.add_argument("--baseline", required=True, help="a pickled evaluation to pair with")
    args = ap.parse_args()
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    seen: dict[str, Any] = {}
    batch, correspondences, offsets = data.batch, model._correspondences, model._offsets

    def batch_hook(indices: list[int]) -> Any:
        seen["b"] = batch(indices)
        return seen["b"]

    def stash(e, patch_idx, node_idx, score):  # type: ignore[no-untyped-def]
        out = correspondences(e, patch_idx, node_idx, score)
        seen["e"], seen["pixel_sets"] = e, out[1]
        return out

    moves: list[torch.Tensor] = []

    def oracle(e, corr, points, K, valid=None):  # type: ignore[no-untyped-def]
        x, off = offsets(e, corr, points, K, valid)
        target, ok = lifted_targets(seen["b"], corr.pixels)
        nbrs = knn(x, points, args.k)  # (B, M, k), x itself first
        cand = gather(points, nbrs)  # (B, M, k, 3)
        if args.mode == "knn":
            pick = (cand - target[:, :, None]).norm(dim=-1).argmin(-1)
            y = torch.take_along_dim(cand, pick[..., None, None], dim=2)[:, :, 0]
        elif args.mode == "reach":
            y = torch.where(((target - x).norm(dim=-1) < args.reach)[..., None], target, x)
        else:
            pixel_sets = seen["pixel_sets"]
            s = pixel_sets.shape[-1]
            f2 = set_features(e.fine_2d, pixel_sets, True).flatten(1, 2)
            pos = gather(pixel_sets, corr.patch_pair) == corr.pixel_idx[..., None]
            f2m = gather(f2, corr.patch_pair * s + pos.to(torch.int64).argmax(-1))
            sim = (set_features(e.fine_3d, nbrs, True) * f2m[:, :, None]).sum(-1)
            if args.tau > 0:
                y = ((sim / args.tau).softmax(-1)[..., None] * cand).sum(2)
            else:
                y = torch.take_along_dim(cand, sim.argmax(-1)[..., None, None], dim=2)[:, :, 0]
        y = torch.where(ok[..., None], y, x)
        moves.append((y - x).norm(dim=-1)[ok])
        return y, torch.zeros_like(off)

    data.batch = batch_hook  # type: ignore[method-assign]
    model._correspondences, model._offsets = stash, oracle  # type: ignore[method-assign]
    ev = evaluate(model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False)
    print(
        f"{args.mode} (k {args.k}, reach {args.reach}, tau {args.tau}):"
        f" {paired_summary(ev, args.baseline)}; median move"
        f" {1000 * torch.cat(moves).median().item():.1f} mm"
    )


if __name__ == "__main__":
    main()
