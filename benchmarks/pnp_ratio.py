"""Issue 3's speed target, measured robustly on a noisy machine.

``bpnp`` forward+backward and the OpenCV loop's forward alternate, ``--calls`` calls each per
round, for ``--rounds`` rounds, on the problem of ``bm_pnp.py`` (B=16, N=1000, float64 by
default), timed with the process CPU clock, 1 torch thread and 1 OpenCV thread. The ratio of
each round is taken, so that a burst of load hits both sides alike; the median and
quartiles of the per-round ratios are printed (the target is a ratio <= 0.5).

    python benchmarks/pnp_ratio.py [--B 16] [--N 1000] [--rounds 150] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import torch
from bm_pnp import make_problem, opencv_loop

import diffreg_ops as dro


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--B", type=int, default=16)
    p.add_argument("--N", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=150)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    x, uv, K, _, _ = make_problem(a.B, a.N, torch.float64, seed=a.seed)

    def ours() -> None:
        xr, ur = x.clone().requires_grad_(), uv.clone().requires_grad_()
        sol = dro.bpnp(xr, ur, K)
        (sol.R.sum() + sol.t.sum()).backward()

    def opencv() -> None:
        opencv_loop(x, uv, K)

    def clock(fn: object) -> float:
        t0 = time.process_time()
        for _ in range(a.calls):
            fn()  # type: ignore[operator]
        return (time.process_time() - t0) / a.calls * 1e3

    for fn in (ours, opencv, ours, opencv):  # warm-up
        fn()
    t_ours, t_cv = [], []
    for _ in range(a.rounds):
        t_ours.append(clock(ours))
        t_cv.append(clock(opencv))
    r = np.array(t_ours) / np.array(t_cv)
    q25, q50, q75 = np.percentile(r, [25, 50, 75])
    print(
        f"B={a.B} N={a.N} float64: bpnp fwd+bwd {np.median(t_ours):.2f} ms, OpenCV loop fwd "
        f"{np.median(t_cv):.2f} ms; per-round ratio median {q50:.3f} "
        f"(quartiles {q25:.3f}-{q75:.3f})"
    )


if __name__ == "__main__":
    main()
