"""Probes of the RGB-only model's levers (diagnostics, not shipped models).

Each variant trains the ``rgb.toml`` recipe with one change, patched into
:class:`~diffreg_ops.models.ReferenceModel` in this process only, and ``rank`` prints the
coarse ranking of :func:`diag_coarse.coarse_ranks` (pass the same ``--variant``):

- ``relative``: no absolute position cues. The RGB-only model embeds each token's absolute
  ray (image) or ray and depth (cloud); here the point encoder sees relative coordinates
  only (``PointEncoder(absolute=False)``) and the coarse attention is the geometric one of
  the RGB-D model, its self-attention biased by the pairwise distances of the nodes and, on
  the image side, of the patch rays ``(x, y, 1)`` scaled to 3.4 m (the pairs' median
  depth). The matching must then come from the content alone.
- ``depth``: auxiliary supervision of the image encoder by the pair's depth: two 1x1
  heads predict the log depth of each patch (from the coarse features) and of each fine
  pixel (from the fine features), L1 on the valid pixels, added to the loss.

    python tools/diag_rgb_probes.py train runs/rgb_relative 300 --variant relative
    python tools/diag_rgb_probes.py rank runs/rgb_relative/last.pt --variant relative \\
        --root data/synthetic/val
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

import diffreg_ops.models.model as model_module
from diffreg_ops.models import ModelConfig, load_checkpoint, load_config
from diffreg_ops.models.attention import CoarseAttention
from diffreg_ops.models.encoders import PointEncoder
from diffreg_ops.models.train import make_dataset, train

DEPTH = 3.4  # metres: the median depth of the synthetic pairs
CONFIG = Path(__file__).resolve().parents[1] / "src/diffreg_ops/models/configs/rgb.toml"


class _RayDistanceAttention(nn.Module):
    """The geometric coarse attention, the image side placed on its rays at ``DEPTH``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.inner = CoarseAttention(
            cfg.coarse_dim, cfg.coarse_layers, cfg.coarse_heads, geometric=True
        )

    def forward(self, f2, rays, f3, nodes, valid=None):  # type: ignore[no-untyped-def]
        pos = torch.cat((rays, torch.ones_like(rays[..., :1])), -1) * DEPTH
        return self.inner(f2, pos, f3, nodes, valid)


def _patch_relative() -> None:
    init = model_module.ReferenceModel.__init__

    def patched(self, config=None, **kw):  # type: ignore[no-untyped-def]
        init(self, config, **kw)
        cfg = self.config
        self.point_encoder = PointEncoder(
            cfg.coarse_dim, cfg.fine_dim, cfg.num_nodes, cfg.group_size, cfg.knn,
            cfg.radius, absolute=False,
        )  # fmt: skip
        self.coarse_attention = _RayDistanceAttention(cfg)

    model_module.ReferenceModel.__init__ = patched  # type: ignore[method-assign]
    model_module.ray_depth = lambda nodes: nodes  # the attention gets the nodes' positions


def _log_depth_l1(pred: torch.Tensor, depth: torch.Tensor, cell: int) -> torch.Tensor:
    """L1 of ``pred`` (B, 1, H/cell, W/cell) to the mean log depth of each cell's valid
    pixels, over the cells with any."""
    ok = (depth > 0).to(depth.dtype)
    num = F.avg_pool2d(torch.log(depth.clamp_min(1e-3)) * ok, cell)
    den = F.avg_pool2d(ok, cell)
    has = (den > 0).to(depth.dtype)
    return ((pred - num / den.clamp_min(1e-6)).abs() * has).sum() / has.sum().clamp_min(1)


def _patch_depth() -> None:
    init, forward = model_module.ReferenceModel.__init__, model_module.ReferenceModel.forward

    def patched(self, config=None, **kw):  # type: ignore[no-untyped-def]
        init(self, config, **kw)
        self.depth_coarse = nn.Conv2d(self.config.coarse_dim, 1, 1)
        self.depth_fine = nn.Conv2d(self.config.fine_dim, 1, 1)
        self._seen = []
        self.image_encoder.register_forward_hook(lambda m, i, o: self._seen.append(o))

    def patched_forward(self, image, points, K, depth, R_gt, t_gt, generator=None):  # type: ignore[no-untyped-def]
        self._seen.clear()
        out = forward(self, image, points, K, depth, R_gt, t_gt, generator)
        img = self._seen[0]
        aux = _log_depth_l1(self.depth_coarse(img.coarse), depth, 8)
        aux = aux + _log_depth_l1(self.depth_fine(img.fine), depth[..., ::2, ::2], 1)
        return out._replace(loss=out.loss + aux)

    model_module.ReferenceModel.__init__ = patched  # type: ignore[method-assign]
    model_module.ReferenceModel.forward = patched_forward  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=("train", "rank"))
    ap.add_argument("path", help="train: the output folder; rank: a checkpoint")
    ap.add_argument("steps", nargs="?", type=int, default=300)
    ap.add_argument("--root", default="data/synthetic/val")
    ap.add_argument("--variant", choices=("relative", "depth"), required=True)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    (_patch_relative if a.variant == "relative" else _patch_depth)()
    model_cfg, data_cfg, train_cfg = load_config(CONFIG)
    if a.command == "train":
        train_cfg.out_dir, train_cfg.steps, train_cfg.threads = a.path, a.steps, a.threads
        train(model_cfg, data_cfg, train_cfg, progress=False)
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from diag_coarse import coarse_ranks

    torch.set_num_threads(a.threads)
    data_cfg.test_root = a.root
    model, state = load_checkpoint(a.path)
    r = coarse_ranks(model, make_dataset(data_cfg, "test"))
    print(
        f"step {state['step']}: the best ground-truth node first for "
        f"{100 * (r == 0).float().mean():.1f} %, top 5 for {100 * (r < 5).float().mean():.1f} %,"
        f" median rank {r.median():.0f} of {model.config.num_nodes}"
    )


if __name__ == "__main__":
    main()
