"""Do the match scores rank the matches by correctness? IR of each pair's most confident share.

Runs a checkpoint's learnt path (no verification) as ``diffreg-ops eval`` does and, for each
pair, sorts its correspondences by their score (``Registration.weight``) and reports the IR
(the evaluator's definition, 5 cm on the clean depth) of the top fraction ``q``, averaged over
pairs, beside the IR of RANSAC's inliers (for reference only: those are chosen by the pose)::

    python tools/diag_confidence.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240
"""

from __future__ import annotations

import argparse

import torch
from _diag import load_run

from diffreg_ops.metrics import inlier_ratio
from diffreg_ops.models import evaluate

FRACTIONS = (1.0, 0.75, 0.5, 0.35, 0.25, 0.15)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True)
    args = ap.parse_args()
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    seen: dict[str, object] = {}
    rows: dict[str, list[torch.Tensor]] = {f"{q:g}": [] for q in FRACTIONS}
    rows["inliers"] = []
    batch, register = data.batch, model.register

    def batch_hook(indices: list[int]):  # type: ignore[no-untyped-def]
        seen["b"] = batch(indices)
        return seen["b"]

    def keep(*a, **kw):  # type: ignore[no-untyped-def]
        reg = register(*a, **kw)
        b = seen["b"]
        n = reg.pixels.shape[0]
        fine_depth = b.depth_gt[:, 0, ::2, ::2]  # type: ignore[attr-defined]
        u = (reg.pixels[..., 0] / 2).round().long()
        v = (reg.pixels[..., 1] / 2).round().long()
        z = fine_depth[torch.arange(n)[:, None], v, u]
        cam = (b.K, b.R, b.t)  # type: ignore[attr-defined]
        order = reg.weight.argsort(dim=1, descending=True)
        m = order.shape[1]
        for q in FRACTIONS:
            top = order[:, : max(1, round(q * m))]
            pts = torch.gather(reg.points_3d, 1, top[..., None].expand(-1, -1, 3))
            pix = torch.gather(reg.pixels, 1, top[..., None].expand(-1, -1, 2))
            rows[f"{q:g}"].append(inlier_ratio(pts, pix, torch.gather(z, 1, top), *cam))
        for i in range(n):
            sel = reg.inliers[i]
            one = [c[i : i + 1] for c in cam]
            ir = inlier_ratio(
                reg.points_3d[i : i + 1, sel], reg.pixels[i : i + 1, sel], z[i : i + 1, sel], *one
            )
            rows["inliers"].append(ir)
        return reg

    data.batch = batch_hook  # type: ignore[method-assign]
    model.register = keep  # type: ignore[method-assign]
    ev = evaluate(model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False)
    s = ev.summary()
    print(f"learnt path: RR {100 * s.registration_recall:.1f}, IR {100 * s.inlier_ratio:.1f}")
    for name, vals in rows.items():
        print(f"  top {name}: IR (mean over pairs) {100 * float(torch.cat(vals).mean()):.1f} %")


if __name__ == "__main__":
    main()
