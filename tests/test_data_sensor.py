"""The sensor model of the synthetic data: noise growing with depth, holes, the clean depth.

Flat scenes (fronto-parallel walls seen by a camera at the origin, whose clean depth is
known exactly) measure the noise and the holes; make-data and the loader carry the clean
depth; with every option off the data are those of before, bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
import torch

from diffreg_ops.cli import main
from diffreg_ops.data import (
    MatrDataset,
    SensorNoise,
    SyntheticPairs,
    SyntheticScene,
    SyntheticStream,
    collate_samples,
    default_intrinsics,
    make_pairs,
    make_scene,
    raycast_backend,
    render_rgbd,
)
from diffreg_ops.data._sensor import blob_holes
from diffreg_ops.models.train import DataConfig

F64 = torch.float64
EYE, ZERO = torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64)


def _flat_scene(*boxes: tuple[tuple[float, ...], tuple[float, ...]]) -> SyntheticScene:
    """Axis-aligned boxes ``(min corner, max corner)``, with a room's materials and lights."""
    import trimesh

    mesh = trimesh.util.concatenate(
        [trimesh.creation.box(bounds=np.array(b, dtype=np.float64)) for b in boxes]
    )
    room = make_scene(0)
    return SyntheticScene(
        "flat",
        0,
        mesh,
        np.zeros(len(mesh.faces), dtype=np.int64),
        room.materials,
        np.array([20.0, 20.0, 20.0]),
        room.free_region,
        room.lights,
    )


def _depth(scene: SyntheticScene, H: int, W: int, noise: SensorNoise | None, seed: int = 0):  # type: ignore[no-untyped-def]
    K = default_intrinsics(H, W)
    return render_rgbd(scene, K, EYE, ZERO, H, W, noise=noise, noise_seed=seed, dtype=F64).depth[0]


# three walls facing the camera at 1, 2.5 and 4 m, side by side (left to right)
STEPS = _flat_scene(
    ((-9.0, -9.0, 1.0), (-0.18, 9.0, 1.1)),
    ((-0.45, -9.0, 2.5), (0.45, 9.0, 2.6)),
    ((0.72, -9.0, 4.0), (9.0, 9.0, 4.1)),
)
# a wall at 3 m with a box in front of it at 1.5 m
BOX = _flat_scene(((-9.0, -9.0, 3.0), (9.0, 9.0, 3.1)), ((-0.3, -0.2, 1.5), (0.3, 0.2, 1.6)))
WALL = _flat_scene(((-9.0, -9.0, 2.0), (9.0, 9.0, 2.1)))


def _digest(samples) -> str:  # type: ignore[no-untyped-def]
    h = hashlib.sha256()
    for s in samples:
        for field in ("image", "depth", "points", "K", "R", "t"):
            h.update(getattr(s, field).numpy().tobytes())
        h.update(repr((s.overlap, s.scene, s.name)).encode())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- options off


def test_with_the_options_off_the_data_are_those_of_before_bit_for_bit() -> None:
    if raycast_backend() != "embree":
        pytest.skip("the digests were recorded with Embree's ray casts")
    # digests of the generator before the sensor model existed (commit b9fb42f)
    pair = make_pairs(make_scene(7), 1, height=30, width=40, seed=2)
    assert _digest(pair) == "6b881309654efba9"
    assert pair[0].depth_gt is pair[0].depth  # a perfect sensor: one map serves both
    noise = DataConfig().noise()  # what the existing configs ask for
    assert noise == SensorNoise() and not noise.changes_depth
    options = {"num_points": 64, "shuffle_buffer": 2, "height": 30, "width": 40, "noise": noise}
    it = iter(SyntheticStream(3, 2, **options))
    assert _digest([next(it) for _ in range(2)]) == "b194fe0c85a5ba86"


def test_each_part_draws_from_its_own_stream() -> None:
    old = SensorNoise(depth_std=0.01, drop_rate=0.1)
    both = old._replace(hole_blobs=0.2, edge_holes=1, shadow_baseline=0.075)
    a, b = _depth(BOX, 60, 80, old), _depth(BOX, 60, 80, both)
    kept = b > 0
    # the noise and the isolated drops are those of before; the holes only add to them
    assert torch.equal(a[kept], b[kept]) and (b[a == 0] == 0).all()
    assert float((b == 0).double().mean()) > float((a == 0).double().mean()) + 0.15


# --------------------------------------------------------------------------- noise


def test_depth_noise_std_grows_as_the_square_of_the_depth_on_flat_walls() -> None:
    clean = _depth(STEPS, 60, 80, None)
    noisy = _depth(STEPS, 60, 80, SensorNoise(depth_std=0.004))
    stds = []
    for z in (1.0, 2.5, 4.0):
        on = clean == z
        assert on.sum() > 1000  # a third of the image each
        residual = noisy[on] - z
        assert abs(float(residual.mean())) < 0.1 * 0.004 * z**2
        stds.append(float(residual.std()))
        assert stds[-1] / z**2 == pytest.approx(0.004, rel=0.1)  # depth_std is the std at 1 m
    assert stds[2] / stds[0] == pytest.approx(16.0, rel=0.15)  # z^2, not z


