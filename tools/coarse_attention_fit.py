"""Fit the coarse attention offline on a checkpoint's frozen encoder features.

The coarse attention is the only part of the model between the encoders and the coarse
matching, and nothing else reads its output: the fine level, DCT and the pose step see
the encoders' fine features only. So it can be fit on its own, on cached encoder outputs,
far faster than a training step of the whole model (which renders, runs CSD and RANSAC).

The tool caches, for the pairs of one or more folders, the tokens that enter the coarse
attention (image patch features and lifted centres, node features and positions) and the
ground-truth patch overlaps (clean depth), then fits a :class:`CoarseAttention` of
``--layers`` rounds with the coarse circle loss the model trains with. The rounds the
checkpoint has start from its weights, the new ones as the identity (their residual
outputs zeroed). Each ``--eval-every`` steps it prints the coarse loss and PIR (the share
of the ``test_patches`` best pairs by dual softmax whose smaller overlap exceeds 0.3) on
the held-out folder, and the checkpoint's own PIR there. ``--out`` writes a checkpoint:
the input one with the fitted attention (and ``coarse_layers``)::

    python tools/coarse_attention_fit.py reference.toml reference.pt \\
        --train data/synthetic/coarse_train_a --val data/synthetic/val200_240 \\
        --layers 4 --steps 3000 --out /tmp/w/coarse4.pt

``--sweep`` prints the checkpoint's own held-out PIR by the dual softmax's temperature and
the number of pairs kept instead (what ``coarse_temperature`` was chosen from). PIR here
ranks with ``temperature`` unless the config sets ``coarse_temperature``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
import types
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from _diag import load_run

from diffreg_ops import coarse_circle_loss
from diffreg_ops.models import CoarseAttention, dual_softmax, patch_overlaps
from diffreg_ops.models.encoders import ImageEncoder
from diffreg_ops.models.geometric import DistanceEmbedding

FIELDS = ("c2", "centres", "valid", "c3", "nodes", "ov2", "ov3", "pixel_valid")


class _Recorder(torch.nn.Module):
    """Stands in for the coarse attention: keeps its inputs, returns them unchanged."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: tuple[torch.Tensor, ...] = ()

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.seen = args
        return args[0], args[2]


@torch.no_grad()
def cache(model: Any, data: Any, batch_size: int) -> list[dict[str, torch.Tensor]]:
    """Per pair: the coarse attention's inputs and the ground-truth overlaps (float16)."""
    rec, attention = _Recorder(), model.coarse_attention
    model.coarse_attention = rec  # put back below
    rows = []
    for start in range(0, len(data), batch_size):
        b = data.batch(list(range(start, min(start + batch_size, len(data)))))
        gen = torch.Generator().manual_seed(0)  # as register() lifts the pixels
        e = model.encode(b.image, b.points, b.K, b.depth, gen)
        c2, centres, c3, nodes, valid = rec.seen
        gt = patch_overlaps(
            b.points,
            e.groups,
            b.depth_gt,
            b.K,
            b.R,
            b.t,
            stride=ImageEncoder.stride,
            patch=ImageEncoder.patch,
        )
        for i in range(c2.shape[0]):
            rows.append(
                {
                    "c2": c2[i],
                    "centres": centres[i],
                    "valid": valid[i],
                    "c3": c3[i],
                    "nodes": nodes[i],
                    "ov2": gt.overlap_2d[i].half(),
                    "ov3": gt.overlap_3d[i].half(),
                    "pixel_valid": gt.pixel_valid[i],
                }
            )
    model.coarse_attention = attention
    return rows


