"""What the coarse level can learn from which image input (a diagnostic, not a benchmark).

Trains the reference model's coarse level alone (encoders, attention and the coarse circle
loss; no fine level, DCT, BPnP or CSD) on the training pairs of a config, with one of
three inputs in place of the RGB image:

* ``image``: the RGB image (as the model is trained);
* ``depth``: the ground-truth depth map (an oracle: shows whether the architecture and the
  loss can learn the geometric matching at all);
* ``pred``: the depth of a small monocular depth U-Net, trained first on the training
  images (L1 on log depth; ``--depth-steps``), then frozen.

``--aux-depth W`` adds ``W`` times an L1 loss on log depth, read by a linear head from the
image encoder's fine features (dense depth supervision of the encoder, trained jointly), and
prints the running means of both losses every 50 steps. For scale: on the training pairs a
single global constant scores 0.243 and each image's own median 0.179.

Every ``--eval-every`` steps it prints, on 32 training and 32 held-out pairs, how the best
ground-truth node of each image patch (overlap > 0.2) ranks among the 256 nodes by coarse
similarity: the fraction ranked first, the median rank, the fraction in the top 5. The
identity-pose ray prior scores 15.9 %, 6, 42.3 % on the held-out pairs (docs/models.rst).

    python tools/diag_coarse_input.py CONFIG --input image|depth|pred [--steps 750]
                                     [--aux-depth W]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from diffreg_ops.data import SampleBatch as Batch
from diffreg_ops.losses import coarse_circle_loss
from diffreg_ops.models import (
    Encoding,
    ImageEncoder,
    PatchOverlaps,
    ReferenceModel,
    load_config,
    patch_overlaps,
)
from diffreg_ops.models.train import PreparedPairs, make_dataset


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1),
        nn.GroupNorm(4, c_out),
        nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, 1, 1),
        nn.GroupNorm(4, c_out),
        nn.ReLU(),
    )


class DepthUNet(nn.Module):
    """A 4-level U-Net: (B, 3, H, W) RGB -> (B, 1, H, W) log depth."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = width
        self.down = nn.ModuleList(
            [_block(3, w), _block(w, 2 * w, 2), _block(2 * w, 4 * w, 2), _block(4 * w, 8 * w, 2)]
        )
        self.up = nn.ModuleList([_block(12 * w, 4 * w), _block(6 * w, 2 * w), _block(3 * w, w)])
        self.head = nn.Conv2d(w, 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        skips = []
        x = image
        for block in self.down:
            x = block(x)
            skips.append(x)
        x = skips.pop()
        for block in self.up:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], 1))
        return self.head(x) + 1.0  # log depth around e = 2.7 m


def _batches(data: PreparedPairs, step: int, size: int) -> Batch:
    """The training batch of a step: epochs of a seeded permutation, as ``train`` does."""
    epoch, pos = divmod(step * size, len(data))
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(epoch))
    return data.batch(torch.cat((perm, perm))[pos : pos + size].tolist())


