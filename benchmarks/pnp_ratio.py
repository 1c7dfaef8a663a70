"""Issue 3's speed target, measured robustly on a noisy machine.

``bpnp`` forward+backward and the OpenCV loop's forward alternate, ``--calls`` calls each per
round, for ``--rounds`` rounds, on the problem of ``bm_pnp.py`` (B=16, N=1000, float64 by
default), timed with the process CPU clock, 1 torch thread and 1 OpenCV thread. The ratio of
each round is taken, so that a burst of load hits both sides alike; the median and
quartiles of the per-round ratios are printed (the target is a ratio <= 0.5), with the
minor page faults per call of each side.

The process state matters under glibc's malloc. ``--process pipeline`` (default) first
runs ``diffreg-ops demo``'s registration (the reference model on two synthetic pairs), as
any process that uses the layer has done something like it: once a tensor of a few MB has
been freed, glibc's dynamic mmap threshold rises and freed memory stays in the heap.
``--process bare`` times a process that has only ever allocated PnP-sized tensors: glibc
then hands the freed heap top back to the OS after the forward and page-faults it in again
in the backward (~700 faults, ~2.8 MB, per call). jemalloc (``LD_PRELOAD``, as PyTorch's CPU
performance guide recommends) has no such effect in either mode.

    python benchmarks/pnp_ratio.py [--B 16] [--N 1000] [--rounds 150] [--seed 0]
                                   [--process pipeline|bare]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import resource
import time

import cv2
import numpy as np
import torch
from bm_pnp import make_problem, opencv_loop

import diffreg_ops as dro


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--B", type=int, default=16)
    p.add_argument("--N", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=150)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--process", choices=("pipeline", "bare"), default="pipeline")
    a = p.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if a.process == "pipeline":
        from diffreg_ops.demo import run_demo

        with contextlib.redirect_stdout(io.StringIO()):
            run_demo(out=None)
    x, uv, K, _, _ = make_problem(a.B, a.N, torch.float64, seed=a.seed)

    def ours() -> None:
        xr, ur = x.clone().requires_grad_(), uv.clone().requires_grad_()
        sol = dro.bpnp(xr, ur, K)
        (sol.R.sum() + sol.t.sum()).backward()

    def opencv() -> None:
        opencv_loop(x, uv, K)

    def clock(fn: object) -> tuple[float, float]:
        f0, t0 = _faults(), time.process_time()
        for _ in range(a.calls):
            fn()  # type: ignore[operator]
        return (time.process_time() - t0) / a.calls * 1e3, (_faults() - f0) / a.calls

    for fn in (ours, opencv, ours, opencv):  # warm-up
        fn()
    t_ours, t_cv, f_ours, f_cv = [], [], [], []
    for _ in range(a.rounds):
        t, f = clock(ours)
        t_ours.append(t)
        f_ours.append(f)
        t, f = clock(opencv)
        t_cv.append(t)
        f_cv.append(f)
    r = np.array(t_ours) / np.array(t_cv)
    q25, q50, q75 = np.percentile(r, [25, 50, 75])
    print(
        f"B={a.B} N={a.N} float64, seed {a.seed}, {a.process} process: bpnp fwd+bwd "
        f"{np.median(t_ours):.2f} ms ({np.median(f_ours):.0f} page faults/call), OpenCV loop "
        f"fwd {np.median(t_cv):.2f} ms ({np.median(f_cv):.0f}); per-round ratio median "
        f"{q50:.3f} (quartiles {q25:.3f}-{q75:.3f})"
    )


if __name__ == "__main__":
    main()
