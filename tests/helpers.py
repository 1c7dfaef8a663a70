"""Test helpers: a gradcheck wrapper, comparison tolerances per dtype, exact ray casts, the
examples of the docs, a counter of host synchronisations, a tiny RGB-D reference model."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from diffreg_ops.data import SyntheticScene

#: A tiny RGB-D :class:`~diffreg_ops.models.ModelConfig` (no CSD term) for 48 x 64 pairs.
TINY_RGBD: dict[str, Any] = dict(
    image_input="rgbd",
    coarse_dim=16,
    fine_dim=8,
    image_width=8,
    num_nodes=16,
    group_size=8,
    knn=8,
    train_patches=8,
    test_patches=8,
    per_patch=2,
    dct_hidden=16,
    ransac_hypotheses=32,
    train_hypotheses=32,
    gamma=0.0,
)


def gradcheck(fn: Callable[..., object], inputs: Sequence[torch.Tensor], **kwargs: float) -> bool:
    """``torch.autograd.gradcheck`` in float64 with the default tolerances.

    Every input is converted to float64 and requires grad; close over anything that
    should stay constant. Keyword arguments (``eps``, ...) go to gradcheck.
    """
    prepared = tuple(x.detach().to(torch.float64).requires_grad_() for x in inputs)
    return torch.autograd.gradcheck(fn, prepared, **kwargs)  # type: ignore[arg-type]


def tol(dtype: torch.dtype) -> dict[str, float]:
    """Comparison tolerances for results computed in ``dtype``."""
    if dtype == torch.float64:
        return {"atol": 1e-10, "rtol": 1e-10}
    return {"atol": 1e-4, "rtol": 1e-4}


def first_hit(scene: SyntheticScene, c: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact first hit along rays c + s d (d with camera z = 1): face index and depth z."""
    face = np.asarray(scene.intersector().intersects_first(np.repeat(c[None], len(d), 0), d))
    f = np.maximum(face, 0)
    n = scene.face_normals[f]
    s = np.einsum("ij,ij->i", n, scene.face_origins[f] - c) / np.einsum("ij,ij->i", n, d)
    return face, np.where(face >= 0, s, np.inf)


def docs_example(page: str, section: str) -> str:
    """The code of the first ``.. code-block:: python`` after ``section`` in ``docs/<page>``."""
    text = (Path(__file__).parents[1] / "docs" / page).read_text()
    after = text[text.index(section) :]
    block = after[after.index(".. code-block:: python") :].splitlines()[2:]
    code = []
    for line in block:
        if line.strip() and not line.startswith("    "):
            break
        code.append(line[4:])
    return "\n".join(code)


class SyncCounter(TorchDispatchMode):
    """Counts the ops that synchronise a CUDA device with the host: ``.item()`` /
    ``bool()`` / ``float()`` (``_local_scalar_dense``), ``torch.equal``, ``nonzero``,
    ``masked_select`` and boolean-mask indexing; ``Tensor.tolist``, ``.cpu`` and ``.numpy``
    are counted by :func:`count_syncs` (they do not dispatch an op on a CPU tensor)."""

    OPS = (
        "aten._local_scalar_dense",
        "aten.equal",
        "aten.nonzero",
        "aten.is_nonzero",
        "aten.masked_select",
    )

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        name = str(func.overloadpacket)
        if name.startswith(self.OPS):
            self.counts[name] += 1
        elif name == "aten.index" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1] if i is not None
        ):
            self.counts["boolean-mask indexing"] += 1
        return func(*args, **(kwargs or {}))


@contextmanager
def count_syncs() -> Iterator[Counter[str]]:
    counts: Counter[str] = Counter()
    originals = {name: getattr(torch.Tensor, name) for name in ("tolist", "cpu", "numpy")}

    def wrap(name: str) -> Callable[..., Any]:
        def counted(self: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
            counts[f"Tensor.{name}"] += 1
            return originals[name](self, *args, **kwargs)

        return counted

    mode = SyncCounter()
    try:
        for name in originals:
            setattr(torch.Tensor, name, wrap(name))
        with mode:
            yield counts
    finally:
        for name, fn in originals.items():
            setattr(torch.Tensor, name, fn)
        counts.update(mode.counts)
