"""Ray casting: backends against each other and exact ray casts, resolutions, noise, options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffreg_ops import ShapeError, pixel_rays
from diffreg_ops.data import (
    RAYCAST_BACKENDS,
    SensorNoise,
    camera_trajectory,
    default_intrinsics,
    make_scene,
    raycast_backend,
    render_rgbd,
)

from .helpers import first_hit

F64 = torch.float64


def test_backends_agree_and_depth_is_z() -> None:
    scene = make_scene(6)
    R, t = camera_trajectory(scene, 1, seed=1)
    K = default_intrinsics(18, 24)
    em = render_rgbd(scene, K, R[0], t[0], 18, 24, backend="embree", dtype=F64)
    tri = render_rgbd(scene, K, R[0], t[0], 18, 24, backend="triangle", dtype=F64)
    same = em.depth == tri.depth
    assert same.double().mean() > 0.95  # they differ only on triangle-edge rays
    assert torch.equal(em.image[:, same[0]], tri.image[:, same[0]])
    # depth is the camera-frame z of the hit, not the ray length: the hit point projects back
    # to its pixel with that depth
    gv, gu = torch.meshgrid(
        torch.arange(18.0, dtype=F64), torch.arange(24.0, dtype=F64), indexing="ij"
    )
    rays = pixel_rays(torch.stack([gu, gv], -1).reshape(1, -1, 2), K)[0] @ R[0]
    c = (-(R[0].T @ t[0])).numpy()
    _, z = first_hit(scene, c, rays.numpy())
    assert np.allclose(np.round(z * 1000) / 1000, em.depth[0].numpy().ravel(), atol=1e-9)


@pytest.mark.parametrize("size", [(120, 160), (60, 80), (31, 47)])
def test_resolutions_and_default_intrinsics(size: tuple[int, int]) -> None:
    H, W = size
    K = default_intrinsics(H, W)
    assert torch.allclose(
        K[:2, :2].diagonal(), torch.tensor([585 * W / 640, 585 * H / 480], dtype=F64)
    )
    assert (K[0, 2], K[1, 2]) == ((W - 1) / 2, (H - 1) / 2)
    scene = make_scene(1)
    R, t = camera_trajectory(scene, 1)
    frame = render_rgbd(scene, K, R[0], t[0], H, W)
    assert frame.image.shape == (3, H, W) and frame.depth.shape == (1, H, W)
    assert frame.image.dtype == torch.float32
    # 8-bit image and millimetre depth, as on disk
    levels = frame.image.double() * 255
    assert (levels - levels.round()).abs().max() < 1e-4
    mm = frame.depth.double() * 1000
    assert (mm - mm.round()).abs().max() < 1e-3


def test_sensor_noise_statistics() -> None:
    scene = make_scene(2)
    R, t = camera_trajectory(scene, 1)
    K = default_intrinsics(60, 80)
    clean = render_rgbd(scene, K, R[0], t[0], 60, 80, dtype=F64)
    noisy = render_rgbd(scene, K, R[0], t[0], 60, 80, dtype=F64, noise=SensorNoise(depth_std=0.01))
    z = clean.depth[0]
    rel = (noisy.depth[0] - z) / z**2  # ~ N(0, 0.01) plus the millimetre rounding
    assert 0.008 < float(rel.std()) < 0.012 and abs(float(rel.mean())) < 0.002
    dropped = render_rgbd(scene, K, R[0], t[0], 60, 80, noise=SensorNoise(drop_rate=0.3))
    assert abs(float((dropped.depth == 0).float().mean()) - 0.3) < 0.03
    assert torch.equal(dropped.image, clean.image.float())
    grainy = render_rgbd(scene, K, R[0], t[0], 60, 80, noise=SensorNoise(image_std=0.05), dtype=F64)
    assert 0.03 < float((grainy.image - clean.image).std()) < 0.06
    again = render_rgbd(scene, K, R[0], t[0], 60, 80, noise=SensorNoise(drop_rate=0.3))
    assert torch.equal(again.depth, dropped.depth)  # seeded
    other = render_rgbd(
        scene, K, R[0], t[0], 60, 80, noise=SensorNoise(drop_rate=0.3), noise_seed=1
    )
    assert not torch.equal(other.depth, dropped.depth)


def test_render_options_are_validated() -> None:
    scene = make_scene(0)
    R, t = camera_trajectory(scene, 1)
    K = default_intrinsics(10, 10)
    assert raycast_backend("auto") in ("embree", "triangle") and "auto" in RAYCAST_BACKENDS
    with pytest.raises(ValueError, match="'auto', 'embree', 'triangle'"):
        render_rgbd(scene, K, R[0], t[0], 10, 10, backend="optix")
    with pytest.raises(ValueError, match="drop_rate"):
        render_rgbd(scene, K, R[0], t[0], 10, 10, noise=SensorNoise(drop_rate=1.0))
    with pytest.raises(ValueError, match="height"):
        render_rgbd(scene, K, R[0], t[0], 0, 10)
    with pytest.raises(ShapeError, match="K"):
        render_rgbd(scene, K[:2], R[0], t[0], 10, 10)


def test_auto_falls_back_to_trimesh_without_embreex(monkeypatch: pytest.MonkeyPatch) -> None:
    import diffreg_ops.data.raycast as raycast

    scene = make_scene(8)
    R, t = camera_trajectory(scene, 1)
    K = default_intrinsics(12, 16)
    with_embree = render_rgbd(scene, K, R[0], t[0], 12, 16)
    monkeypatch.setattr(raycast, "_has_module", lambda name: name != "embreex")
    assert raycast_backend("auto") == "triangle"
    with pytest.raises(ImportError, match="embreex"):
        raycast_backend("embree")
    fallback = render_rgbd(scene, K, R[0], t[0], 12, 16)  # "auto" runs trimesh's intersector
    assert "triangle" in scene._intersectors
    assert (fallback.depth == with_embree.depth).float().mean() > 0.95
    monkeypatch.setattr(raycast, "_has_module", lambda name: False)
    with pytest.raises(ImportError, match="rtree"):
        raycast_backend("auto")
