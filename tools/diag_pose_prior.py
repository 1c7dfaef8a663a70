"""Guided coarse matching of a reference-model checkpoint (a diagnostic, not a timing benchmark).

Registers the held-out pairs with ``register(pose_prior=..., prior_sigma=...)`` where the
prior pose is the ground truth moved by a fixed rotation angle (random axis) and a fixed
translation length (random direction), and prints IR / FMR / RR for each error level, plus
the identity prior (``--prior-sigma`` of ``diffreg-ops eval``) and no prior.

    python tools/diag_pose_prior.py src/diffreg_ops/models/configs/reference.toml \\
        src/diffreg_ops/models/checkpoints/reference.pt
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import torch

from diffreg_ops import axis_angle_to_matrix
from diffreg_ops.data import SampleBatch
from diffreg_ops.models import evaluate, load_checkpoint, load_config
from diffreg_ops.models.train import PreparedPairs, make_dataset


class _Perturbed:
    """``data`` whose batches also carry a perturbed ground-truth pose (``prior``)."""

    def __init__(self, data: PreparedPairs, angle_deg: float, shift_m: float) -> None:
        self.data, self.angle, self.shift = data, math.radians(angle_deg), shift_m
        self.prior: tuple[torch.Tensor, torch.Tensor] | None = None

    def __len__(self) -> int:
        return len(self.data)

    def batch(self, indices: list[int]) -> SampleBatch:
        b = self.data.batch(indices)
        g = torch.Generator().manual_seed(indices[0])
        axis = torch.nn.functional.normalize(torch.randn(len(indices), 3, generator=g), dim=-1)
        step = torch.nn.functional.normalize(torch.randn(len(indices), 3, generator=g), dim=-1)
        turn = axis_angle_to_matrix((axis * self.angle).to(b.R.dtype))
        self.prior = (turn @ b.R, b.t + self.shift * step)
        return b


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("checkpoint")
    p.add_argument("--prior-sigma", type=float, default=0.02)
    a = p.parse_args()
    torch.set_num_threads(1)
    _, data_cfg, _ = load_config(a.config)
    model, _ = load_checkpoint(a.checkpoint)
    data = make_dataset(data_cfg, "test")
    register = model.register

    def report(name: str, ev: Any) -> None:
        s = ev.summary()
        print(
            f"{name:<28} IR {100 * s.inlier_ratio:5.1f} %  "
            f"FMR {100 * s.feature_matching_recall:5.1f} %  RR {100 * s.registration_recall:5.1f} %"
        )

    report("no prior", evaluate(model, data, progress=False, prior_sigma=0.0))
    report("identity prior", evaluate(model, data, progress=False, prior_sigma=a.prior_sigma))
    for angle, shift in ((0.0, 0.0), (1.0, 0.05), (2.0, 0.1), (4.0, 0.2)):
        wrapped = _Perturbed(data, angle, shift)

        def guided(*args: Any, _w: _Perturbed = wrapped, **kw: Any) -> Any:
            kw.update(pose_prior=_w.prior, prior_sigma=a.prior_sigma)
            return register(*args, **kw)

        model.register = guided  # type: ignore[method-assign]
        report(f"truth + {angle:g} deg, {shift:g} m", evaluate(model, wrapped, progress=False))  # type: ignore[arg-type]
    model.register = register  # type: ignore[method-assign]


if __name__ == "__main__":
    main()
