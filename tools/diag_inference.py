"""Evaluate one checkpoint under several inference settings (a sweep on validation pairs).

Each ``--set`` is one row: comma-separated ``key=value`` overrides of the checkpoint's
:class:`~diffreg_ops.models.ModelConfig` (inference keys such as ``test_patches``,
``ransac_threshold``, ``coarse_verify``, ``verify_threshold``; training is unchanged).
Choose settings on a validation folder, never on the held-out pairs::

    diffreg-ops make-data --out data/synthetic/val --scenes 10 --pairs-per-scene 4 \\
        --seed 3000 --split test
    python tools/diag_inference.py src/diffreg_ops/models/configs/reference.toml \\
        src/diffreg_ops/models/checkpoints/reference.pt --root data/synthetic/val \\
        --set coarse_verify=0 --set coarse_verify=0.3,verify_threshold=3 \\
        --set "fine_verify=0.1;0.06;0.04"

``--depth-error`` hands the RGB-D model a degraded depth map (every row): the sensor depth
times ``exp(n)``, ``n`` a smooth random field (bilinear from a 4 x 5 grid of normal values
of standard deviation ``--depth-error``; per pixel about 0.8 of it), times a global factor
``--depth-scale``, zeros kept. It measures how good a depth estimate (a monocular
network's, for an RGB-only model) must be for the RGB-D pipeline to register. The metrics
still use the true depth.

Every row after the first also prints its RR's 95 % bootstrap interval over pairs and its
RR minus the first row's with a *paired* bootstrap interval (the same pairs drawn for
both): put the baseline setting first.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import torch

from diffreg_ops.models import ReferenceModel, evaluate, load_checkpoint, load_config
from diffreg_ops.models.train import make_dataset


def _overrides(text: str, config: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        key, value = item.split("=", 1)
        old = getattr(config, key)
        if isinstance(old, tuple):  # radii etc.: "0.1;0.06;0.04" ("" for the empty tuple)
            out[key] = tuple(float(v) for v in value.split(";") if v)
        else:
            out[key] = value.lower() == "true" if isinstance(old, bool) else type(old)(value)
    return out


def degrade_depth(
    depth: torch.Tensor, error: float, scale: float, generator: torch.Generator
) -> torch.Tensor:
    """``depth`` (B, 1, H, W) times ``scale * exp(n)``, ``n`` bilinear from a 4 x 5 grid of
    normal values of standard deviation ``error``."""
    b, _, h, w = depth.shape
    coarse = torch.randn(b, 1, 4, 5, generator=generator, dtype=depth.dtype) * error
    n = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)
    return depth * scale * torch.exp(n)


def _with_depth_error(model: ReferenceModel, error: float, scale: float) -> None:
    """Make ``model.register`` see the degraded depth (a fixed seed per row)."""
    register, gen = model.register, torch.Generator().manual_seed(0)

    def degraded(image, points, K, depth=None, **kw):  # type: ignore[no-untyped-def]
        return register(image, points, K, degrade_depth(depth, error, scale, gen), **kw)

    model.register = degraded  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", help="held-out / validation folder (default: the config's)")
    ap.add_argument("--set", action="append", default=[], help="key=value,... (one row each)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--depth-error", type=float, default=0.0, help="smooth log-depth error std")
    ap.add_argument("--depth-scale", type=float, default=1.0, help="global depth factor")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model_cfg, data_cfg, train_cfg = load_config(args.config)
    if args.root:
        data_cfg.test_root = args.root
    data = make_dataset(data_cfg, "test")
    base, _ = load_checkpoint(args.checkpoint)
    # as diffreg-ops eval: the architecture is the checkpoint's, how it runs the config's
    base.config = base.config.with_inference_settings(model_cfg)
    degraded = args.depth_error > 0 or args.depth_scale != 1.0
    if degraded and base.config.image_input != "rgbd":
        ap.error("--depth-error / --depth-scale need an RGB-D checkpoint")
    print(f"{len(data)} pairs of {data_cfg.test_root}; checkpoint {args.checkpoint}")
    print(f"{'setting':48s} {'PIR':>6s} {'IR':>6s} {'FMR':>6s} {'RR':>6s} {'RRE':>6s} {'RTE':>6s}")
    first = None
    for row in args.set or [""]:
        cfg = dataclasses.replace(base.config, **_overrides(row, base.config))
        model = ReferenceModel(cfg)
        model.load_state_dict(base.state_dict())
        if degraded:
            _with_depth_error(model, args.depth_error, args.depth_scale)
        t0 = time.perf_counter()
        ev = evaluate(model, data, batch_size=train_cfg.eval_batch_size, progress=False)
        s = ev.summary()
        lo, hi = ev.registration_recall_interval()
        paired = ""
        if first is None:
            first = ev
        else:
            d, dlo, dhi = ev.registration_recall_difference(first)
            paired = f" {100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
        print(
            f"{row or 'checkpoint settings':48s} {100 * s.patch_inlier_ratio:6.1f} "
            f"{100 * s.inlier_ratio:6.1f} {100 * s.feature_matching_recall:6.1f} "
            f"{100 * s.registration_recall:6.1f} {s.rre:6.2f} {s.rte:6.3f}"
            f"  [{100 * lo:.1f}-{100 * hi:.1f}]{paired} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
