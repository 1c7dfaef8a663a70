"""Synthetic pairs: determinism, geometry against exact ray casts, cloud frames, options."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffreg_ops import pixel_rays, project_points
from diffreg_ops.data import (
    SensorNoise,
    SyntheticPairs,
    image_cloud_overlap,
    make_pairs,
    make_scene,
)

from .helpers import first_hit

F64 = torch.float64
VOXEL = 0.025


def _assert_samples_equal(a, b) -> None:
    for field in ("image", "depth", "points", "K", "R", "t"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and torch.equal(x, y), field
    assert a.overlap == b.overlap and a.scene == b.scene and a.name == b.name


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_the_same_pairs_bit_for_bit() -> None:
    noise = SensorNoise(depth_std=0.003, drop_rate=0.05, image_std=0.01)
    kw = {"height": 60, "width": 80, "seed": 3, "noise": noise}
    a = make_pairs(make_scene(11), 2, **kw)
    b = make_pairs(make_scene(11), 2, **kw)
    for x, y in zip(a, b, strict=True):
        _assert_samples_equal(x, y)
    other = make_pairs(make_scene(11), 1, **{**kw, "seed": 4})[0]
    assert not torch.equal(other.image, a[0].image)
    assert not np.array_equal(make_scene(12).room_size, make_scene(11).room_size)


def test_the_sensor_model_never_changes_which_pairs_are_drawn() -> None:
    # the overlap that selects the pairs is the clean geometry's, so a noisy set holds the
    # clean set's pairs (a noisy cloud's own overlap is lower, and this scene's too low)
    kw = {"height": 60, "width": 80, "seed": 3}
    noise = SensorNoise(depth_std=0.01, drop_rate=0.1)
    clean = make_pairs(make_scene(11), 3, **kw)
    noisy = make_pairs(make_scene(11), 3, noise=noise, **kw)
    for a, b in zip(clean, noisy, strict=True):
        assert a.name == b.name and a.overlap == b.overlap
        assert torch.equal(a.depth_gt, b.depth_gt) and torch.equal(a.R, b.R)
        assert not torch.equal(a.depth, b.depth) and a.points.shape != b.points.shape
        # the noisy cloud: same surface, its own overlap lower
        own = image_cloud_overlap(
            b.points[None].double(), b.depth_gt[None].double(), b.K[None].double(),
            b.R[None].double(), b.t[None].double(), VOXEL,
        )  # fmt: skip
        assert float(own[0]) < b.overlap


def test_dataset_items_are_the_scene_pairs_and_deterministic() -> None:
    ds = SyntheticPairs(2, 2, seed=5, height=30, width=40)
    assert len(ds) == 4
    items = [ds[k] for k in range(4)]
    assert [s.scene for s in items] == ["synthetic-0000"] * 2 + ["synthetic-0001"] * 2
    again = SyntheticPairs(2, 2, seed=5, height=30, width=40)
    _assert_samples_equal(again[3], items[3])  # random access, fresh cache
    _assert_samples_equal(ds[-1], items[3])
    direct = make_pairs(ds.scene(1), 2, seed=5, height=30, width=40)
    _assert_samples_equal(direct[1], items[3])
    with pytest.raises(IndexError):
        ds[4]
    with pytest.raises(ValueError, match="unknown"):
        SyntheticPairs(1, 1, heigth=30)
    with pytest.raises(ValueError, match="num_scenes"):
        SyntheticPairs(0, 1)


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("scene_seed", [0, 4])
def test_cloud_points_match_the_rendered_depth_and_the_overlap_is_recomputed(
    scene_seed: int,
) -> None:
    H, W = 60, 80
    scene = make_scene(scene_seed)
    pairs = make_pairs(scene, 2, height=H, width=W, seed=1, cloud_frame="world")
    gv, gu = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    plane = np.concatenate(
        [
            scene.face_normals,
            np.einsum("ij,ij->i", scene.face_normals, scene.face_origins)[:, None],
        ],
        1,
    )
    for s in pairs:
        assert s.overlap >= 0.5
        P, K, R, t = (x.to(F64) for x in (s.points, s.K, s.R, s.t))
        D = s.depth.to(F64)
        # the stated overlap is exactly what image_cloud_overlap computes from the sample
        again = image_cloud_overlap(P[None], D[None], K, R[None], t[None], VOXEL)
        assert float(again[0]) == s.overlap

        uv, z = (x[0] for x in project_points(P[None], K, R[None], t[None]))
        c = (-(R.T @ t)).numpy()
        # exact rays towards every point: which points lie on the surface the camera sees
        face, z_hit = first_hit(scene, c, (P.numpy() - c) / z.numpy()[:, None])
        nearest = uv.round()
        inside = (
            (z > 0) & (nearest >= 0).all(1) & (nearest[:, 0] <= W - 1) & (nearest[:, 1] <= H - 1)
        )
        seen = inside & torch.from_numpy(np.abs(z_hit - z.numpy()) < 2e-3)
        # which face every pixel centre sees
        rays = pixel_rays(torch.stack([gu, gv], -1).reshape(1, -1, 2), K)[0] @ R
        face_map = torch.from_numpy(first_hit(scene, c, rays.numpy())[0].reshape(H, W))
        u0 = uv[:, 0].floor().clamp(0, W - 2).long()
        v0 = uv[:, 1].floor().clamp(0, H - 2).long()
        same = seen & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] <= H - 1)
        planes = torch.from_numpy(plane)
        fp = torch.from_numpy(np.maximum(face, 0))
        inv = torch.where(D[0] > 0, 1.0 / D[0], 0.0)
        fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
        interp_inv = torch.zeros_like(z)
        for du, dv, w in (
            (0, 0, (1 - fu) * (1 - fv)),
            (1, 0, fu * (1 - fv)),
            (0, 1, (1 - fu) * fv),
            (1, 1, fu * fv),
        ):
            fn = face_map[v0 + dv, u0 + du]
            same &= (fn >= 0) & ((planes[fn.clamp(min=0)] - planes[fp]).abs().max(1).values < 1e-9)
            interp_inv += w * inv[v0 + dv, u0 + du]
        # where the four pixels around a point see the point's own plane, the rendered depth
        # (interpolated in 1/z, exact on a plane) equals the point's depth to the millimetre
        # quantisation of the depth map, far inside the voxel size
        assert same.sum() >= 0.3 * len(P)
        err = (z - 1.0 / interp_inv)[same].abs()
        assert float(err.max()) < 3e-3
        # and the overlap is the fraction of points on the visible surface, give or take
        # edge pixels
        assert abs(s.overlap - float(seen.double().mean())) < 0.05


def test_camera_and_world_cloud_frames_describe_the_same_pair() -> None:
    kw = {"height": 30, "width": 40, "seed": 2}
    cam = make_pairs(make_scene(2), 1, cloud_frame="camera", **kw)[0]
    world = make_pairs(make_scene(2), 1, cloud_frame="world", **kw)[0]
    assert torch.equal(cam.image, world.image) and torch.equal(cam.depth, world.depth)
    a = project_points(
        cam.points.to(F64)[None], cam.K.to(F64), cam.R.to(F64)[None], cam.t.to(F64)[None]
    )
    b = project_points(
        world.points.to(F64)[None], world.K.to(F64), world.R.to(F64)[None], world.t.to(F64)[None]
    )
    assert torch.allclose(a[0], b[0], atol=2e-3) and torch.allclose(a[1], b[1], atol=1e-5)


def test_images_have_texture_and_depth_has_edges() -> None:
    for seed in range(3):
        s = make_pairs(make_scene(seed), 1, height=60, width=80)[0]
        assert s.image.std() > 0.05 and 0 <= s.image.min() and s.image.max() <= 1
        grad = (s.image[:, :, 1:] - s.image[:, :, :-1]).abs().mean()
        assert grad > 0.01
        assert (s.depth > 0).float().mean() > 0.99 and 0.3 < s.depth.max() < 10.0
        jumps = (s.depth[:, :, 1:] - s.depth[:, :, :-1]).abs()
        assert jumps.max() > 0.2  # occlusion boundaries


# --------------------------------------------------------------------------- options


def test_pair_options_are_validated() -> None:
    scene = make_scene(0)
    with pytest.raises(ValueError, match="cloud_frame"):
        make_pairs(scene, 1, height=10, width=10, cloud_frame="fragment")
    with pytest.raises(ValueError, match="min_overlap"):
        make_pairs(scene, 1, height=10, width=10, min_overlap=1.5)
    with pytest.raises(RuntimeError, match="lower min_overlap"):
        make_pairs(scene, 1, height=10, width=10, min_overlap=1.0, max_tries=2)


def test_custom_intrinsics_and_float64() -> None:
    K = torch.tensor([[40.0, 0.0, 20.0], [0.0, 40.0, 15.0], [0.0, 0.0, 1.0]])
    s = make_pairs(make_scene(0), 1, height=30, width=40, K=K, dtype=F64)[0]
    assert s.K.dtype == F64 and torch.equal(s.K, K.double())
    assert all(getattr(s, f).dtype == F64 for f in ("image", "depth", "points", "R", "t"))
    assert math.isfinite(s.overlap)
