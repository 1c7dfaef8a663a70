"""SyntheticStream: deterministic, disjoint across workers and ranks, never the test scenes."""

from __future__ import annotations

import itertools

import pytest
import torch

from diffreg_ops.data import SyntheticPairs, SyntheticStream, collate_samples, subsample_points
from diffreg_ops.models import DataConfig

SMALL = {"height": 24, "width": 32}


def _take(stream: SyntheticStream, n: int) -> list:  # type: ignore[type-arg]
    return list(itertools.islice(iter(stream), n))


def test_stream_is_deterministic_and_subsamples() -> None:
    a = _take(SyntheticStream(5, 2, num_points=50, shuffle_buffer=3, **SMALL), 4)
    b = _take(SyntheticStream(5, 2, num_points=50, shuffle_buffer=3, **SMALL), 4)
    for x, y in zip(a, b, strict=True):
        assert x.name == y.name
        assert torch.equal(x.image, y.image) and torch.equal(x.points, y.points)
        assert x.points.shape == (50, 3)
    # another seed: other scenes
    c = _take(SyntheticStream(6, 2, shuffle_buffer=1, **SMALL), 2)
    assert not torch.equal(c[0].image, a[0].image)


def test_stream_scenes_are_disjoint_across_workers_and_ranks() -> None:
    seen: set[int] = set()
    total = 0
    for rank, world in ((0, 2), (1, 2)):
        stream = SyntheticStream(0, rank=rank, world_size=world)
        for worker in range(3):
            idx = list(itertools.islice(stream.scene_indices(worker, 3), 50))
            total += len(idx)
            seen.update(idx)
    assert len(seen) == total  # no scene in two sub-streams
    assert seen == set(range(total))  # and together they cover the first ``total`` scenes
    # resuming with ``start`` skips the scenes used before
    s = SyntheticStream(0, rank=1, world_size=2, start=4)
    assert next(s.scene_indices(0, 3)) == 3 + 4 * 6


def test_stream_never_renders_a_held_out_scene() -> None:
    stream = SyntheticStream(0)
    train = {stream.scene_seed(s) for s in range(5000)}
    held_out = SyntheticPairs(20, 5, seed=1000)
    test = {int(held_out.scene(s).seed) for s in range(20)}
    assert len(train) == 5000 and not train & test
    with pytest.raises(ValueError, match="test_seed"):
        DataConfig(kind="stream", seed=1000, test_seed=1000)


def test_stream_in_dataloader_workers_gives_disjoint_scenes() -> None:
    stream = SyntheticStream(0, 1, num_points=40, shuffle_buffer=1, **SMALL)
    loader = torch.utils.data.DataLoader(
        stream, batch_size=2, num_workers=2, collate_fn=collate_samples
    )
    batches = list(itertools.islice(iter(loader), 4))
    scenes = [s for b in batches for s in b.scene]
    assert len(set(scenes)) == len(scenes) == 8  # one pair per scene, none repeated
    # batches alternate between the two workers' sub-streams: scenes 0, 2, ... and 1, 3, ...
    first = [int(s.rsplit("-", 1)[1]) for s in batches[0].scene]
    assert all(i % 2 == 0 for i in first)
    assert batches[0].points.shape == (2, 40, 3) and batches[0].image.dtype == torch.float32
    assert bool(batches[0].points_mask.all())  # subsampled clouds of one size: no padding


def test_stream_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="rank"):
        SyntheticStream(0, rank=2, world_size=2)
    with pytest.raises(ValueError, match="pairs_per_scene"):
        SyntheticStream(0, 0)
    with pytest.raises(ValueError, match="unknown"):
        SyntheticStream(0, colour=True)
    with pytest.raises(ValueError, match="num"):
        subsample_points(torch.rand(3, 3), 0, torch.Generator())
    p = subsample_points(torch.rand(3, 3), 5, torch.Generator().manual_seed(0))
    assert p.shape == (5, 3)  # with repetition from a small cloud
