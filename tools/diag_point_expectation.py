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
import pickle
from typing import Any

import torch

from diffreg_ops.models import (
    ReferenceModel,
    evaluate,
    load_checkpoint,
    load_config,
    set_features,
)
from diffreg_ops.models._geometry import gather
from diffreg_ops.models.train import make_dataset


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
    torch.set_num_threads(1)
    model_cfg, data_cfg, train_cfg = load_config(args.config)
    data_cfg.test_root = args.root
    data = make_dataset(data_cfg, "test")
    base, _ = load_checkpoint(args.checkpoint)
    model = ReferenceModel(base.config.with_inference_settings(model_cfg))
    model.load_state_dict(base.state_dict())
    model.eval()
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
    with open(args.baseline, "rb") as f:
        first = pickle.load(f)
    s, s0 = ev.summary(), first.summary()
    lo, hi = ev.registration_recall_interval()
    d, dlo, dhi = ev.registration_recall_difference(first)
    print(
        f"tau {args.tau}: RR {100 * s.registration_recall:.1f} [{100 * lo:.1f}-{100 * hi:.1f}]"
        f", paired {100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]; IR"
        f" {100 * s.inlier_ratio:.1f} (baseline {100 * s0.inlier_ratio:.1f}), FMR"
        f" {100 * s.feature_matching_recall:.1f}, RRE {s.rre:.2f}, RTE {s.rte:.3f}"
    )


if __name__ == "__main__":
    main()
