"""Move each fine match's point to an expectation over its patch pair's point group.

The 3-D counterpart of the sub-pixel expectation: the matched point is replaced by
``sum_j p_j x_j`` over the ``G`` points of its patch pair's group, ``p`` the softmax (at
temperature ``--tau``) of the matched pixel's similarity to each of them (the fine level's
centred, normalised features). At inference only, on the learnt path (no verification); the
result is paired against a cached evaluation of the same checkpoint on the same pairs
(``tools/ablation.py --cache``)::

    python tools/diag_point_expectation.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240 --tau 0.1 \\
        --baseline CACHE/res240_8192-XXXX.pkl
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
from _diag import load_run, paired_summary

from diffreg_ops.models import ReferenceModel, evaluate, set_features
from diffreg_ops.models._geometry import gather


def expected_points(
    model: ReferenceModel,
    e: Any,
    corr: Any,
    points: torch.Tensor,
    pixel_sets: torch.Tensor,
    point_sets: torch.Tensor,
    tau: float,
) -> torch.Tensor:
    """(B, M, 3) the expectation of each match's point over its patch pair's group."""
    g, s = point_sets.shape[-1], pixel_sets.shape[-1]
    centre = model.config.centre_features
    f2 = set_features(e.fine_2d, pixel_sets, centre).flatten(1, 2)  # (B, Kp S, C)
    f3 = set_features(e.fine_3d, point_sets, centre)  # (B, Kp, G, C)
    pair = corr.patch_pair  # (B, M)
    pos = (gather(pixel_sets, pair) == corr.pixel_idx[..., None]).to(torch.int64).argmax(-1)
    f2m = gather(f2, pair * s + pos)  # (B, M, C) the matched pixel's feature
    f3m = gather(f3.flatten(2), pair).unflatten(-1, (g, -1))  # (B, M, G, C)
    p = ((f3m * f2m[:, :, None]).sum(-1) / tau).softmax(-1)
    return (p[..., None] * gather(points, gather(point_sets, pair))).sum(2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True, help="validation folder")
    ap.add_argument("--tau", type=float, default=0.1)
    ap.add_argument("--baseline", required=True, help="a pickled evaluation to pair with")
    args = ap.parse_args()
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    correspondences, offsets, sets = model._correspondences, model._offsets, {}

    def stash(e, patch_idx, node_idx, score):  # type: ignore[no-untyped-def]
        out = correspondences(e, patch_idx, node_idx, score)
        sets["pixels"], sets["points"] = out[1], out[2]
        return out

    def expectation(e, corr, points, K, valid=None):  # type: ignore[no-untyped-def]
        x, off = offsets(e, corr, points, K, valid)
        y = expected_points(model, e, corr, points, sets["pixels"], sets["points"], args.tau)
        return y.to(x.dtype), off

    model._correspondences, model._offsets = stash, expectation  # type: ignore[method-assign]
    ev = evaluate(model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False)
    print(f"tau {args.tau}: {paired_summary(ev, args.baseline)}")


if __name__ == "__main__":
    main()
