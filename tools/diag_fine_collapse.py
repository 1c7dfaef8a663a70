"""Are a checkpoint's fine features still telling a patch pair's members apart?

For the predicted patch pairs of a few validation pairs (the learnt path's coarse matching),
prints the mean and the spread (standard deviation inside each patch pair, averaged) of the
pixel-point similarities the fine matching compares, and the mean cosine among a set's
pixels. Features that collapse (a set's members alike: the spread near 0, the cosine near
1) lower the fine circle loss and leave the fine matching to ties::

    python tools/diag_fine_collapse.py src/diffreg_ops/models/configs/reference.toml \\
        training/fine_attention/last.pt --root data/synthetic/val200_240
"""

from __future__ import annotations

import argparse

import torch
from _diag import load_run

from diffreg_ops.models import dual_softmax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint", nargs="+")
    ap.add_argument("--root", required=True)
    ap.add_argument("--pairs", type=int, default=4)
    args = ap.parse_args()
    for ckpt in args.checkpoint:
        model, data, _ = load_run(args.config, ckpt, args.root)
        b = data.batch(list(range(args.pairs)))
        cfg = model.config
        with torch.no_grad():
            e = model.encode(b.image, b.points, b.K, b.depth, torch.Generator().manual_seed(0))
            sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
            top = dual_softmax(sim, cfg.temperature).flatten(1).topk(cfg.test_patches, dim=1)
            nc = sim.shape[2]
            _, ps, qs = model._correspondences(e, top.indices // nc, top.indices % nc, top.values)
            f2, f3 = model._set_pair_features(e, ps, qs)
            s = f2 @ f3.transpose(-1, -2)
            cos = (f2 @ f2.transpose(-1, -2)).mean()
        print(
            f"{ckpt}: similarity mean {float(s.mean()):.3f}, spread inside a patch pair"
            f" {float(s.std(dim=(-1, -2)).mean()):.3f}; cosine among a set's pixels"
            f" {float(cos):.3f}"
        )


if __name__ == "__main__":
    main()
