"""BPnP's speed target (forward+backward <= 0.5x OpenCV's forward), measured on a noisy host.

``bpnp`` forward+backward and the OpenCV loop's forward alternate, ``--calls`` calls each per
round, for ``--rounds`` rounds, on the problem of ``benchmarks/bm_pnp.py`` (B=16, N=1000,
float64 by default), timed with the process CPU clock, 1 torch thread and 1 OpenCV thread.
The ratio of each round is taken, so that a burst of load hits both sides alike; the median
and quartiles of the per-round ratios are printed (the target is a ratio <= 0.5), with the
minor page faults per call of each side.

The process state matters under glibc's malloc. ``--process pipeline`` (default) first
runs ``diffreg-ops demo``'s registration (the reference model on two synthetic pairs), as
any process that uses the layer has done something like it: once a tensor of a few MB has
been freed, glibc's dynamic mmap threshold rises and freed memory stays in the heap.
``--process bare`` times a process that has only ever allocated PnP-sized tensors: glibc
then hands the freed heap top back to the OS after the forward and page-faults it in again
in the backward (~700 faults, ~2.8 MB, per call). jemalloc (``LD_PRELOAD``, as PyTorch's CPU
performance guide recommends) has no such effect in either mode.

``--against SRC`` times the same ``bpnp`` forward+backward of another source tree instead
of the OpenCV loop (an A/B of a change: ``git archive REV src | tar -x -C /tmp/old``, then
``--against /tmp/old/src``), in the same alternation, first checking that both trees give
the same gradients, and flipping the order of the two sides every round; the ratio printed is
then this tree's time over that tree's.

    python tools/pnp_ratio.py [--B 16] [--N 1000] [--rounds 150] [--seed 0]
                              [--process pipeline|bare] [--against SRC]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import resource
import sys
import time
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import torch

import diffreg_ops as dro


def _bm_pnp() -> ModuleType:
    """``benchmarks/bm_pnp.py`` (its problem and its OpenCV loop), from any working folder."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import bm_pnp  # it imports the benchmarks' _harness, beside it

    return bm_pnp


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _load_tree(src: str) -> ModuleType:
    """The ``diffreg_ops`` package of another source tree, imported as ``diffreg_ops_ab``."""
    root = Path(src) / "diffreg_ops"
    spec = importlib.util.spec_from_file_location(
        "diffreg_ops_ab", root / "__init__.py", submodule_search_locations=[str(root)]
    )
    if spec is None or spec.loader is None:
        raise SystemExit(f"--against: no diffreg_ops package under {src}")
    module = importlib.util.module_from_spec(spec)
    sys.modules["diffreg_ops_ab"] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--B", type=int, default=16)
    p.add_argument("--N", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=150)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--process", choices=("pipeline", "bare"), default="pipeline")
    p.add_argument("--against", default=None, help="another source tree's src/ to A/B")
    a = p.parse_args()
    other = None if a.against is None else _load_tree(a.against)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if a.process == "pipeline":
        from diffreg_ops.demo import run_demo

        with contextlib.redirect_stdout(io.StringIO()):
            run_demo(out=None)
    bm_pnp = _bm_pnp()
    x, uv, K, _, _ = bm_pnp.make_problem(a.B, a.N, torch.float64, seed=a.seed)

    def fwd_bwd(bpnp: object) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        xr, ur = x.clone().requires_grad_(), uv.clone().requires_grad_()
        sol = bpnp(xr, ur, K)  # type: ignore[operator]
        (sol.R.sum() + sol.t.sum()).backward()
        return xr.grad, ur.grad

    def ours() -> None:
        fwd_bwd(dro.bpnp)

    def opencv() -> None:
        if other is None:
            bm_pnp.opencv_loop(x, uv, K)
        else:
            fwd_bwd(other.bpnp)

    if other is not None:
        for g_this, g_other in zip(fwd_bwd(dro.bpnp), fwd_bwd(other.bpnp), strict=True):
            if g_this is None or g_other is None or not torch.equal(g_this, g_other):
                raise SystemExit("--against: the two trees' gradients differ")

    def clock(fn: object) -> tuple[float, float]:
        f0, t0 = _faults(), time.process_time()
        for _ in range(a.calls):
            fn()  # type: ignore[operator]
        return (time.process_time() - t0) / a.calls * 1e3, (_faults() - f0) / a.calls

    for fn in (ours, opencv, ours, opencv):  # warm-up
        fn()
    t_ours, t_cv, f_ours, f_cv = [], [], [], []
    for k in range(a.rounds):
        # (an A/B flips the order every round: the second side of a round runs warmer)
        sides = ((ours, t_ours, f_ours), (opencv, t_cv, f_cv))
        for fn, times, faults in sides[::-1] if other is not None and k % 2 else sides:
            t, f = clock(fn)
            times.append(t)
            faults.append(f)
    r = np.array(t_ours) / np.array(t_cv)
    q25, q50, q75 = np.percentile(r, [25, 50, 75])
    if other is not None:
        print(
            f"B={a.B} N={a.N} float64, seed {a.seed}, {a.process} process: bpnp fwd+bwd "
            f"{np.median(t_ours):.2f} ms here, {np.median(t_cv):.2f} ms in {a.against}; "
            f"per-round ratio (here / there) median {q50:.3f} (quartiles {q25:.3f}-{q75:.3f})"
        )
        return
    print(
        f"B={a.B} N={a.N} float64, seed {a.seed}, {a.process} process: bpnp fwd+bwd "
        f"{np.median(t_ours):.2f} ms ({np.median(f_ours):.0f} page faults/call), OpenCV loop "
        f"fwd {np.median(t_cv):.2f} ms ({np.median(f_cv):.0f}); per-round ratio median "
        f"{q50:.3f} (quartiles {q25:.3f}-{q75:.3f})"
    )


if __name__ == "__main__":
    main()
