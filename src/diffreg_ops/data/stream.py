"""An endless stream of freshly generated synthetic pairs, for training without repeats.

:class:`SyntheticStream` is an :class:`~torch.utils.data.IterableDataset`: every scene it
renders is new, so a model trained on it never sees a room twice. Generation runs in
:class:`~torch.utils.data.DataLoader` worker processes while the main process trains.

The stream is split into ``world_size x num_workers`` disjoint sub-streams: sub-stream
``g = rank * num_workers + worker`` renders scenes ``g, g + G, g + 2 G, ...`` (``G`` the
number of sub-streams), scene ``s`` being ``make_scene(seed', ...)`` with ``seed'``
derived from ``(seed, s)`` exactly as :class:`~diffreg_ops.data.SyntheticPairs` derives it.
Each sub-stream is deterministic: the same arguments give the same samples, bit for bit.
Evaluation sets made with another ``seed`` share no scene with it.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch

from . import _seeds
from .sample import Sample
from .scene import make_scene
from .synthetic import PAIR_OPTIONS, make_pairs

__all__ = ["SyntheticStream", "subsample_points"]


def subsample_points(points: torch.Tensor, num: int, generator: torch.Generator) -> torch.Tensor:
    """``num`` points of an :math:`(N, 3)` cloud: without repetition when ``N >= num``.

    Example:
        >>> subsample_points(torch.rand(10, 3), 4, torch.Generator().manual_seed(0)).shape
        torch.Size([4, 3])
    """
    n = points.shape[0]
    if num < 1 or n < 1:
        raise ValueError(f"num: expected >= 1 and a non-empty cloud, got num={num}, N={n}")
    if n >= num:
        idx = torch.randperm(n, generator=generator)[:num]
    else:
        idx = torch.randint(0, n, (num,), generator=generator)
    return points[idx]


class SyntheticStream(torch.utils.data.IterableDataset[Sample]):
    """Synthetic pairs of new scenes, endlessly (see the module docstring for the split).

    Args:
        seed: the stream's seed (scene seeds are derived from it and the scene index).
        pairs_per_scene: pairs rendered from each scene.
        num_points: subsample each cloud to this many points (``None``: keep them all).
        rank: this process's rank (distributed training).
        world_size: the number of processes.
        start: skip the first ``start`` scenes of every sub-stream (to resume training
            without repeating a scene).
        shuffle_buffer: samples held and drawn from at random, so that consecutive samples
            mostly come from different scenes (1: the order of generation).
        **options: keyword options of :func:`~diffreg_ops.data.make_pairs` (``height``,
            ``width``, ``noise``, ...).

    Raises:
        ValueError: bad counts or options.

    Example:
        >>> stream = SyntheticStream(0, 1, shuffle_buffer=1, height=30, width=40)
        >>> s = next(iter(stream))
        >>> s.image.shape, s.scene
        (torch.Size([3, 30, 40]), 'stream-0-0000000')
    """

    def __init__(
        self,
        seed: int = 0,
        pairs_per_scene: int = 4,
        *,
        num_points: int | None = None,
        rank: int = 0,
        world_size: int = 1,
        start: int = 0,
        shuffle_buffer: int = 16,
        **options: Any,
    ) -> None:
        super().__init__()
        for name, v, low in (
            ("pairs_per_scene", pairs_per_scene, 1),
            ("world_size", world_size, 1),
            ("rank", rank, 0),
            ("start", start, 0),
            ("shuffle_buffer", shuffle_buffer, 1),
        ):
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: expected an int >= {low}, got {v!r}")
        if rank >= world_size:
            raise ValueError(f"rank: expected < world_size={world_size}, got {rank}")
        if num_points is not None and num_points < 1:
            raise ValueError(f"num_points: expected >= 1 or None, got {num_points!r}")
        unknown = sorted(set(options) - set(PAIR_OPTIONS))
        if unknown:
            raise ValueError(f"options: unknown {unknown}; valid: {list(PAIR_OPTIONS)}")
        self.seed, self.pairs_per_scene, self.num_points = seed, pairs_per_scene, num_points
        self.rank, self.world_size, self.start = rank, world_size, start
        self.shuffle_buffer, self.options = shuffle_buffer, options

    def scene_indices(self, worker: int = 0, num_workers: int = 1) -> Iterator[int]:
        """The scene indices of one sub-stream, endlessly."""
        streams = self.world_size * num_workers
        s = self.rank * num_workers + worker + self.start * streams
        while True:
            yield s
            s += streams

    def scene_seed(self, index: int) -> int:
        """The :func:`~diffreg_ops.data.make_scene` seed of scene ``index``."""
        return _seeds.scene_seed(self.seed, index)

    def _pairs(self, worker: int, num_workers: int) -> Iterator[Sample]:
        g = torch.Generator().manual_seed(
            _seeds.scene_seed(self.seed, 0x5AB5 + self.rank * num_workers + worker) + self.start
        )
        for s in self.scene_indices(worker, num_workers):
            scene = make_scene(self.scene_seed(s), name=f"stream-{self.seed}-{s:07d}")
            try:
                pairs = make_pairs(scene, self.pairs_per_scene, seed=self.seed, **self.options)
            except RuntimeError:  # a room with too little overlap along its path: skip it
                continue
            for p in pairs:
                if self.num_points is not None:
                    p = p._replace(points=subsample_points(p.points, self.num_points, g))
                yield p

    def __iter__(self) -> Iterator[Sample]:
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        g = torch.Generator().manual_seed(
            _seeds.scene_seed(self.seed, 0xB0F + self.rank * num_workers + worker) + self.start
        )
        buffer: list[Sample] = []
        for p in self._pairs(worker, num_workers):
            buffer.append(p)
            if len(buffer) >= self.shuffle_buffer:
                i = int(torch.randint(len(buffer), (1,), generator=g))
                buffer[i], buffer[-1] = buffer[-1], buffer[i]
                yield buffer.pop()
