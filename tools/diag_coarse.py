"""Coarse-level diagnostic of a reference-model checkpoint (not a timing benchmark).

For every image patch that has a positive point patch (smaller-side overlap > 0.2), the rank
of its best ground-truth node among all nodes by coarse feature similarity (0 = first).
Prints the median rank and the shares ranked first and in the top 5, on every ``--every``-th
held-out pair of the config.

    python tools/diag_coarse.py src/diffreg_ops/models/configs/reference.toml \\
        src/diffreg_ops/models/checkpoints/reference.pt --every 5
"""

from __future__ import annotations

import argparse

import torch

from diffreg_ops.models import ReferenceModel, load_checkpoint, load_config, patch_overlaps
from diffreg_ops.models.train import PreparedPairs, make_dataset


def coarse_ranks(model: ReferenceModel, data: PreparedPairs, batch_size: int = 4) -> torch.Tensor:
    """Rank of the best ground-truth node of each positive image patch, over ``data``."""
    ranks = []
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            b = data.batch(list(range(start, min(start + batch_size, len(data)))))
            depth = b.depth if model.config.image_input == "rgbd" else None
            e = model.encode(b.image, b.points, b.K, depth, torch.Generator().manual_seed(0))
            gt = patch_overlaps(b.points, e.groups, b.depth, b.K, b.R, b.t)
            quality = torch.minimum(gt.overlap_2d, gt.overlap_3d)
            sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
            best = torch.gather(sim, 2, quality.argmax(-1, keepdim=True))
            ranks.append((sim > best).sum(-1)[quality.amax(-1) > 0.2])
    return torch.cat(ranks).float()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("checkpoint")
    p.add_argument("--every", type=int, default=5, help="use every k-th held-out pair")
    p.add_argument("--split", default="test", choices=("train", "test"))
    p.add_argument("--root", help="held-out / validation folder (default: the config's)")
    a = p.parse_args()
    torch.set_num_threads(1)
    _, data_cfg, _ = load_config(a.config)
    if a.root:
        data_cfg.test_root = a.root
    model, _ = load_checkpoint(a.checkpoint)
    full = make_dataset(data_cfg, a.split)
    idx = list(range(0, len(full), a.every))
    data = PreparedPairs(torch.utils.data.Subset(full.base, idx), data_cfg.num_points, full.seed)
    r = coarse_ranks(model, data)
    first, top5 = 100 * (r == 0).float().mean(), 100 * (r < 5).float().mean()
    print(
        f"{len(idx)} {a.split} pairs, {r.numel()} positive image patches: the best ground-truth "
        f"node ranks {r.median():.0f} (median) of {model.config.num_nodes}; first for "
        f"{first:.1f} %, top 5 for {top5:.1f} %"
    )


if __name__ == "__main__":
    main()
