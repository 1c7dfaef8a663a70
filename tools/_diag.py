"""What the inference diagnostics share: a checkpoint run as a config runs it, and the paired
summary line against a cached evaluation (``tools/ablation.py --cache``)."""

from __future__ import annotations

import pickle
from typing import Any

import torch

from diffreg_ops.metrics import RegistrationEvaluator
from diffreg_ops.models import ReferenceModel, load_checkpoint, load_config
from diffreg_ops.models.train import PreparedPairs, make_dataset


def load_run(config: str, checkpoint: str, root: str) -> tuple[ReferenceModel, PreparedPairs, Any]:
    """(model in eval mode, the pairs of ``root``, the config's [train]), as ``diffreg-ops eval``
    runs them: the checkpoint's architecture and weights, the config's inference settings;
    1 torch thread."""
    torch.set_num_threads(1)
    model_cfg, data_cfg, train_cfg = load_config(config)
    data_cfg.test_root = root
    model, _ = load_checkpoint(checkpoint)
    model.config = model.config.with_inference_settings(model_cfg)
    return model.eval(), make_dataset(data_cfg, "test"), train_cfg


def paired_summary(ev: RegistrationEvaluator, baseline: str) -> str:
    """RR with its interval, paired against the pickled evaluation ``baseline``; IR, FMR,
    RRE, RTE."""
    with open(baseline, "rb") as f:
        first = pickle.load(f)
    s, s0 = ev.summary(), first.summary()
    lo, hi = ev.registration_recall_interval()
    d, dlo, dhi = ev.registration_recall_difference(first)
    return (
        f"RR {100 * s.registration_recall:.1f} [{100 * lo:.1f}-{100 * hi:.1f}], paired"
        f" {100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]; IR {100 * s.inlier_ratio:.1f}"
        f" (baseline {100 * s0.inlier_ratio:.1f}), FMR {100 * s.feature_matching_recall:.1f},"
        f" RRE {s.rre:.2f}, RTE {s.rte:.3f}"
    )