# --------------------------------------------------------------------------- holes


def _other_side_within(fg: torch.Tensor, r: int) -> torch.Tensor:
    """Pixels with a pixel of the other class (fg / background) within Chebyshev ``r``."""
    f = fg.double()[None, None]
    near_fg = torch.nn.functional.max_pool2d(f, 2 * r + 1, 1, r)[0, 0] > 0
    near_bg = -torch.nn.functional.max_pool2d(-f, 2 * r + 1, 1, r)[0, 0] < 1
    return torch.where(fg, near_bg, near_fg)


@pytest.mark.parametrize("width", [1, 2])
def test_edge_holes_lie_at_the_depth_discontinuities_and_only_there(width: int) -> None:
    clean = _depth(BOX, 60, 80, None)
    noise = SensorNoise(depth_std=0.01, edge_holes=width)
    lost = (_depth(BOX, 60, 80, noise) == 0) & (clean > 0)
    fg = clean < 2.0
    # every pixel with a 4-neighbour across the jump is lost ...
    f = fg.double()[None, None]
    cross = torch.nn.functional.conv2d(
        f, torch.tensor([[[[0.0, 1, 0], [1, 0, 1], [0, 1, 0]]]], dtype=F64), padding=1
    )[0, 0]
    jump = torch.where(fg, cross < 4, cross > 0)
    jump[[0, -1]] = False
    jump[:, [0, -1]] = False  # the image border is no jump
    assert lost[jump].all()
    # ... and nothing farther than `width` pixels from the other side
    assert not lost[~_other_side_within(fg, width)].any()
    # on a row through the box: `width` pixels on each side of each of its two edges
    row = lost[30]
    assert int(row.sum()) == 4 * width
    cols = torch.nonzero(fg[30])[:, 0]
    a, e = int(cols.min()), int(cols.max())
    assert row[a - width : a + width].all() and row[e - width + 1 : e + width + 1].all()
    # the holes come from the clean geometry: the depth noise does not move them
    assert torch.equal(lost, (_depth(BOX, 60, 80, noise._replace(depth_std=0.0)) == 0))


def test_a_floor_seen_at_a_grazing_angle_is_no_edge() -> None:
    # 1.5 m below the camera, up to 9 m away: its depth changes by z / (fy h) < 5 % a row
    floor = _flat_scene(((-20.0, 1.5, 0.0), (20.0, 1.6, 9.0)))
    clean = _depth(floor, 120, 160, None)
    lost = (_depth(floor, 120, 160, SensorNoise(edge_holes=1)) == 0) & (clean > 0)
    assert float(clean.max()) > 8.5 and (clean > 0).sum() > 1000 and not lost.any()
    # the same floor 0.3 m below: beyond z = 0.05 fy h = 2.2 m it is lost, as on a sensor
    low = _flat_scene(((-20.0, 0.3, 0.0), (20.0, 0.4, 9.0)))
    clean = _depth(low, 120, 160, None)
    lost = (_depth(low, 120, 160, SensorNoise(edge_holes=1)) == 0) & (clean > 0)
    assert lost[clean > 3.0].all() and not lost[(clean > 0) & (clean < 2.0)].any()


def test_the_projector_shadow_is_a_band_left_of_the_foreground_as_wide_as_the_disparity() -> None:
    H, W = 120, 160
    clean = _depth(BOX, H, W, None)
    lost = _depth(BOX, H, W, SensorNoise(shadow_baseline=0.075)) == 0
    fx = float(default_intrinsics(H, W)[0, 0])
    band = fx * 0.075 * (1 / 1.5 - 1 / 3.0)  # pixels: the disparity difference
    assert 3.0 < band < 4.0
    fg = clean < 2.0
    for v in range(H):
        cols = torch.nonzero(fg[v])[:, 0]
        if len(cols) == 0:
            assert not lost[v].any()
            continue
        a = int(cols.min())
        assert torch.nonzero(lost[v])[:, 0].tolist() == list(range(a - math.floor(band), a))
    wider = _depth(BOX, H, W, SensorNoise(shadow_baseline=0.15)) == 0
    assert int(wider[60].sum()) == math.floor(2 * band)