def train_depth(data: PreparedPairs, test: PreparedPairs, steps: int) -> DepthUNet:
    net = DepthUNet()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    running = 0.0
    for step in range(steps):
        b = _batches(data, step, 4)
        valid = b.depth > 0
        loss = (net(b.image) - b.depth.clamp_min(1e-3).log()).abs()[valid].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        running += loss.item()
        if (step + 1) % 500 == 0:
            print(f"depth U-Net, steps to {step + 1}: L1 {running / 500:.3f}", flush=True)
            running = 0.0
    net.eval()
    with torch.no_grad():
        errs = []
        for i in range(0, len(test), 12):
            b = test.batch(list(range(i, min(i + 4, len(test)))))
            valid = b.depth > 0
            rel = (net(b.image).exp() - b.depth).abs() / b.depth.clamp_min(1e-3)
            errs.append(rel[valid])
    print(f"depth U-Net, {steps} steps: held-out AbsRel {torch.cat(errs).mean().item():.3f}")
    return net


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("--input", choices=("image", "depth", "pred"), default="image")
    p.add_argument("--steps", type=int, default=750)
    p.add_argument("--depth-steps", type=int, default=1500)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument(
        "--depth-ckpt",
        default=None,
        help="with --input pred: load the depth U-Net from this file if it exists, else "
        "train it and save it there",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument(
        "--aux-depth",
        type=float,
        default=0.0,
        help="weight of an auxiliary L1 log-depth loss read linearly from the fine image "
        "features (dense depth supervision of the image encoder; 0: off)",
    )
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    mcfg, dcfg, _ = load_config(a.config)
    train, test = make_dataset(dcfg, "train"), make_dataset(dcfg, "test")
    mono = None
    if a.input == "pred":
        if a.depth_ckpt is not None and Path(a.depth_ckpt).exists():
            mono = DepthUNet()
            mono.load_state_dict(torch.load(a.depth_ckpt, weights_only=True))
            mono.eval()
        else:
            mono = train_depth(train, test, a.depth_steps)
            if a.depth_ckpt is not None:
                torch.save(mono.state_dict(), a.depth_ckpt)
    model = ReferenceModel(mcfg)
    depth_head = nn.Linear(mcfg.fine_dim, 1)
    params = list(model.parameters()) + (list(depth_head.parameters()) if a.aux_depth else [])
    opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=1e-4)

    def depth_loss(e: Encoding, b: Batch) -> torch.Tensor:
        """L1 on log depth at the fine grid (ground truth: valid-pixel mean of each cell)."""
        s = ImageEncoder.stride
        valid = (b.depth > 0).to(b.depth.dtype)
        num, den = F.avg_pool2d(b.depth * valid, s), F.avg_pool2d(valid, s)
        ok = den > 0.5
        target = (num / den.clamp_min(1e-6)).clamp_min(1e-3).log()
        pred = depth_head(e.fine_2d).transpose(1, 2).reshape(target.shape) + 1.0
        return (pred - target).abs()[ok].mean()

    def image_of(b: Batch) -> torch.Tensor:
        if a.input == "image":
            return b.image
        with torch.no_grad():
            depth = b.depth if mono is None else mono(b.image).exp()
        return (depth / 5.0).expand(-1, 3, -1, -1).contiguous()

    def overlaps(b: Batch) -> PatchOverlaps:
        with torch.no_grad():
            groups = model.point_encoder(b.points).groups
            return patch_overlaps(
                b.points,
                groups,
                b.depth,
                b.K,
                b.R,
                b.t,
                stride=ImageEncoder.stride,
                patch=ImageEncoder.patch,
            )

    @torch.no_grad()
    def ranks(data: PreparedPairs) -> str:
        model.eval()
        idx = list(range(0, len(data), max(1, len(data) // 32)))[:32]
        out = []
        for i in range(0, len(idx), 4):
            b = data.batch(idx[i : i + 4])
            gt = overlaps(b)
            e = model.encode(image_of(b), b.points, b.K)
            sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
            q = torch.minimum(gt.overlap_2d, gt.overlap_3d)
            best = sim.gather(-1, q.argmax(-1, keepdim=True))
            out.append((sim > best).sum(-1).float()[q.amax(-1) > 0.2])
        model.train()
        r = torch.cat(out)
        top1, top5 = (r == 0).float().mean().item(), (r < 5).float().mean().item()
        med = r.median().item()
        return f"top-1 {100 * top1:.1f} %, median rank {med:.0f}, top-5 {100 * top5:.1f} %"

    t0 = time.perf_counter()
    window: list[tuple[float, float]] = []  # (coarse, depth) losses, for the running means
    for step in range(a.steps + 1):
        if step % a.eval_every == 0 or step == a.steps:
            print(
                f"step {step} ({time.perf_counter() - t0:.0f} s), input {a.input}: "
                f"train {ranks(train)}; held-out {ranks(test)}",
                flush=True,
            )
        if step == a.steps:
            break
        b = _batches(train, step, 4)
        gt = overlaps(b)
        e = model.encode(image_of(b), b.points, b.K)
        loss = coarse_circle_loss(
            e.coarse_2d,
            e.coarse_3d,
            gt.overlap_2d,
            gt.overlap_3d,
            valid_2d=gt.pixel_valid,
            pos_overlap=mcfg.coarse_pos_overlap,
            neg_overlap=mcfg.coarse_neg_overlap,
        )
        if a.aux_depth:
            aux = depth_loss(e, b)
            window.append((loss.item(), aux.item()))
            loss = loss + a.aux_depth * aux
            if len(window) == 50:
                c_mean, d_mean = (sum(v) / 50 for v in zip(*window, strict=True))
                print(f"steps to {step}: coarse {c_mean:.3f}, depth L1 {d_mean:.3f}", flush=True)
                window.clear()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()


if __name__ == "__main__":
    main()
