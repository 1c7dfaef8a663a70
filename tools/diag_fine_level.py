"""How precise the fine level is, and what a precise one would give the learnt pose path.

On held-out or validation pairs, with the 3-D verification off (the learnt path:
``coarse_pnp`` then the fine level's PnP-RANSAC and BPnP), it prints:

* the pixel error of the fine matches (matched pixel to the true projection of the
  matched point), beside the error of the patch's centre pixel for the same points (what
  a fine level that knows nothing inside the patch would give), for the predicted patch
  pairs and for ground-truth ones (``--oracle-coarse`` pairs);
* what the DCT offsets do to the predicted matches (the points whose pixel has depth): the
  offsets' length, and the 3-D distance of the point from its pixel lifted with the true
  depth under the true pose (IR's test, 5 cm) without and with the offset;
* where the visible points of the ground-truth patch pairs' groups project: the share
  inside their image patch, and inside the 3 x 3 patches around it (``fine_window = 3``);
* RR (bootstrap 95 % interval over pairs) of the coarse PnP's pose alone, of the full path,
  and of the full path with each fine match's pixel replaced by its point's true
  projection (an oracle of the fine level's precision, the same points kept)::

    python tools/diag_fine_level.py src/diffreg_ops/models/configs/reference.toml \\
        src/diffreg_ops/models/checkpoints/reference.pt --root data/synthetic/val
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from diffreg_ops.camera import backproject_pixels, project_points
from diffreg_ops.data.clouds import nearest_pixel_visibility
from diffreg_ops.metrics import RegistrationEvaluator, registration_rmse
from diffreg_ops.models import coarse_pnp, load_checkpoint, load_config, patch_centre_pixels
from diffreg_ops.models._geometry import gather
from diffreg_ops.models.encoders import ImageEncoder
from diffreg_ops.models.evaluation import _best_overlap
from diffreg_ops.models.matching import dual_softmax, subpixel_expectation, subpixel_pixels
from diffreg_ops.models.train import make_dataset
from diffreg_ops.ransac import pnp_ransac


def _quantiles(x: torch.Tensor) -> str:
    q = torch.quantile(x, torch.tensor([0.25, 0.5, 0.75])).tolist()
    return f"{q[0]:5.2f} {q[1]:5.2f} {q[2]:5.2f}   <2 px {100 * (x < 2).float().mean():4.1f} %"


def _matches(model, e, pi, ni, score, subpixel):  # type: ignore[no-untyped-def]
    """The fine matches of the pairs ``(pi, ni)``; with ``subpixel``, at expected pixels."""
    cfg = model.config
    corr, pixel_sets, point_sets = model._correspondences(e, pi, ni, score)
    if subpixel:
        expected = subpixel_expectation(
            e.fine_2d,
            e.fine_3d,
            pixel_sets,
            point_sets,
            e.grid,
            cfg.temperature,
            cfg.centre_features,
        )
        corr = corr._replace(pixels=subpixel_pixels(corr, expected, point_sets, cfg.per_patch))
    return corr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", help="held-out / validation folder (default: the config's)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--subpixel", action="store_true", help="the matches' expected pixels")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model_cfg, data_cfg, _ = load_config(args.config)
    if args.root:
        data_cfg.test_root = args.root
    data = make_dataset(data_cfg, "test")
    model, _ = load_checkpoint(args.checkpoint)
    keys = (
        "coarse_pnp",
        "verify_candidates",
        "verify_threshold",
        "ransac_hypotheses",
        "fine_window",
    )
    model.config = dataclasses.replace(
        model.config, coarse_verify=0.0, fine_verify=(), **{k: getattr(model_cfg, k) for k in keys}
    )
    cfg = model.config
    if not cfg.coarse_pnp > 0:
        ap.error("the config's coarse_pnp is 0: this diagnoses the coarse-PnP path")
    gen = torch.Generator().manual_seed(0)
    errors: dict[str, list[torch.Tensor]] = {
        k: []
        for k in (
            "fine",
            "centre",
            "o_fine",
            "o_centre",
            "offset",
            "raw_3d",
            "dct_3d",
            "in_patch",
            "in_window",
        )
    }
    evs = {k: RegistrationEvaluator() for k in ("coarse PnP alone", "full path", "oracle pixels")}
    stride, patch = ImageEncoder.stride, ImageEncoder.patch
    for start in range(0, len(data), 4):
        b = data.batch(list(range(start, min(start + 4, len(data)))))
        n = b.image.shape[0]
        width = b.image.shape[-1]
        with torch.no_grad():
            e = model.encode(b.image, b.points, b.K, b.depth, torch.Generator().manual_seed(0))
            sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
            if e.patch_valid is not None:
                sim = sim.masked_fill(~e.patch_valid[..., None], -10.0)
            scores = dual_softmax(sim, cfg.temperature)
            seed = coarse_pnp(
                scores,
                e.nodes,
                b.K,
                width,
                patch,
                candidates=cfg.verify_candidates,
                threshold=cfg.coarse_pnp,
                num_hypotheses=cfg.ransac_hypotheses,
                generator=gen,
            )
            nc = scores.shape[-1]
            flat = scores.flatten(1)
            top = flat.topk(cfg.test_patches, dim=1).indices
            pi, ni = top // nc, top % nc
            corr = _matches(model, e, pi, ni, torch.gather(flat, 1, top), args.subpixel)
            x, off = model._offsets(e, corr, b.points, b.K)
            pix = corr.pixels.expand(n, -1, -1)
            fine_depth = b.depth_gt[:, 0, ::stride, ::stride].flatten(1)
            z = torch.gather(fine_depth, 1, corr.pixel_idx.expand(n, -1))
            lifted = backproject_pixels(pix, z, b.K, b.R, b.t)
            has = z > 0
            errors["offset"].append(off.norm(dim=-1)[has])
            errors["raw_3d"].append((x - lifted).norm(dim=-1)[has])
            errors["dct_3d"].append((x + off - lifted).norm(dim=-1)[has])
            if cfg.use_dct:
                x = x + off
            truth, _ = project_points(x, b.K, b.R, b.t)
            full = pnp_ransac(
                x,
                pix,
                b.K,
                threshold=cfg.verify_threshold,
                pose_init=(seed.R, seed.t),
                generator=gen,
            )
            oracle = pnp_ransac(
                x,
                truth,
                b.K,
                threshold=cfg.verify_threshold,
                pose_init=(seed.R, seed.t),
                generator=gen,
            )
            vis = nearest_pixel_visibility(x, b.depth, b.K, b.R, b.t, 0.05).visible
            centre = patch_centre_pixels(torch.gather(pi, 1, corr.patch_pair), width, patch)
            errors["fine"].append((pix - truth).norm(dim=-1)[vis])
            errors["centre"].append((centre - truth).norm(dim=-1)[vis])
            # ground-truth patch pairs: the fine level on its own
            o = _best_overlap(b, e.groups)
            otop = o.flatten(1).topk(cfg.test_patches, dim=1).indices
            opi, oni = otop // nc, otop % nc
            oc = _matches(model, e, opi, oni, torch.gather(flat, 1, otop), args.subpixel)
            ox = model._offsets(e, oc, b.points, b.K)[0]
            otruth, _ = project_points(ox, b.K, b.R, b.t)
            ovis = nearest_pixel_visibility(ox, b.depth, b.K, b.R, b.t, 0.05).visible
            ocentre = patch_centre_pixels(torch.gather(opi, 1, oc.patch_pair), width, patch)
            errors["o_fine"].append((oc.pixels.expand(n, -1, -1) - otruth).norm(dim=-1)[ovis])
            errors["o_centre"].append((ocentre - otruth).norm(dim=-1)[ovis])
            # where the ground-truth pairs' group points project: inside the patch, or
            # inside the 3 x 3 patches around it (fine_window = 3)
            gx = gather(b.points, gather(e.groups, oni).flatten(1))  # (B, K G, 3)
            guv, _ = project_points(gx, b.K, b.R, b.t)
            gvis = nearest_pixel_visibility(gx, b.depth, b.K, b.R, b.t, 0.05).visible
            gcentre = patch_centre_pixels(opi, width, patch).repeat_interleave(cfg.group_size, 1)
            off_centre = (guv - gcentre).abs().amax(dim=-1)[gvis]
            errors["in_patch"].append((off_centre <= patch / 2).float())
            errors["in_window"].append((off_centre <= 3 * patch / 2).float())
        for name, sol in zip(evs, (seed, full, oracle), strict=True):
            rmse = registration_rmse(b.points, sol.R, sol.t, b.R, b.t)
            for i, scene in enumerate(b.scene):
                evs[name].add(scene, inlier_ratio=[0.0], rmse=rmse[i : i + 1], rre=[0.0], rte=[0.0])
    err = {k: torch.cat(v) for k, v in errors.items()}
    print(f"{len(data)} pairs of {data_cfg.test_root}; {args.checkpoint}; stride {stride}")
    print("pixel error of the visible matched points (px): quartiles")
    print(f"  predicted pairs, fine match      {_quantiles(err['fine'])}")
    print(f"  predicted pairs, patch centre    {_quantiles(err['centre'])}")
    print(f"  ground-truth pairs, fine match   {_quantiles(err['o_fine'])}")
    print(f"  ground-truth pairs, patch centre {_quantiles(err['o_centre'])}")

    print(
        f"visible points of the ground-truth pairs' groups: {100 * err['in_patch'].mean():.1f} %"
        f" project inside their patch, {100 * err['in_window'].mean():.1f} % inside the 3 x 3"
        " patches around it"
    )

    def _metres(x: torch.Tensor) -> str:
        q = (100 * torch.quantile(x, torch.tensor([0.25, 0.5, 0.75]))).tolist()
        return (
            f"{q[0]:5.1f} {q[1]:5.1f} {q[2]:5.1f}   <5 cm {100 * (x < 0.05).float().mean():4.1f} %"
        )

    print("DCT on the predicted matches (cm): quartiles")
    print(f"  offset length                    {_metres(err['offset'])}")
    print(f"  point to lifted pixel, raw       {_metres(err['raw_3d'])}")
    print(f"  point to lifted pixel, with DCT  {_metres(err['dct_3d'])}")
    for name, ev in evs.items():
        rr = ev.summary().registration_recall
        low, high = ev.registration_recall_interval()
        print(f"RR {name:18s} {100 * rr:5.1f} % ({100 * low:.1f}-{100 * high:.1f})")


if __name__ == "__main__":
    main()
