"""Does a second pass, its coarse matching guided by the first pass's PnP pose, register more?

Runs a checkpoint's learnt path (no verification) as ``diffreg-ops eval`` does (pass 1),
then registers every pair again with that pose as the coarse matching's pose prior
(``register(pose_prior=..., prior_sigma=SIGMA)``, :func:`~diffreg_ops.models.pose_prior_logits`,
guided matching as in structure from motion), for each ``--sigma``. Every pose of both
passes comes from ``pnp_ransac`` and ``bpnp`` on the model's own 2-D / 3-D matches. Prints
each pass's RR with its interval, the paired difference to pass 1, and IR::

    python tools/diag_guided.py training/res240_8192/config.toml \\
        training/res240_8192/last.pt --root data/synthetic/val200_240 --sigma 0.02 0.04
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
from _diag import load_run

from diffreg_ops.models import evaluate


def summary(ev: Any, first: Any) -> str:
    s = ev.summary()
    lo, hi = ev.registration_recall_interval()
    line = f"RR {100 * s.registration_recall:.1f} [{100 * lo:.1f}-{100 * hi:.1f}]"
    if first is not None:
        d, dlo, dhi = ev.registration_recall_difference(first)
        line += f", paired {100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
    return (
        f"{line}; IR {100 * s.inlier_ratio:.1f}, PIR {100 * s.patch_inlier_ratio:.1f},"
        f" FMR {100 * s.feature_matching_recall:.1f}, RRE {s.rre:.2f}, RTE {s.rte:.3f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--root", required=True)
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.02])
    args = ap.parse_args()
    model, data, train_cfg = load_run(args.config, args.checkpoint, args.root)
    register = model.register
    first_pass: dict[tuple[int, ...], tuple[torch.Tensor, torch.Tensor]] = {}
    state: dict[str, Any] = {"sigma": 0.0}
    batch = data.batch

    def batch_hook(indices: list[int]) -> Any:
        state["key"] = tuple(indices)
        return batch(indices)

    def guided(*a: Any, **kw: Any) -> Any:
        if state["sigma"] == 0:
            reg = register(*a, **kw)
            first_pass[state["key"]] = (reg.R.detach(), reg.t.detach())
            return reg
        kw.update(pose_prior=first_pass[state["key"]], prior_sigma=state["sigma"])
        return register(*a, **kw)

    data.batch = batch_hook  # type: ignore[method-assign]
    model.register = guided  # type: ignore[method-assign]
    run = lambda: evaluate(
        model, data, batch_size=train_cfg.eval_batch_size, verify=False, progress=False
    )
    first = run()
    print(f"pass 1 (the learnt path): {summary(first, None)}", flush=True)
    for sigma in args.sigma:
        state["sigma"] = sigma
        print(f"pass 2, sigma {sigma:g}: {summary(run(), first)}", flush=True)


if __name__ == "__main__":
    main()