def stack(rows: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {f: torch.stack([r[f] for r in rows]) for f in FIELDS}


def _read_table(emb: DistanceEmbedding, x: torch.Tensor, step: float) -> torch.Tensor:
    """``emb.mlp(emb._sinusoid(x))`` for every entry of ``x`` (embedding units, >= 0), the MLP
    run on a grid of ``step`` only and interpolated linearly: ``(*x.shape, heads)``."""
    grid = torch.arange(int(float(x.max()) / step) + 2, dtype=x.dtype) * step
    table = emb.mlp(emb._sinusoid(grid, emb.dim))  # (G, heads)
    u = x / step
    i = u.floor().long()
    w = (u - i)[..., None]
    return table[i] * (1 - w) + table[i + 1] * w


def _table_bias(
    emb: DistanceEmbedding, positions: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """:class:`DistanceEmbedding`'s biases, its MLP read off a table of distances.

    Without offsets the bias is a function of one distance per head, so the MLP runs on a
    grid of 1/64 of ``sigma`` and the biases interpolate it linearly (the sinusoid's
    highest frequency is 1 per unit: an error near 1e-5 of the bias's scale), instead of
    running on all ``L^2`` pairs.
    """
    d = torch.cdist(positions, positions) / emb.sigma
    bias = _read_table(emb, d, 1.0 / 64).permute(0, 3, 1, 2)
    if valid is not None:
        bias = bias.masked_fill(~valid[:, None, None, :], -1e4)
    return bias


def fast(att: CoarseAttention) -> CoarseAttention:
    """``att`` with its distance biases from :func:`_table_bias` (same weights)."""
    for emb in (att.dist_2d, att.dist_3d):
        assert not emb.offsets  # offsets are not a function of the distance alone
        emb.forward = types.MethodType(_table_bias, emb)  # type: ignore[method-assign]
    return att


class AngleBias(DistanceEmbedding):
    """Per-head biases of the angles at each token between its pair and its neighbours.

    ``bias[b, h, i, j] = max_x MLP(sin_emb(theta_ijx / sigma))_h`` over the ``k`` nearest
    neighbours ``x`` of token ``i``, ``theta_ijx`` the angle between ``p_j - p_i`` and
    ``p_x - p_i`` (GeoTransformer's angular embedding, as a scalar bias per head; invariant
    to rigid motions): :class:`DistanceEmbedding`'s MLP on an angle in place of a distance,
    read off a table of angles (1-D). Its last layer starts at zero: added to a model's
    biases it changes nothing until it is fit.
    """

    def __init__(self, heads: int, k: int = 3, dim: int = 32, scale: float = 15.0) -> None:
        super().__init__(heads, sigma=1.0 / scale, dim=dim)
        self.k, self.scale = k, scale
        torch.nn.init.zeros_(self.mlp[2].weight)
        torch.nn.init.zeros_(self.mlp[2].bias)

    def forward(self, positions: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        d = torch.cdist(positions, positions)
        far = d.new_tensor(1e6)
        if valid is not None:  # invalid tokens are nobody's neighbours
            d = d.masked_fill(~valid[:, None, :], far)
        d = d + torch.eye(d.shape[-1], dtype=d.dtype) * far  # nor their own
        nb = d.topk(self.k, dim=-1, largest=False).indices  # (B, L, k)
        rel = positions[:, None, :, :] - positions[:, :, None, :]  # (B, i, j, 3)
        nbr = torch.gather(rel, 2, nb[..., None].expand(-1, -1, -1, 3))  # (B, i, k, 3)
        cos = F.normalize(rel, dim=-1) @ F.normalize(nbr, dim=-1).transpose(-1, -2)
        theta = torch.acos(cos.clamp(-1.0, 1.0)) * self.scale  # (B, i, j, k), 1 / sigma
        bias = _read_table(self, theta, 1.0 / 16).amax(dim=3)  # (B, i, j, heads)
        return bias.permute(0, 3, 1, 2)


class AngledAttention(CoarseAttention):
    """:class:`CoarseAttention` whose self-attention biases also read :class:`AngleBias`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        heads = self.dist_2d.mlp[2].out_features
        self.angle_2d, self.angle_3d = AngleBias(heads), AngleBias(heads)
        d2, d3 = self.dist_2d, self.dist_3d
        a2, a3 = self.angle_2d, self.angle_3d
        d2f, d3f = types.MethodType(_table_bias, d2), types.MethodType(_table_bias, d3)
        d2.forward = lambda p, v=None: d2f(p, v) + a2(p, v)  # type: ignore[method-assign]
        d3.forward = lambda p, v=None: d3f(p, v) + a3(p, v)  # type: ignore[method-assign]


def fitted_attention(model: Any, layers: int, angles: bool = False) -> CoarseAttention:
    """A ``layers``-round attention: the checkpoint's rounds, then identity rounds."""
    cfg = model.config
    old = model.coarse_attention
    att = (AngledAttention if angles else CoarseAttention)(
        cfg.coarse_dim,
        layers,
        cfg.coarse_heads,
        geometric=True,
        offsets=cfg.geometric_embedding == "offset",
    )
    own = old.state_dict()
    state = att.state_dict()
    for k, v in own.items():
        if k in state and state[k].shape == v.shape:
            state[k] = v.clone()
    att.load_state_dict(state)
    for block in att.blocks[len(old.blocks) :]:  # new rounds start as the identity
        torch.nn.init.zeros_(block.attn.out_proj.weight)
        torch.nn.init.zeros_(block.attn.out_proj.bias)
        torch.nn.init.zeros_(block.ff[2].weight)
        torch.nn.init.zeros_(block.ff[2].bias)
    return att if angles else fast(att)


def features(att: CoarseAttention, d: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The normalised, centred coarse features that the model matches."""
    x2, x3 = att(d["c2"], d["centres"], d["c3"], d["nodes"], d["valid"])
    x2, x3 = x2 - x2.mean(1, keepdim=True), x3 - x3.mean(1, keepdim=True)
    return F.normalize(x2, dim=-1), F.normalize(x3, dim=-1)


def loss_of(att: CoarseAttention, d: dict[str, torch.Tensor], cfg: Any) -> torch.Tensor:
    f2, f3 = features(att, d)
    return coarse_circle_loss(
        f2,
        f3,
        d["ov2"].float(),
        d["ov3"].float(),
        valid_2d=d["pixel_valid"],
        pos_overlap=cfg.coarse_pos_overlap,
        neg_overlap=cfg.coarse_neg_overlap,
        reduction="none",
    ).mean()


@torch.no_grad()
def val_loss(att: CoarseAttention, d: dict[str, torch.Tensor], cfg: Any, chunk: int = 8) -> float:
    """The coarse loss over all held-out pairs (in chunks: attention over 1200 tokens)."""
    n = d["c2"].shape[0]
    total = 0.0
    for s in range(0, n, chunk):
        part = {k: v[s : s + chunk] for k, v in d.items()}
        total += float(loss_of(att, part, cfg)) * part["c2"].shape[0]
    return total / n


@torch.no_grad()
def pir(
    att: CoarseAttention,
    d: dict[str, torch.Tensor],
    cfg: Any,
    temperature: float | None = None,
    num: int | None = None,
    chunk: int = 8,
) -> float:
    """PIR of the ``num`` (``test_patches``) best pairs by dual softmax at ``temperature``
    (the config's inference one; invalid patches never)."""
    temp = temperature or cfg.ranking_temperature
    hits = []
    for s in range(0, d["c2"].shape[0], chunk):
        part = {k: v[s : s + chunk] for k, v in d.items()}
        f2, f3 = features(att, part)
        sim = (f2 @ f3.transpose(1, 2)).masked_fill(~part["valid"][..., None], -10.0)
        top = dual_softmax(sim, temp).flatten(1).topk(num or cfg.test_patches, 1).indices
        ov = torch.minimum(part["ov2"], part["ov3"]).float().flatten(1)
        hits.append(torch.gather(ov, 1, top) > 0.3)
    return float(torch.cat(hits).float().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--train", nargs="+", required=True, help="folders to fit on")
    ap.add_argument("--val", required=True, help="held-out folder")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--angles", action="store_true", help="add AngleBias to the biases")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--cache-dir", default=None, help="keep the caches here")
    ap.add_argument("--sweep", action="store_true", help="PIR by temperature; no fit")
    ap.add_argument("--cache-only", action="store_true", help="cache --train and stop")
    ap.add_argument("--out", default=None, help="write the fitted checkpoint here")
    args = ap.parse_args()
    torch.manual_seed(0)
    model, val_data, train_cfg = load_run(args.config, args.checkpoint, args.val)
    cfg = model.config

    def cached(root: str) -> dict[str, torch.Tensor]:
        path = Path(args.cache_dir) / (Path(root).name + ".pt") if args.cache_dir else None
        if path is not None and path.exists():
            return torch.load(path)
        t0 = time.time()
        data = val_data if root == args.val else load_run(args.config, args.checkpoint, root)[1]
        d = stack(cache(model, data, train_cfg.eval_batch_size))
        print(f"cached {root}: {d['c2'].shape[0]} pairs in {time.time() - t0:.0f} s", flush=True)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(d, path)
        return d

    if args.cache_only:
        for root in args.train:
            cached(root)
        return
    val = cached(args.val)
    if args.sweep:  # the checkpoint's attention: PIR by temperature and pair count
        own = fast(copy.deepcopy(model.coarse_attention))
        for temp in (0.02, 0.05, 0.1, 0.2):
            row = [f"{100 * pir(own, val, cfg, temp, k):.1f}" for k in (128, 64, 32)]
            print(f"temperature {temp}: PIR of the best 128 / 64 / 32 pairs {' / '.join(row)}")
        return
    parts = [cached(r) for r in args.train]
    fit = {f: torch.cat([p[f] for p in parts]) for f in FIELDS}
    n = fit["c2"].shape[0]
    print(f"{n} pairs to fit on, {val['c2'].shape[0]} held out", flush=True)
    att = fitted_attention(model, args.layers, args.angles)
    own = fast(copy.deepcopy(model.coarse_attention))
    shipped, base_loss = pir(own, val, cfg), val_loss(own, val, cfg)
    print(f"checkpoint: val loss {base_loss:.4f}, PIR {100 * shipped:.1f}", flush=True)
    opt = torch.optim.AdamW(att.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    t0, running = time.time(), 0.0
    best = (shipped, None)
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, n, (args.batch,))
        loss = loss_of(att, {f: v[idx] for f, v in fit.items()}, cfg)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(att.parameters(), 5.0)
        opt.step()
        sched.step()
        running += float(loss)
        if step % args.eval_every == 0 or step == args.steps:
            vloss, p = val_loss(att, val, cfg), pir(att, val, cfg)
            print(
                f"step {step}: fit loss {running / args.eval_every:.4f}, val loss {vloss:.4f},"
                f" PIR {100 * p:.1f} (checkpoint {100 * shipped:.1f}), {time.time() - t0:.0f} s",
                flush=True,
            )
            running = 0.0
            if p > best[0]:
                best = (p, copy.deepcopy(att.state_dict()))
    if args.out:
        from diffreg_ops.models import save_checkpoint

        out = copy.deepcopy(model)
        out.config = dataclasses.replace(cfg, coarse_layers=args.layers)
        out.coarse_attention = att
        save_checkpoint(args.out, out, extra={"coarse_fit": vars(args)})
        print(f"wrote {args.out} (last step; best held-out PIR {100 * best[0]:.1f})")


if __name__ == "__main__":
    main()
