"""Test helpers: a gradcheck wrapper, comparison tolerances per dtype, exact ray casts, the
examples of the docs."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from diffreg_ops.data import SyntheticScene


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
