"""The reference model's nearest neighbours: ours (a k-d tree per sample on CPU) vs the
distance matrix (``torch.cdist`` + ``topk``, what the model used before, and the brute
force that point-cloud libraries run on CPU), at the model's cloud sizes.

python benchmarks/bm_knn.py [--quick] [--json out.json]
"""

from __future__ import annotations

import torch
from _harness import measure, parse_args, peak_memory_mb, report

from diffreg_ops.models import knn


def room_surface(n: int, g: torch.Generator) -> torch.Tensor:
    """(1, n, 3) points on the walls, floor and ceiling of a 4 x 3 x 2.5 m room: a surface,
    as the synthetic clouds are (the tree's cost depends on it; a solid box is easier)."""
    size = torch.tensor([4.0, 3.0, 2.5])
    p = torch.rand(n, 3, generator=g) * size
    axis = torch.randint(0, 3, (n,), generator=g)
    side = torch.randint(0, 2, (n,), generator=g).float()
    p[torch.arange(n), axis] = side * size[axis]
    return p[None]


def distance_matrix(q: torch.Tensor, r: torch.Tensor, k: int) -> torch.Tensor:
    return torch.cdist(q, r).topk(k, dim=-1, largest=False).indices


def main() -> None:
    args = parse_args(__doc__ or "")
    rows = []
    sizes = [4096, 8192] if args.quick else [4096, 8192, 16384]
    for n in sizes:
        g = torch.Generator().manual_seed(0)
        x = room_surface(n, g)
        case = f"points x points N={n} k=16"
        same = (knn(x, x, 16) == distance_matrix(x, x, 16)).double().mean().item()
        for impl, fn in (("ours", knn), ("cdist + topk", distance_matrix)):
            call = lambda fn=fn, x=x: fn(x, x, 16)
            mem = peak_memory_mb(call)
            rows.append(measure(call, case, impl, args.min_run_time, peak_MiB=mem, same=same))
    report("knn (models.encoders), float32, B=1", rows, args)


if __name__ == "__main__":
    main()
