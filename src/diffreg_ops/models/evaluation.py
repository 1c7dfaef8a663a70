"""Evaluation of the reference model: the paper's metrics on held-out pairs (``diffreg-ops eval``).

:func:`evaluate` registers every pair of a dataset and fills a
:class:`~diffreg_ops.metrics.RegistrationEvaluator`; :func:`evaluate_command` is the CLI's
``eval``: a config, a checkpoint, the table.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Literal

import torch

from ..metrics import (
    RegistrationEvaluator,
    inlier_ratio,
    patch_inlier_ratio,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)
from .matching import patch_overlaps
from .model import ReferenceModel
from .train import (
    DataConfig,
    PreparedPairs,
    load_checkpoint,
    load_config,
    make_dataset,
    resolve_device,
)

__all__ = ["evaluate", "evaluate_command", "evaluate_config"]


def _best_overlap(b: Any, groups: torch.Tensor) -> torch.Tensor:
    """(B, P, N_c) the smaller of a patch pair's two ground-truth overlaps (clean depth)."""
    gt = patch_overlaps(b.points, groups, b.depth_gt, b.K, b.R, b.t)
    return torch.minimum(gt.overlap_2d, gt.overlap_3d)


def evaluate(
    model: ReferenceModel,
    data: PreparedPairs,
    *,
    batch_size: int = 4,
    use_dct: bool | None = None,
    verify: bool | None = None,
    seed: int = 0,
    progress: bool = True,
    device: str | torch.device = "cpu",
    oracle_coarse: bool = False,
    prior_sigma: float | None = None,
    protocol: Literal["diffreg", "2d3dmatr"] = "diffreg",
) -> RegistrationEvaluator:
    """Register every pair of ``data`` and collect the paper's metrics per scene.

    IR: share of correspondences within 5 cm (ground-truth depth at the pixel); FMR: IR >=
    10 %; RR: RMSE of the cloud under the two poses < 10 cm; RRE / RTE over the registered
    pairs; PIR: share of matched patch pairs with ground-truth overlap > 0.3 (the smaller of
    the two sides'; a pair matched twice counts twice). The model reads the sensor's
    ``depth``; IR and PIR use the clean ``depth_gt`` (the same map on real data).

    Args:
        model: the model.
        data: held-out pairs.
        batch_size: pairs per forward pass.
        use_dct: override ``model.config.use_dct``.
        verify: ``False`` turns the geometric verification of the coarse matches off.
        seed: RANSAC seed.
        progress: show a tqdm bar.
        device: where to run.
        oracle_coarse: replace the predicted patch pairs by the ``test_patches`` best
            ground-truth pairs (largest smaller-side overlap): a diagnostic that measures
            everything after the coarse level on its own.
        prior_sigma: override ``model.config.coarse_prior_sigma`` (the identity-pose
            prior on the coarse scores; 0: none).
        protocol: ``"diffreg"`` (our metric definitions) or ``"2d3dmatr"`` (2D3D-MATR's
            ``eval.py``: see :class:`~diffreg_ops.metrics.EvaluationProtocol`).

    Returns:
        A filled :class:`~diffreg_ops.metrics.RegistrationEvaluator` (``.table()`` prints the
        paper's table).
    """
    from tqdm import tqdm

    model = model.to(device).eval()
    ev = RegistrationEvaluator(protocol=protocol)
    p = ev.protocol
    gen = torch.Generator(device=device).manual_seed(seed)
    for start in tqdm(range(0, len(data), batch_size), desc="eval", disable=not progress):
        b = data.batch(list(range(start, min(start + batch_size, len(data))))).to(
            torch.device(device)
        )
        rgbd = model.config.image_input == "rgbd"
        pairs = None
        if oracle_coarse:  # the ground-truth pairs of the encoder's (deterministic) nodes
            groups = model.point_encoder(b.points).groups
            o = _best_overlap(b, groups)
            top = o.flatten(1).topk(min(model.config.test_patches, o[0].numel()), dim=1).indices
            nc = groups.shape[1]
            pairs = (top // nc, top % nc)
        reg = model.register(
            b.image,
            b.points,
            b.K,
            b.depth if rgbd else None,
            use_dct=use_dct,
            verify=verify,
            generator=gen,
            patch_pairs=pairs,
            prior_sigma=prior_sigma,
        )
        if not oracle_coarse:
            o = _best_overlap(b, reg.groups)
        fine_depth = b.depth_gt[:, 0, ::2, ::2]
        u = (reg.pixels[..., 0] / 2).round().long()
        v = (reg.pixels[..., 1] / 2).round().long()
        pix_depth = fine_depth[torch.arange(b.image.shape[0])[:, None], v, u]
        ir = inlier_ratio(
            reg.points_3d,
            reg.pixels,
            pix_depth,
            b.K,
            b.R,
            b.t,
            invalid_depth=p.invalid_depth,
            depth_limit=p.depth_limit,
        )
        rmse = registration_rmse(b.points, reg.R, reg.t, b.R, b.t)
        ov = o[torch.arange(o.shape[0])[:, None], reg.patch_idx, reg.node_idx]
        pairs_idx = (reg.patch_idx, reg.node_idx) if p.pir_unique_pairs else None
        pir = patch_inlier_ratio(ov, threshold=p.pir_threshold, pair_indices=pairs_idx)
        rre = relative_rotation_error(reg.R, b.R, method=p.rre_method)
        rte = relative_translation_error(reg.t, b.t)
        for i, scene in enumerate(b.scene):
            ev.add(
                scene,
                inlier_ratio=ir[i : i + 1],
                rmse=rmse[i : i + 1],
                rre=rre[i : i + 1],
                rte=rte[i : i + 1],
                patch_inlier_ratio=pir[i : i + 1],
            )
    return ev


def evaluate_config(
    config: str | Path,
    checkpoint: str | Path,
    use_dct: bool | None = None,
    progress: bool = True,
    verify: bool | None = None,
    oracle_coarse: bool = False,
    prior_sigma: float | None = None,
    protocol: Literal["diffreg", "2d3dmatr"] = "diffreg",
    test_root: str | None = None,
) -> RegistrationEvaluator:
    """:func:`evaluate` a checkpoint as a config runs it (what ``diffreg-ops eval`` prints).

    The architecture and weights are the checkpoint's; the config's ``[model]`` inference
    settings (``models.config.INFERENCE_KEYS``) replace the checkpoint's, its ``[data]``
    names the held-out pairs, and its ``[train]`` gives the device, the batch size and the
    torch thread count (results then repeat across hosts). The arguments are
    :func:`evaluate_command`'s.

    Returns:
        the filled :class:`~diffreg_ops.metrics.RegistrationEvaluator`.

    Raises:
        FileNotFoundError: missing files.
        ValueError: a bad config, or a checkpoint that is not readable.
    """
    model_cfg, data_cfg, train_cfg = load_config(config)
    model, _ = load_checkpoint(checkpoint)
    # the architecture is the checkpoint's; how it is run, the config's
    model.config = model.config.with_inference_settings(model_cfg)
    if use_dct is None:
        use_dct = model_cfg.use_dct  # the config's inference switch (the no-DCT ablation)
    if prior_sigma is None:
        prior_sigma = model_cfg.coarse_prior_sigma
    if test_root is not None:
        data_cfg.test_root = test_root
    data = make_dataset(data_cfg, "test")
    _check_image_size(data, data_cfg, config)
    if train_cfg.threads > 0:
        torch.set_num_threads(train_cfg.threads)
    return evaluate(
        model,
        data,
        batch_size=train_cfg.eval_batch_size,
        use_dct=use_dct,
        verify=verify,
        progress=progress,
        device=resolve_device(train_cfg.device),
        oracle_coarse=oracle_coarse,
        prior_sigma=prior_sigma,
        protocol=protocol,
    )


def _check_image_size(data: Any, data_cfg: DataConfig, config: str | Path) -> None:
    """Synthetic configs: the held-out images have the config's ``[data]`` size, the size
    its model was trained at (a model evaluated at another resolution is silently worse)."""
    if data_cfg.kind == "matr" or len(data) == 0:
        return  # (real data: the folder's own size, scaled by image_scale)
    h, w = data[0].image.shape[-2:]
    if (h, w) != (data_cfg.height, data_cfg.width):
        raise ValueError(
            f"{config}: the held-out images are {h}x{w}, but its [data] height and width "
            f"(the size the model trains at) are {data_cfg.height}x{data_cfg.width}; make the "
            f"pairs with `diffreg-ops make-data --size {data_cfg.height}x{data_cfg.width}` or "
            "set [data] height and width to their size"
        )


def evaluate_command(
    config: str | Path,
    checkpoint: str | Path,
    use_dct: bool | None = None,
    progress: bool = True,
    out: Any = None,
    verify: bool | None = None,
    oracle_coarse: bool = False,
    prior_sigma: float | None = None,
    protocol: Literal["diffreg", "2d3dmatr"] = "diffreg",
    test_root: str | None = None,
) -> int:
    """``diffreg-ops eval``: print the paper's table of a checkpoint on the held-out pairs.

    Args:
        config: TOML config: its ``[data]`` names the held-out pairs, and its
            ``[model]`` inference settings (``models.config.INFERENCE_KEYS``)
            replace the checkpoint's.
        checkpoint: the checkpoint (its architecture and weights).
        use_dct: ``False`` skips the DCT offsets; ``None``: the config's ``use_dct``.
        verify: ``False`` skips the geometric verification of the coarse matches;
            ``None``: the config's ``coarse_verify``.
        progress: show a tqdm bar.
        out: text stream (default stdout).
        oracle_coarse: ground-truth patch pairs instead of the predicted ones (see
            :func:`evaluate`).
        prior_sigma: the identity-pose prior on the coarse scores; ``None``: the config's
            ``coarse_prior_sigma`` (an inference switch, as ``use_dct``).
        protocol: the metric definitions, ``"diffreg"`` or ``"2d3dmatr"`` (see
            :func:`evaluate`).
        test_root: a held-out folder (2D3D-MATR layout, split ``test_split``) in place of
            the config's (e.g. a second held-out seed).

    Returns:
        0.

    Raises:
        FileNotFoundError: missing files.
        ValueError: a bad config; a :class:`~diffreg_ops.models.train.CheckpointError` for
            a checkpoint that is not readable (truncated, corrupt, of another kind).
    """
    out = out or sys.stdout
    t0 = time.perf_counter()
    ev = evaluate_config(
        config,
        checkpoint,
        use_dct=use_dct,
        progress=progress,
        verify=verify,
        oracle_coarse=oracle_coarse,
        prior_sigma=prior_sigma,
        protocol=protocol,
        test_root=test_root,
    )
    s = ev.summary()
    low, high = ev.registration_recall_interval()
    print(ev.table(), file=out)
    print(
        f"{s.num_pairs} pairs in {time.perf_counter() - t0:.1f} s: "
        f"IR {100 * s.inlier_ratio:.1f} %, "
        f"FMR {100 * s.feature_matching_recall:.1f} %, RR {100 * s.registration_recall:.1f} % "
        f"(95 % interval {100 * low:.1f}-{100 * high:.1f}, bootstrap over pairs), "
        f"RRE {s.rre:.2f} deg, RTE {s.rte:.3f} m",
        file=out,
    )
    return 0
