"""Tests of the input-checking helpers (diffreg_ops._checks)."""

from __future__ import annotations

from typing import Literal

import numpy as np
import pytest
import torch

from diffreg_ops import ShapeError
from diffreg_ops._checks import (
    check_batched,
    check_bool_mask,
    check_choice,
    check_float,
    check_image_size,
    check_intrinsics,
    check_like,
    check_pose,
    check_shape,
)


def test_check_shape_binds_and_compares_named_dims() -> None:
    dims = check_shape(torch.zeros(2, 5, 3), "a", ("B", "N", 3))
    assert dims == {"B": 2, "N": 5}
    check_shape(torch.zeros(2, 5, 2), "b", ("B", "N", 2), dims)
    with pytest.raises(ShapeError, match=r"c: expected shape \(B=2, N=5, 2\), got \(2, 4, 2\)"):
        check_shape(torch.zeros(2, 4, 2), "c", ("B", "N", 2), dims)
    with pytest.raises(
        ShapeError, match=r"d: expected shape .* \(3 dims\), got \(2, 5\) \(2 dims\)"
    ):
        check_shape(torch.zeros(2, 5), "d", ("B", "N", 3), dims)
    with pytest.raises(ShapeError, match="e: expected a torch.Tensor, got list"):
        check_shape([1, 2], "e", (2,))  # type: ignore[arg-type]


def test_check_batched() -> None:
    dims: dict[str, int] = {}
    check_batched(torch.zeros(3, 4, 5, 2), "uv", 2, dims)
    assert dims == {"B": 3}
    with pytest.raises(ShapeError, match=r"x: expected shape \(B=3, \*, 2\)"):
        check_batched(torch.zeros(2, 4, 2), "x", 2, dims)
    with pytest.raises(ShapeError, match="y: expected shape"):
        check_batched(torch.zeros(3, 4, 3), "y", 2, dims)


def test_dtype_and_device_checks() -> None:
    with pytest.raises(
        ValueError, match="w: expected a floating-point tensor, got dtype torch.int64"
    ):
        check_float(torch.zeros(2, dtype=torch.long), "w")
    with pytest.raises(
        ValueError, match="a: dtype torch.float32 does not match b's dtype torch.float64"
    ):
        check_like(torch.zeros(1), "a", torch.zeros(1, dtype=torch.float64), "b")


def test_check_intrinsics_broadcasts() -> None:
    ref = torch.zeros(4, 2)
    assert check_intrinsics(torch.eye(3), 4, ref).shape == (4, 3, 3)
    assert check_intrinsics(torch.eye(3)[None], 4, ref).shape == (4, 3, 3)
    assert check_intrinsics(torch.eye(3).expand(4, 3, 3), 4, ref).shape == (4, 3, 3)
    with pytest.raises(ShapeError, match=r"K: expected shape \(3, 3\) or \(B=4, 3, 3\)"):
        check_intrinsics(torch.eye(3).expand(2, 3, 3), 4, ref)
    with pytest.raises(ValueError, match="K: expected a floating-point"):
        check_intrinsics(torch.eye(3, dtype=torch.long), 4, ref)


def test_check_choice_lists_the_literal_options() -> None:
    Mode = Literal["fast", "exact"]
    check_choice("exact", "mode", Mode)
    with pytest.raises(ValueError, match="mode: expected one of 'fast', 'exact', got 'slow'"):
        check_choice("slow", "mode", Mode)


def test_check_bool_mask_checks_shape_and_dtype() -> None:
    dims = check_bool_mask(torch.zeros(2, 3, dtype=torch.bool), "valid", ("B", "N"))
    assert dims == {"B": 2, "N": 3}
    with pytest.raises(ValueError, match="valid: expected a bool tensor, got dtype torch.float32"):
        check_bool_mask(torch.zeros(2, 3), "valid", ("B", "N"))
    with pytest.raises(ShapeError, match="valid"):
        check_bool_mask(torch.zeros(2, 4, dtype=torch.bool), "valid", ("B", "N"), dims)


def test_check_image_size() -> None:
    assert check_image_size((4, 5), "size") == (4, 5)
    assert check_image_size([np.int64(4), 5], "size") == (4, 5)
    for bad in ((4,), (4, 0), (4.0, 5), (True, 5), "45", 4):
        with pytest.raises(ValueError, match="size: expected \\(H, W\\), two ints >= 1"):
            check_image_size(bad, "size")
    with pytest.raises(ValueError, match="ints >= 2"):
        check_image_size((1, 5), "size", min_size=2)


def test_check_pose_binds_the_batch() -> None:
    ref = torch.zeros(2, 5, 3)
    dims: dict[str, int] = {}
    check_pose(torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), ("R", "t"), dims, ref, "x")
    assert dims == {"B": 2}
    with pytest.raises(ShapeError, match="t"):
        check_pose(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3), ("R", "t"), dims, ref, "x")
    with pytest.raises(ValueError, match="R: dtype torch.float64 does not match x's dtype"):
        check_pose(
            torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3), ("R", "t"), {}, ref, "x"
        )