def test_blob_holes_are_spatially_coherent_and_take_the_asked_fraction() -> None:
    # the fraction, over many fields: the threshold comes from the filter's own variance
    rng = np.random.default_rng(0)
    fractions = [blob_holes((120, 160), 0.1, 4.8, rng).mean() for _ in range(40)]
    assert np.mean(fractions) == pytest.approx(0.1, abs=0.01) and np.std(fractions) > 0.005
    blobs = torch.stack([_depth(WALL, 60, 80, SensorNoise(hole_blobs=0.1), s) == 0 for s in (0, 1)])
    isolated = _depth(WALL, 60, 80, SensorNoise(drop_rate=0.1)) == 0
    assert not torch.equal(blobs[0], blobs[1])  # seeded per frame ...
    assert torch.equal(blobs[0], _depth(WALL, 60, 80, SensorNoise(hole_blobs=0.1), 0) == 0)

    def neighbour_lost(mask: torch.Tensor) -> float:  # P(right neighbour lost | lost)
        m = mask[..., :-1]
        return float((m & mask[..., 1:]).sum() / m.sum())

    assert neighbour_lost(blobs) > 0.8 and neighbour_lost(isolated) < 0.2
    # larger blobs: fewer, larger holes (counted as the lost pixels' boundary per area)
    big = _depth(WALL, 60, 80, SensorNoise(hole_blobs=0.1, blob_size=0.08), 0) == 0
    assert neighbour_lost(big) > neighbour_lost(blobs)


def test_bad_sensor_options_name_the_field() -> None:
    scene, K = WALL, default_intrinsics(10, 10)
    for bad, field in (
        (SensorNoise(hole_blobs=1.0), "noise.hole_blobs"),
        (SensorNoise(blob_size=0.0), "noise.blob_size"),
        (SensorNoise(edge_holes=-1), "noise.edge_holes"),
        (SensorNoise(edge_holes=1.5), "noise.edge_holes"),  # type: ignore[arg-type]
        (SensorNoise(edge_jump=0.0), "noise.edge_jump"),
        (SensorNoise(shadow_baseline=-0.1), "noise.shadow_baseline"),
        (SensorNoise(depth_std=-0.1), "noise.depth_std"),
    ):
        with pytest.raises(ValueError, match=field):
            render_rgbd(scene, K, EYE, ZERO, 10, 10, noise=bad)
    with pytest.raises(ValueError, match=r"\[data\] hole_blobs"):
        DataConfig(hole_blobs=1.5)
    with pytest.raises(ValueError, match=r"\[data\] depth_noise"):
        DataConfig(depth_noise=-0.01)


# --------------------------------------------------------------------------- the clean depth

KINECT = [
    "--depth-noise", "0.0025", "--drop-rate", "0.01", "--hole-blobs", "0.05",
    "--edge-holes", "1", "--shadow-baseline", "0.075",
]  # fmt: skip
KINECT_NOISE = SensorNoise(
    depth_std=0.0025, drop_rate=0.01, hole_blobs=0.05, edge_holes=1, shadow_baseline=0.075
)


def test_the_clean_depth_round_trips_through_make_data_and_the_loader(tmp_path) -> None:  # type: ignore[no-untyped-def]
    make = ["make-data", "--scenes", "1", "--pairs-per-scene", "2", "--size", "30x40"]
    assert main([*make, "--out", str(tmp_path / "k"), *KINECT, "--seed", "4", "--no-progress"]) == 0
    written = MatrDataset(tmp_path / "k", "train", image_scale=1.0, dtype=F64)
    made = SyntheticPairs(1, 2, seed=4, height=30, width=40, noise=KINECT_NOISE, dtype=F64)
    meta = json.loads((tmp_path / "k" / "metadata" / "train.json").read_text())["entries"]
    for k in range(2):
        s, ref = written[k], made[k]
        assert meta[k]["depth_gt_file"].endswith(f"depth_gt_{k:06d}.png")
        assert torch.equal(s.depth, ref.depth) and torch.equal(s.depth_gt, ref.depth_gt)
        assert s.overlap == ref.overlap
        sensor_lost = (s.depth == 0) & (s.depth_gt > 0)
        assert sensor_lost.float().mean() > 0.05  # the sensor lost depth the truth has
        assert not torch.equal(s.depth[s.depth > 0], s.depth_gt[s.depth > 0])  # and is noisy
    batch = collate_samples([written[0], written[1]])
    assert torch.equal(batch.depth_gt[1], written[1].depth_gt)
    # a perfect sensor (and real data): no clean file, the one depth map serves both
    assert main([*make, "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    assert not list((tmp_path / "c").rglob("depth_gt_*"))
    plain = MatrDataset(tmp_path / "c", "train", image_scale=1.0)[0]
    assert plain.depth_gt is plain.depth


def test_a_missing_depth_gt_defaults_to_the_depth_in_a_batch() -> None:
    s = make_pairs(make_scene(0), 1, height=30, width=40)[0]._replace(depth_gt=None)
    batch = collate_samples([s]).to(dtype=F64)
    assert batch.depth_gt.dtype == F64 and torch.equal(batch.depth_gt, batch.depth)
