"""Do the fine features tell a matched point's neighbours apart? The equivariant DCT head fit
offline on them.

Runs a checkpoint's learnt path (no verification) on validation pairs and keeps, for each
predicted fine match whose pixel has depth, the pixel's fine feature, the features and
relative positions of the matched point's ``--k`` nearest cloud points and the offset to
its pixel lifted with the ground-truth depth under the true pose. A fresh
:class:`~diffreg_ops.NeighbourCorrespondenceTuning` is then fit to these offsets on the
first pairs with the features frozen (the offset loss, ``--mu`` on the offset's length;
Adam, minibatches of 2048 matches) and tested on the rest: the share of matches within
5 cm of their target before and after, beside what the best of the ``k`` points would
give, and the share that the head brings closer. First it prints how alike the features
of a point and of its neighbours are, and where the neighbour nearest the target ranks
among the ``k`` by the pixel's similarity (raw, and centred on the neighbourhood's mean
point feature; 0 is the most similar, chance is ``(k - 1) / 2``)::

    python tools/diag_dct_head_fit.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240 --mu 0.5
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
import torch.nn.functional as F
from _diag import load_run
from diag_dct_oracle import lifted_targets

from diffreg_ops import NeighbourCorrespondenceTuning
from diffreg_ops.models import evaluate, knn
from diffreg_ops.models._geometry import gather


def collect(
    args: argparse.Namespace,
) -> tuple[list[tuple[torch.Tensor, ...]], list[torch.Tensor]]:
    """Per pair: (f2 (M, C), neighbour features (M, k, C), x_j - x (M, k, 3), target - x);
    per batch: the median cosine of fine pixel features 2, 4 and 8 px apart (3,)."""
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    seen: dict[str, Any] = {}
    rows: list[tuple[torch.Tensor, ...]] = []
    smooth: list[torch.Tensor] = []
    batch, offsets = data.batch, model._offsets

    def batch_hook(indices: list[int]) -> Any:
        seen["b"] = batch(indices)
        return seen["b"]

    def keep(e, corr, points, K, valid=None):  # type: ignore[no-untyped-def]
        x, off = offsets(e, corr, points, K, valid)
        target, ok = lifted_targets(seen["b"], corr.pixels)
        nbrs = knn(x, points, args.k)
        f2 = F.normalize(gather(e.fine_2d, corr.pixel_idx), dim=-1)
        fn = F.normalize(gather(e.fine_3d, nbrs), dim=-1)
        rel = gather(points, nbrs) - x[:, :, None]
        hf, wf = e.fine_shape
        grid = F.normalize(e.fine_2d, dim=-1).reshape(x.shape[0], hf, wf, -1)
        smooth.append(
            torch.stack([(grid[:, s:] * grid[:, :-s]).sum(-1).median() for s in (1, 2, 4)])
        )
        for i in range(x.shape[0]):
            rows.append((f2[i][ok[i]], fn[i][ok[i]], rel[i][ok[i]], (target - x)[i][ok[i]]))
        return x, off

    data.batch = batch_hook  # type: ignore[method-assign]
    model._offsets = keep  # type: ignore[method-assign]
    evaluate(model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False)
    return rows, smooth


def feature_stats(fit: list[torch.Tensor]) -> None:
    """Print how alike neighbouring points' features are and how the right one ranks."""
    f2, fn, rel, target = fit
    cos = (fn[:, :1] * fn).sum(-1).median(0).values[1:]
    dist = rel.norm(dim=-1).median(0).values[1:]
    print(
        f"cos(point, its j-th neighbour), j = 1..{cos.shape[0]}: {cos.min():.3f}-{cos.max():.3f}"
        f" (the neighbours a median {1000 * dist[0]:.0f}-{1000 * dist[-1]:.0f} mm away)"
    )
    best = (rel - target[:, None]).norm(dim=-1).argmin(-1, keepdim=True)
    mean = fn.mean(1, keepdim=True)
    for name, a, b in (
        ("raw", f2, fn),
        ("centred", F.normalize(f2 - mean[:, 0], dim=-1), F.normalize(fn - mean, dim=-1)),
    ):
        sim = (a[:, None] * b).sum(-1)
        rank = (sim > sim.gather(1, best)).sum(-1).float().mean()
        print(f"the best neighbour's rank by the pixel's {name} similarity: {rank:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True, help="validation folder")
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--mu", type=float, default=0.5, help="the offset loss's length weight")
    ap.add_argument("--fit-pairs", type=int, default=150, help="pairs to fit on; the rest test")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--hidden", type=int, default=64)
    args = ap.parse_args()
    torch.manual_seed(0)
    rows, smooth = collect(args)
    c2, c4, c8 = torch.stack(smooth).median(0).values.tolist()
    print(f"cos of fine pixel features 2 / 4 / 8 px apart: {c2:.3f} / {c4:.3f} / {c8:.3f}")
    fit, test = (
        [torch.cat([r[i] for r in part]) for i in range(4)]
        for part in (rows[: args.fit_pairs], rows[args.fit_pairs :])
    )
    head = NeighbourCorrespondenceTuning(fit[0].shape[-1], args.hidden)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)

    def offsets(f2: torch.Tensor, fn: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        zero = rel.new_zeros(rel.shape[0], 1, 3)  # the matched point at the origin
        return head(f2[:, None], fn[:, None], zero, rel[:, None])[:, 0]

    def report(step: int) -> None:
        with torch.no_grad():
            target, off = test[3], offsets(*test[:3])
            before, after = target.norm(dim=-1), (target - off).norm(dim=-1)
            best = (test[2] - target[:, None]).norm(dim=-1).amin(-1)
        print(
            f"step {step}: within 5 cm {100 * (before < 0.05).float().mean():.1f} ->"
            f" {100 * (after < 0.05).float().mean():.1f} % (best of {args.k}:"
            f" {100 * (best < 0.05).float().mean():.1f} %); closer"
            f" {100 * (after < before).float().mean():.1f} %; median move"
            f" {1000 * off.norm(dim=-1).median():.1f} mm",
            flush=True,
        )

    print(f"{fit[0].shape[0]} matches to fit on, {test[0].shape[0]} to test")
    feature_stats(fit)
    report(0)
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, fit[0].shape[0], (2048,))
        f2, fn, rel, target = (a[idx] for a in fit)
        off = offsets(f2, fn, rel)
        loss = ((target - off).norm(dim=-1) + args.mu * off.norm(dim=-1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 1000 == 0:
            report(step)


if __name__ == "__main__":
    main()
