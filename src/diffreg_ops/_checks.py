"""Input checking shared by every layer.

Every public function validates its tensor arguments with these helpers, so that a user
who passes the wrong thing gets an error that names the argument, the expected and the
actual shape (or dtype, or device). Checks never use ``assert``: they stay active under
``python -O``. They look only at metadata (shape, dtype, device), never at values, so they
cost nothing on CUDA (no host synchronisation).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any, Literal, get_args

import torch

__all__ = [
    "Reduction",
    "ShapeError",
    "check_batched",
    "check_bool_mask",
    "check_choice",
    "check_correspondences",
    "check_float",
    "check_image_size",
    "check_intrinsics",
    "check_like",
    "check_pose",
    "check_shape",
]

Dim = int | str | None
# the reductions every loss accepts
Reduction = Literal["mean", "sum", "none"]


class ShapeError(ValueError):
    """A tensor argument has the wrong rank or size.

    Subclasses :class:`ValueError`, so ``except ValueError`` catches it too. The message
    names the argument and gives the expected and the actual shape.
    """


def _format_spec(spec: Sequence[Dim], dims: dict[str, int]) -> str:
    parts = []
    for d in spec:
        if d is None:
            parts.append("*")
        elif isinstance(d, str):
            parts.append(f"{d}={dims[d]}" if d in dims else d)
        else:
            parts.append(str(d))
    return "(" + ", ".join(parts) + ")"


def check_shape(
    x: torch.Tensor, name: str, spec: Sequence[Dim], dims: dict[str, int] | None = None
) -> dict[str, int]:
    """Check that ``x`` is a tensor of shape ``spec`` and bind named dimensions.

    Args:
        x: the argument to check.
        name: the argument's name, used in the error message.
        spec: one entry per dimension: an ``int`` (that exact size), a ``str`` (a named
            size, bound on first use and required equal afterwards), or ``None`` (any size).
        dims: named sizes bound so far; updated in place. Pass the same dict to the checks
            of all arguments of one call so that, e.g., ``B`` and ``N`` must agree.

    Returns:
        The updated ``dims``.

    Raises:
        ShapeError: if ``x`` is not a tensor, or its shape does not match.
    """
    if dims is None:
        dims = {}
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    shape = tuple(x.shape)
    if len(shape) != len(spec):
        raise ShapeError(
            f"{name}: expected shape {_format_spec(spec, dims)} ({len(spec)} dims), "
            f"got {shape} ({len(shape)} dims)"
        )
    for size, d in zip(shape, spec, strict=True):
        if isinstance(d, int) and size != d:
            raise ShapeError(f"{name}: expected shape {_format_spec(spec, dims)}, got {shape}")
        if isinstance(d, str):
            if d in dims and dims[d] != size:
                raise ShapeError(
                    f"{name}: expected shape {_format_spec(spec, dims)}, got {shape} "
                    f"({d} must match the other arguments)"
                )
            dims.setdefault(d, size)
    return dims


def check_float(x: torch.Tensor, name: str) -> None:
    """Raise ValueError unless ``x`` has a floating-point dtype."""
    if not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")


def check_like(x: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    """Raise ValueError unless ``x`` has the same dtype and device as ``ref``."""
    if x.dtype != ref.dtype:
        raise ValueError(f"{name}: dtype {x.dtype} does not match {ref_name}'s dtype {ref.dtype}")
    if x.device != ref.device:
        raise ValueError(
            f"{name}: device {x.device} does not match {ref_name}'s device {ref.device}"
        )


def check_batched(
    x: torch.Tensor, name: str, last: int | None, dims: dict[str, int], min_dim: int = 2
) -> None:
    """Check a batch-first tensor of shape :math:`(B, *, last)` and bind ``B``.

    Args:
        x: the argument to check.
        name: the argument's name, used in the error message.
        last: the required size of the last dimension, or ``None`` for any
            (then the shape is :math:`(B, *)`).
        dims: named sizes bound so far (``B`` is bound or checked); updated in place.
        min_dim: the smallest rank accepted.

    Raises:
        ShapeError: if ``x`` is not a tensor, or its shape does not match.
    """
    want = f"(B, *, {last})" if last is not None else "(B, *)"
    if "B" in dims:
        want = want.replace("B", f"B={dims['B']}")
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    shape = tuple(x.shape)
    if len(shape) < min_dim or (last is not None and shape[-1] != last):
        raise ShapeError(f"{name}: expected shape {want}, got {shape}")
    if "B" in dims and dims["B"] != shape[0]:
        raise ShapeError(
            f"{name}: expected shape {want}, got {shape} (B must match the other arguments)"
        )
    dims.setdefault("B", shape[0])


def check_intrinsics(
    K: torch.Tensor, batch: int, ref: torch.Tensor, name: str = "K", ref_name: str = "the points"
) -> torch.Tensor:
    """Check pinhole intrinsics and broadcast them to :math:`(B, 3, 3)`.

    Args:
        K: :math:`(3, 3)`, :math:`(1, 3, 3)` or :math:`(B, 3, 3)` intrinsics.
        batch: the batch size ``B`` of the call.
        ref: a tensor whose dtype and device ``K`` must share.
        name: the argument's name in messages.
        ref_name: ``ref``'s name in messages.

    Returns:
        A :math:`(B, 3, 3)` view of ``K`` (no copy).

    Raises:
        ShapeError: wrong rank or size.
        ValueError: non-float dtype, or dtype/device differs from ``ref``.
    """
    if not isinstance(K, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(K).__name__}")
    if K.dim() == 2:
        check_shape(K, name, (3, 3))
        K = K.unsqueeze(0)
    else:
        check_shape(K, name, (None, 3, 3))
        if K.shape[0] not in (1, batch):
            raise ShapeError(
                f"{name}: expected shape (3, 3) or (B={batch}, 3, 3), got {tuple(K.shape)}"
            )
    check_float(K, name)
    check_like(K, name, ref, ref_name)
    return K.expand(batch, 3, 3)


def check_choice(value: object, name: str, options: Any) -> None:
    """Raise ValueError unless ``value`` is one of the options of a ``Literal`` type.

    Args:
        value: the argument to check.
        name: the argument's name, used in the error message.
        options: a ``typing.Literal[...]`` type; the message lists its values.

    Raises:
        ValueError: ``value`` is not one of them.
    """
    choices = get_args(options)
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def check_bool_mask(
    mask: torch.Tensor, name: str, spec: Sequence[Dim], dims: dict[str, int] | None = None
) -> dict[str, int]:
    """Check a bool mask's shape (as :func:`check_shape`) and dtype.

    Args:
        mask: the argument to check.
        name: the argument's name, used in the error message.
        spec: its shape, as for :func:`check_shape`.
        dims: named sizes bound so far; updated in place.

    Returns:
        The updated ``dims``.

    Raises:
        ShapeError: not a tensor, or the wrong shape.
        ValueError: not of dtype ``torch.bool``.
    """
    dims = check_shape(mask, name, spec, dims)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name}: expected a bool tensor, got dtype {mask.dtype}")
    return dims


def check_image_size(size: object, name: str, min_size: int = 1) -> tuple[int, int]:
    """Check an image size ``(H, W)`` of two ints (Python or NumPy) ``>= min_size``.

    Args:
        size: the argument to check: a sequence of two ints.
        name: the argument's name, used in the error message.
        min_size: the smallest height and width accepted.

    Returns:
        ``(H, W)`` as Python ints.

    Raises:
        ValueError: not two ints, a bool among them, or one below ``min_size``.
    """
    if (
        not isinstance(size, Sequence)
        or isinstance(size, str)
        or len(size) != 2
        or not all(
            isinstance(s, numbers.Integral) and not isinstance(s, bool) and int(s) >= min_size
            for s in size
        )
    ):
        raise ValueError(f"{name}: expected (H, W), two ints >= {min_size}, got {size!r}")
    return int(size[0]), int(size[1])


def check_correspondences(
    points_3d: torch.Tensor, points_2d: torch.Tensor, K: torch.Tensor, min_points: int, what: str
) -> tuple[dict[str, int], torch.Tensor]:
    """Check 2D-3D correspondences and their intrinsics.

    Args:
        points_3d: :math:`(B, N, 3)` float points.
        points_2d: :math:`(B, N, 2)` pixels, same dtype and device.
        K: :math:`(3, 3)`, :math:`(1, 3, 3)` or :math:`(B, 3, 3)` intrinsics.
        min_points: the smallest ``N`` accepted.
        what: the method's name in the message (``"PnP"``).

    Returns:
        The bound sizes ``{"B", "N"}`` and a :math:`(B, 3, 3)` view of ``K``.

    Raises:
        ShapeError: wrong shapes, ``N < min_points`` or ``B = 0``.
        ValueError: non-float dtype, dtype/device mismatch.
    """
    dims: dict[str, int] = {}
    check_shape(points_3d, "points_3d", ("B", "N", 3), dims)
    check_shape(points_2d, "points_2d", ("B", "N", 2), dims)
    check_float(points_3d, "points_3d")
    check_like(points_2d, "points_2d", points_3d, "points_3d")
    if dims["N"] < min_points:
        raise ShapeError(
            f"points_3d: {what} needs N >= {min_points} points, got shape {tuple(points_3d.shape)}"
        )
    if dims["B"] < 1:
        raise ShapeError(f"points_3d: {what} needs a batch of B >= 1, got shape (0, N, 3)")
    return dims, check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")


def check_pose(
    R: torch.Tensor,
    t: torch.Tensor,
    names: tuple[str, str],
    dims: dict[str, int],
    ref: torch.Tensor,
    ref_name: str,
) -> None:
    """Check a batch of poses ``R`` :math:`(B, 3, 3)`, ``t`` :math:`(B, 3)` (binding ``B``)
    with the dtype and device of ``ref``.

    Raises:
        ShapeError: wrong shapes, or ``B`` differs from the other arguments'.
        ValueError: dtype/device differs from ``ref``.
    """
    check_shape(R, names[0], ("B", 3, 3), dims)
    check_shape(t, names[1], ("B", 3), dims)
    check_like(R, names[0], ref, ref_name)
    check_like(t, names[1], ref, ref_name)
