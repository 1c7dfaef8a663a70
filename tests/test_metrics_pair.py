"""Tests for diffreg_ops.metrics.pair: IR, FMR, PIR, RMSE, RR, RRE and RTE."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given

import diffreg_ops as dro
from diffreg_ops import metrics

from .helpers import docs_example
from .strategies import rotations

K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _pose(
    angle_deg: float = 0.0, t: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> tuple[torch.Tensor, torch.Tensor]:
    rvec = torch.tensor([[0.0, math.radians(angle_deg), 0.0]], dtype=torch.float64)
    return dro.axis_angle_to_matrix(rvec), torch.tensor([t], dtype=torch.float64)


def test_relative_rotation_error_known_answer() -> None:
    R, _ = _pose(10.0)
    I3 = torch.eye(3, dtype=torch.float64)[None]
    assert metrics.relative_rotation_error(R, I3).item() == pytest.approx(10.0, abs=1e-12)
    assert metrics.relative_rotation_error(I3, R).item() == pytest.approx(10.0, abs=1e-12)
    assert metrics.relative_rotation_error(R, R).item() == pytest.approx(0.0, abs=1e-6)


@given(R1=rotations(), R2=rotations())
def test_relative_rotation_error_equals_reference_formula(
    R1: torch.Tensor, R2: torch.Tensor
) -> None:
    cos = ((torch.trace(R1.T @ R2) - 1) / 2).clamp(-1, 1)
    ref = math.degrees(math.acos(cos.item()))
    # arccos loses digits near 0 and 180 degrees (ours does not): compare loosely there
    assert metrics.relative_rotation_error(R1, R2).item() == pytest.approx(ref, abs=2e-5)


def test_relative_translation_error() -> None:
    err = metrics.relative_translation_error(
        torch.tensor([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]]), torch.zeros(2, 3)
    )
    torch.testing.assert_close(err, torch.tensor([3.0, 0.0]))
    with pytest.raises(dro.ShapeError, match="t_gt"):
        metrics.relative_translation_error(torch.zeros(2, 3), torch.zeros(3, 3))


def _correspondences() -> tuple[torch.Tensor, ...]:
    """10 correspondences under a pose: 6 exact, 2 off by 4 cm, 2 off by 6 cm; plus 2 pixels
    without depth (excluded)."""
    R, t = _pose(20.0, (0.1, -0.2, 0.3))
    g = torch.Generator().manual_seed(0)
    cam = torch.rand(1, 12, 3, generator=g, dtype=torch.float64) + torch.tensor([-0.5, -0.5, 2.0])
    uv, depth = dro.project_points(cam, K)
    offsets = torch.zeros(1, 12, 3, dtype=torch.float64)
    offsets[0, 6:8, 0] = 0.04  # inliers (< 5 cm)
    offsets[0, 8:10, 1] = 0.06  # outliers
    Rinv, tinv = dro.invert_pose(R, t)
    points = dro.transform_points(cam + offsets, Rinv, tinv)
    depth = depth.clone()
    depth[0, 10] = 0.0
    depth[0, 11] = math.nan
    return points, uv, depth, R, t


def test_inlier_ratio_known_answer() -> None:
    points, uv, depth, R, t = _correspondences()
    ir = metrics.inlier_ratio(points, uv, depth, K, R, t)
    assert ir.shape == (1,) and ir.item() == pytest.approx(8 / 10)
    assert metrics.inlier_ratio(points, uv, depth, K, R, t, threshold=0.03).item() == 0.6
    valid = torch.ones(1, 12, dtype=torch.bool)
    valid[0, :6] = False
    assert metrics.inlier_ratio(points, uv, depth, K, R, t, valid=valid).item() == 0.5
    # no usable correspondence: 0
    assert metrics.inlier_ratio(points, uv, torch.zeros_like(depth), K, R, t).item() == 0.0


def test_feature_matching_recall_and_patch_inlier_ratio() -> None:
    ir = torch.tensor([0.0, 0.099, 0.1, 0.5])
    assert metrics.feature_matching_recall(ir).item() == 0.5
    assert metrics.feature_matching_recall(ir, threshold=0.05).item() == 0.75
    with pytest.raises(ValueError, match="at least one pair"):
        metrics.feature_matching_recall(torch.zeros(0))
    overlaps = torch.tensor([[0.9, 0.31, 0.3, 0.0], [0.5, 0.5, 0.1, 0.1]])
    torch.testing.assert_close(metrics.patch_inlier_ratio(overlaps), torch.tensor([0.5, 0.5]))
    valid = torch.tensor([[True, True, False, False], [True, False, False, False]])
    torch.testing.assert_close(
        metrics.patch_inlier_ratio(overlaps, valid=valid), torch.tensor([1.0, 1.0])
    )


def test_registration_rmse_and_recall() -> None:
    g = torch.Generator().manual_seed(1)
    points = torch.randn(3, 200, 3, generator=g, dtype=torch.float64)
    R_gt, t_gt = _pose(0.0)
    R_gt, t_gt = R_gt.expand(3, 3, 3), t_gt.expand(3, 3)
    R_est = torch.cat([_pose(0.0)[0], _pose(0.5)[0], _pose(30.0)[0]])
    t_est = torch.tensor([[0.0, 0.05, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    rmse = metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt)
    assert rmse[0].item() == pytest.approx(0.05)
    # the reference's definition, by numpy
    p = points.numpy()
    for b in range(3):
        moved = p[b] @ R_est[b].numpy().T + t_est[b].numpy()
        ref = np.sqrt(np.mean(np.sum((p[b] - moved) ** 2, -1)))
        assert rmse[b].item() == pytest.approx(ref, rel=1e-12)
    # success, success (a small rotation), failure; a failed (NaN) estimate is a failure
    assert rmse[1] < 0.1 < rmse[2]
    assert metrics.registration_recall(rmse).item() == pytest.approx(2 / 3)
    bad = R_est.clone()
    bad[0] = math.nan
    rmse_bad = metrics.registration_rmse(points, bad, t_est, R_gt, t_gt)
    assert math.isnan(rmse_bad[0].item())
    assert metrics.registration_recall(rmse_bad).item() == pytest.approx(1 / 3)
    valid = torch.zeros(3, 200, dtype=torch.bool)
    valid[:, :10] = True
    sub = metrics.registration_rmse(points[:, :10], R_est, t_est, R_gt, t_gt)
    torch.testing.assert_close(
        metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt, valid=valid), sub
    )


def test_metric_input_errors() -> None:
    points, uv, depth, R, t = _correspondences()
    with pytest.raises(dro.ShapeError, match="pixel_depth"):
        metrics.inlier_ratio(points, uv, depth[:, :3], K, R, t)
    with pytest.raises(dro.ShapeError, match="R_gt"):
        metrics.inlier_ratio(points, uv, depth, K, R[0], t)
    with pytest.raises(dro.ShapeError, match="overlaps"):
        metrics.patch_inlier_ratio(torch.rand(4))
    with pytest.raises(dro.ShapeError, match="R_est"):
        metrics.registration_rmse(points, R[0], t, R, t)


def test_metric_option_errors() -> None:
    points, uv, depth, R, t = _correspondences()
    with pytest.raises(ValueError, match="invalid_depth: expected one of 'exclude', 'outlier'"):
        metrics.inlier_ratio(points, uv, depth, K, R, t, invalid_depth="drop")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="depth_limit"):
        metrics.inlier_ratio(points, uv, depth, K, R, t, depth_limit=-1.0)
    with pytest.raises(ValueError, match="method: expected one of 'angle', 'clipped_trace'"):
        metrics.relative_rotation_error(R, R, method="trace")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind: expected one of 'rms', 'mean_distance'"):
        metrics.registration_rmse(points, R, t, R, t, kind="mean")  # type: ignore[arg-type]
    ov = torch.rand(1, 4)
    idx = torch.zeros(1, 4, dtype=torch.long)
    with pytest.raises(ValueError, match=r"pair_indices\[0\]: expected an integer tensor"):
        metrics.patch_inlier_ratio(ov, pair_indices=(idx.double(), idx))
    with pytest.raises(dro.ShapeError, match=r"pair_indices\[1\]"):
        metrics.patch_inlier_ratio(ov, pair_indices=(idx, idx[:, :3]))
    with pytest.raises(ValueError, match=r"pair_indices\[0\]: expected indices >= 0"):
        metrics.patch_inlier_ratio(ov, pair_indices=(idx - 1, idx))
    with pytest.raises(ValueError, match="pair_indices: expected a"):
        metrics.patch_inlier_ratio(ov, pair_indices=idx)  # type: ignore[arg-type]


def test_device(device: torch.device) -> None:
    points, uv, depth, R, t = (x.to(device) for x in _correspondences())
    ir = metrics.inlier_ratio(points, uv, depth, K.to(device), R, t)
    assert ir.device.type == device.type and ir.item() == pytest.approx(0.8)


# --- the published protocol (2D3D-MATR eval.py on vision3d), restated from its docs ----------
#
# The restatements below follow the peers' documented behaviour, in numpy, one pair at a
# time: vision3d's back_project sets depths beyond the limit to 0 and back-projects every
# pixel (depth 0 lands on the camera centre); eval.py's IR is the mean of (residual < 5 cm)
# over all correspondences (0 when there are none); its PIR is the precision of the dense
# 0/1 matrix of predicted pairs against the ground-truth pairs (overlap > 0 on both
# sides); its RRE is arccos of the clipped (tr - 1) / 2 (its aggregation over scenes is
# restated in test_metrics_evaluator.py).


def published_inlier_ratio(
    points: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    K_: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    limit: float = 6.0,
) -> float:
    if len(points) == 0:
        return 0.0
    z = np.where(depth > limit, 0.0, depth)
    x = (uv[:, 0] - K_[0, 2]) * z / K_[0, 0]
    y = (uv[:, 1] - K_[1, 2]) * z / K_[1, 1]
    img = np.stack([x, y, z], 1)
    cam = points @ R.T + t
    return float(np.mean(np.linalg.norm(cam - img, axis=1) < 0.05))


def published_pir(
    num_img: int,
    num_pcd: int,
    rows: np.ndarray,
    cols: np.ndarray,
    overlap_2d: np.ndarray,
    overlap_3d: np.ndarray,
) -> float:
    gt = np.zeros((num_img, num_pcd))
    gt[(overlap_2d > 0) & (overlap_3d > 0)] = 1.0
    pred = np.zeros_like(gt)
    pred[rows, cols] = 1.0
    return float((gt * pred).sum() / (pred.sum() + 1e-12))


def published_rre(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    x = np.clip(0.5 * (np.trace(R_est.T @ R_gt) - 1.0), -1.0, 1.0)
    return float(180.0 * np.arccos(x) / np.pi)


def _depth_case(
    n: int, n_in: int, n_missing: int, n_far: int, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """``n`` correspondences: the first ``n_in`` inliers (1 cm off), the rest 20 cm off;
    then ``n_missing`` of the pixels (taken from the end) lose their depth and the
    ``n_far`` before those are at 7 m (beyond 7-Scenes' 6 m limit), all inliers."""
    g = torch.Generator().manual_seed(seed)
    R, t = _pose(15.0, (0.1, 0.0, 0.2))
    cam = torch.rand(1, n, 3, generator=g, dtype=torch.float64) + torch.tensor([-0.5, -0.5, 2.0])
    far = slice(n - n_missing - n_far, n - n_missing)
    cam[0, far, 2] = 7.0
    uv, depth = dro.project_points(cam, K)
    off = torch.zeros_like(cam)
    off[0, :n_in, 0] = 0.01
    off[0, n_in:, 0] = 0.2
    off[0, far, 0] = 0.01
    depth = depth.clone()
    depth[0, n - n_missing :] = 0.0
    Rinv, tinv = dro.invert_pose(R, t)
    return dro.transform_points(cam + off, Rinv, tinv), uv, depth, R, t


@pytest.mark.parametrize(
    ("n_missing", "n_far", "ours", "published"),
    # 20 % missing depth: 30 of the 80 checkable are inliers, 30 of 100 for eval.py
    [(20, 0, 30 / 80, 30 / 100), (0, 20, 50 / 100, 30 / 100), (10, 10, 40 / 90, 30 / 100)],
)
def test_inlier_ratio_published_invalid_and_too_far_depths(
    dtype: torch.dtype, n_missing: int, n_far: int, ours: float, published: float
) -> None:
    points, uv, depth, R, t = _depth_case(100, 30, n_missing, n_far)
    ref = published_inlier_ratio(
        points[0].numpy(), uv[0].numpy(), depth[0].numpy(), K.numpy(), R[0].numpy(), t[0].numpy()
    )
    assert ref == pytest.approx(published, abs=1e-12)
    args = [x.to(dtype) for x in (points, uv, depth, K, R, t)]
    p = metrics.EvaluationProtocol.named("2d3dmatr")
    got = metrics.inlier_ratio(*args, invalid_depth=p.invalid_depth, depth_limit=p.depth_limit)
    assert got.dtype == dtype and got.item() == pytest.approx(published, abs=1e-6)
    assert metrics.inlier_ratio(*args).item() == pytest.approx(ours, abs=1e-6)
    # ours with the depth limit leaves the 7 m pixels out instead
    limited = metrics.inlier_ratio(*args, depth_limit=6.0).item()
    assert limited == pytest.approx(30 / (100 - n_missing - n_far), abs=1e-6)


def test_inlier_ratio_outlier_mode_is_the_camera_centre_back_projection() -> None:
    # a point within 5 cm of the camera centre is an inlier of a depth-less pixel in
    # eval.py (it is compared with the camera centre); a NaN depth is always an outlier
    R, t = _pose(0.0)
    points = torch.tensor([[[0.0, 0.0, 0.01], [0.0, 0.0, 0.01], [1.0, 0.0, 3.0]]], dtype=R.dtype)
    uv = torch.tensor([[[320.0, 240.0], [320.0, 240.0], [320.0, 240.0]]], dtype=R.dtype)
    depth = torch.tensor([[0.0, math.nan, 0.0]], dtype=R.dtype)
    ir = metrics.inlier_ratio(points, uv, depth, K, R, t, invalid_depth="outlier")
    assert ir.item() == pytest.approx(1 / 3)
    assert metrics.inlier_ratio(points, uv, depth, K, R, t).item() == 0.0  # none checkable
    valid = torch.tensor([[True, False, False]])
    got = metrics.inlier_ratio(points, uv, depth, K, R, t, invalid_depth="outlier", valid=valid)
    assert got.item() == 1.0
    empty = metrics.inlier_ratio(
        points[:, :0], uv[:, :0], depth[:, :0], K, R, t, invalid_depth="outlier"
    )
    assert empty.shape == (1,) and empty.item() == 0.0  # eval.py: IR 0 without matches


def _patch_case(seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    M, N, P = 12, 10, 40
    o2 = np.where(rng.random((M, N)) < 0.5, rng.random((M, N)), 0.0)
    o3 = np.where(rng.random((M, N)) < 0.5, rng.random((M, N)), 0.0)
    rows = rng.integers(0, M, P)
    cols = rng.integers(0, N, P)
    rows[P // 2 :], cols[P // 2 :] = rows[: P // 2], cols[: P // 2]  # every pair twice
    rows[-5:], cols[-5:] = rows[0], cols[0]  # and one six times
    return o2, o3, rows, cols


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_patch_inlier_ratio_published_unique_ground_truth_pairs(seed: int) -> None:
    o2, o3, rows, cols = _patch_case(seed)
    ref = published_pir(*o2.shape, rows, cols, o2, o3)
    lo = torch.from_numpy(np.minimum(o2, o3))
    r, c = torch.from_numpy(rows)[None], torch.from_numpy(cols)[None]
    p = metrics.EvaluationProtocol.named("2d3dmatr")
    assert p.pir_unique_pairs and p.pir_threshold == 0.0
    got = metrics.patch_inlier_ratio(lo[r, c], threshold=p.pir_threshold, pair_indices=(r, c))
    assert got.item() == pytest.approx(ref, rel=1e-11)
    # ours: each prediction counts, with overlap > 0.3
    ours = metrics.patch_inlier_ratio(lo[r, c]).item()
    assert ours == pytest.approx(float(np.mean(np.minimum(o2, o3)[rows, cols] > 0.3)))


def test_patch_inlier_ratio_duplicates_padding_and_empty() -> None:
    ov = torch.tensor([[0.5, 0.5, 0.5, 0.0], [0.2, 0.0, 0.0, 0.0]])
    rows = torch.tensor([[1, 1, 1, 2], [3, 4, 3, 0]])
    cols = torch.tensor([[2, 2, 2, 2], [3, 4, 3, 0]])
    # sample 0: pairs (1,2) x3 and (2,2): 1 of 2 unique pairs; counted each time: 3 of 4
    got = metrics.patch_inlier_ratio(ov, threshold=0.0, pair_indices=(rows, cols))
    torch.testing.assert_close(got, torch.tensor([0.5, 1 / 3]))
    torch.testing.assert_close(
        metrics.patch_inlier_ratio(ov, threshold=0.0), torch.tensor([0.75, 0.25])
    )
    # a padded entry never shadows a real one with the same indices
    valid = torch.tensor([[False, True, True, True], [True, True, True, False]])
    got = metrics.patch_inlier_ratio(ov, threshold=0.0, valid=valid, pair_indices=(rows, cols))
    torch.testing.assert_close(got, torch.tensor([0.5, 0.5]))
    # no prediction at all: 0, as eval.py's 0 / (0 + 1e-12)
    e = torch.zeros(2, 0, dtype=torch.long)
    none = metrics.patch_inlier_ratio(torch.zeros(2, 0), threshold=0.0, pair_indices=(e, e))
    torch.testing.assert_close(none, torch.zeros(2))
    assert (
        published_pir(3, 3, np.zeros(0, int), np.zeros(0, int), np.ones((3, 3)), np.ones((3, 3)))
        == 0.0
    )


def test_patch_inlier_ratio_pir_gap_on_a_case() -> None:
    """The docs' PIR row: ours and eval.py's on one case with duplicates."""
    o2, o3, rows, cols = _patch_case(1)
    lo = torch.from_numpy(np.minimum(o2, o3))
    r, c = torch.from_numpy(rows)[None], torch.from_numpy(cols)[None]
    ours = metrics.patch_inlier_ratio(lo[r, c]).item()
    published = metrics.patch_inlier_ratio(lo[r, c], threshold=0.0, pair_indices=(r, c)).item()
    assert (ours, published) == (pytest.approx(0.2), pytest.approx(0.35))


def test_relative_rotation_error_clipped_trace_equals_published(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(0)
    R_gt = dro.axis_angle_to_matrix(torch.randn(64, 3, generator=g, dtype=torch.float64))
    R_est = dro.axis_angle_to_matrix(torch.randn(64, 3, generator=g, dtype=torch.float64))
    got = metrics.relative_rotation_error(R_est.to(dtype), R_gt.to(dtype), method="clipped_trace")
    ref = [published_rre(a.numpy(), b.numpy()) for a, b in zip(R_est, R_gt, strict=True)]
    tol = 1e-9 if dtype == torch.float64 else 2e-2  # arccos: float32 loses digits near 0/180
    torch.testing.assert_close(got, torch.tensor(ref, dtype=dtype), atol=tol, rtol=0)
    # for rotations the two methods agree away from 0 and 180 degrees
    ours = metrics.relative_rotation_error(R_est, R_gt)
    keep = (ours > 1) & (ours < 179)
    torch.testing.assert_close(ours[keep], torch.tensor(ref, dtype=torch.float64)[keep])


def test_relative_rotation_error_of_noisy_estimates() -> None:
    """The docs' RRE row: non-orthonormal estimates R (I + noise)."""
    g = torch.Generator().manual_seed(0)
    R_gt = dro.axis_angle_to_matrix(torch.randn(500, 3, generator=g, dtype=torch.float64))
    noise = 0.002 * torch.randn(500, 3, 3, generator=g, dtype=torch.float64)
    R_est = R_gt @ (torch.eye(3, dtype=torch.float64) + noise)
    ours = metrics.relative_rotation_error(R_est, R_gt)
    clipped = metrics.relative_rotation_error(R_est, R_gt, method="clipped_trace")
    ref = torch.tensor(
        [published_rre(a.numpy(), b.numpy()) for a, b in zip(R_est, R_gt, strict=True)],
        dtype=torch.float64,
    )
    # arccos near 1 turns the last bit of the trace into ~1e-6 deg
    torch.testing.assert_close(clipped, ref, atol=1e-5, rtol=0)
    # where the trace exceeds 3 the clipped formula reads 0 deg, whatever the skew part
    over = (R_est.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1) >= 3
    assert (clipped[over] == 0).all() and (ours[over] > 0).all()
    assert over.double().mean().item() == pytest.approx(0.48, abs=1e-12)
    assert ours.median().item() == pytest.approx(0.122, abs=1e-3)
    assert (ours - clipped).abs().max().item() == pytest.approx(6.11, abs=0.01)


def test_relative_rotation_error_at_180_degrees(dtype: torch.dtype) -> None:
    for axis in ([0.0, 0.0, 1.0], [1.0, 1.0, 0.0], [1.0, -2.0, 3.0]):
        a = torch.tensor([axis], dtype=dtype)
        R = dro.axis_angle_to_matrix(a / a.norm() * math.pi)
        I3 = torch.eye(3, dtype=dtype)[None]
        for method in ("angle", "clipped_trace"):
            err = metrics.relative_rotation_error(R, I3, method=method)  # type: ignore[arg-type]
            assert err.item() == pytest.approx(180.0, abs=0.05 if dtype == torch.float32 else 1e-5)


def test_registration_rmse_mean_distance() -> None:
    g = torch.Generator().manual_seed(3)
    points = torch.randn(4, 300, 3, generator=g, dtype=torch.float64)
    R_gt, t_gt = (x.expand(4, *x.shape[1:]) for x in _pose(0.0))
    R_est = dro.axis_angle_to_matrix(0.05 * torch.randn(4, 3, generator=g, dtype=torch.float64))
    t_est = 0.02 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    rms = metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt)
    mean = metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt, kind="mean_distance")
    p = points.numpy()
    for b in range(4):
        moved = p[b] @ R_est[b].numpy().T + t_est[b].numpy()
        ref = np.linalg.norm(p[b] - moved, axis=1).mean()  # GeoTransformer's "RMSE"
        assert mean[b].item() == pytest.approx(ref, rel=1e-12)
    assert (mean < rms).all()  # Jensen: strictly, unless every point moves the same
    shift = torch.tensor([[0.0, 0.03, 0.04]], dtype=torch.float64).expand(4, 3)
    only_t = metrics.registration_rmse(points, R_gt, shift, R_gt, t_gt, kind="mean_distance")
    torch.testing.assert_close(only_t, torch.full((4,), 0.05, dtype=torch.float64))
    valid = torch.zeros(4, 300, dtype=torch.bool)
    assert (
        metrics.registration_rmse(
            points, R_est, t_est, R_gt, t_gt, valid=valid, kind="mean_distance"
        )
        .isnan()
        .all()
    )


def test_registration_rmse_kinds_on_500_pairs() -> None:
    """The docs' RMSE row: how far the two "RMSE"s are apart and how many RR outcomes flip."""
    g = torch.Generator().manual_seed(0)
    points = torch.randn(500, 200, 3, generator=g, dtype=torch.float64)
    R_gt, t_gt = (
        torch.eye(3, dtype=torch.float64).expand(500, 3, 3),
        torch.zeros(500, 3, dtype=torch.float64),
    )
    R_est = dro.axis_angle_to_matrix(0.06 * torch.randn(500, 3, generator=g, dtype=torch.float64))
    t_est = 0.03 * torch.randn(500, 3, generator=g, dtype=torch.float64)
    rms = metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt)
    mean = metrics.registration_rmse(points, R_est, t_est, R_gt, t_gt, kind="mean_distance")
    gap = ((rms - mean) / rms).mean().item()
    flips = ((rms < 0.1) != (mean < 0.1)).sum().item()
    assert gap == pytest.approx(0.0958, abs=5e-4)
    assert flips == 33


def test_docs_coming_from_example_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """The runnable example of docs/metrics.rst's "Coming from 2D3D-MATR / vision3d" section."""
    code = docs_example("metrics.rst", "Coming from 2D3D-MATR / vision3d")
    exec(compile(code, "docs/metrics.rst", "exec"), {})
    assert capsys.readouterr().out
