"""Training of the reference model: configs, data, DDP, checkpoints.

``diffreg-ops train CONFIG`` calls :func:`train` (``diffreg-ops eval``:
:mod:`~diffreg_ops.models.evaluation`). A config is a TOML file with three tables, every
hyper-parameter spelled out: ``[model]`` (:class:`~diffreg_ops.models.ModelConfig`), ``[data]``
(:class:`DataConfig`) and ``[train]`` (:class:`TrainConfig`); see
``src/diffreg_ops/models/configs/``.

Multi-process training: launch with ``torchrun --nproc_per_node P -m diffreg_ops.cli train
CONFIG``; each process takes ``batch_size`` samples of a global batch of
``P batch_size`` (gloo on CPU, nccl on CUDA) and DistributedDataParallel averages the
gradients. Every loss term is a mean of per-sample means, so the update equals that of one
process with a ``P`` times larger batch (exactly for the metric and offset terms; the
RANSAC hypotheses and CSD noise of the pose term are drawn per process).

Checkpoints hold only tensors and plain values and are loaded with ``weights_only=True``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import torch

from .._checks import check_choice
from ..data import (
    MatrDataset,
    Sample,
    SampleBatch,
    SensorNoise,
    SyntheticPairs,
    SyntheticStream,
    collate_samples,
)
from ..data.raycast import check_noise
from ._checkpoint import CheckpointError, load_weights, read_checkpoint, truncate_log
from .config import from_table, read_tables
from .model import ModelConfig, ReferenceModel

__all__ = [
    "CheckpointError",
    "DataConfig",
    "PreparedPairs",
    "TrainConfig",
    "load_checkpoint",
    "load_config",
    "load_pretrained",
    "make_dataset",
    "save_checkpoint",
    "shipped_data_config",
    "train",
]

DataKind = Literal["synthetic", "stream", "matr"]


@dataclass
class DataConfig:
    """The ``[data]`` table.

    Attributes:
        kind: ``"synthetic"`` (a fixed set generated in memory), ``"stream"`` (training
            pairs of ever new scenes, :class:`~diffreg_ops.data.SyntheticStream`, generated
            in ``workers`` DataLoader processes) or ``"matr"`` (a 2D3D-MATR layout folder,
            e.g. written by ``diffreg-ops make-data``).
        root: the training folder of ``kind = "matr"``.
        test_root: the folder of the held-out pairs (2D3D-MATR layout, split
            ``test_split``), for any kind; default: ``root`` for ``kind = "matr"``, and
            synthetic pairs of ``test_seed`` otherwise.
        image_scale: ``MatrDataset``'s ``image_scale`` (``"auto"``: 7-Scenes' 585/525 for
            its scenes, or a number).
        train_split: split of the training pairs (``matr``).
        test_split: split of the evaluation pairs (``matr``).
        scenes: synthetic training scenes.
        pairs_per_scene: synthetic pairs per scene.
        seed: seed of the synthetic training scenes.
        test_scenes: synthetic evaluation scenes.
        test_pairs_per_scene: synthetic evaluation pairs per scene.
        test_seed: seed of the evaluation scenes (different from ``seed``: held out).
        height: synthetic image rows.
        width: synthetic image columns.
        num_points: points each cloud is subsampled to (deterministically per pair).
        workers: DataLoader worker processes generating the stream (``kind = "stream"``;
            0: in the main process).
        shuffle_buffer: samples the stream holds and draws from at random.
        depth_noise: the sensor model of the synthetic pairs (``kind = "synthetic"`` or
            ``"stream"``, and the synthetic held-out pairs; a ``test_root`` folder carries
            its own): the depth noise's standard deviation at 1 m, growing as ``z**2``
            (:class:`~diffreg_ops.data.SensorNoise`'s ``depth_std``, ``make-data
            --depth-noise``). This and the sensor keys below are off by default; the model
            reads the sensor's depth, its losses and the metrics the clean one.
        drop_rate: isolated pixels whose depth is lost.
        image_noise: the image noise's standard deviation (``SensorNoise.image_std``).
        hole_blobs: fraction of pixels lost in blob-shaped holes.
        blob_size: the blobs' scale, a fraction of the image width.
        edge_holes: pixels lost on each side of a depth edge.
        edge_jump: relative depth jump that makes an edge.
        shadow_baseline: projector baseline in metres (pixels in its shadow are lost).
    """

    kind: str = "synthetic"
    root: str = ""
    test_root: str = ""
    image_scale: float | str = "auto"
    train_split: str = "train"
    test_split: str = "test"
    scenes: int = 4
    pairs_per_scene: int = 4
    seed: int = 0
    test_scenes: int = 2
    test_pairs_per_scene: int = 2
    test_seed: int = 1000
    height: int = 120
    width: int = 160
    num_points: int = 1024
    workers: int = 1
    shuffle_buffer: int = 16
    depth_noise: float = 0.0
    drop_rate: float = 0.0
    image_noise: float = 0.0
    hole_blobs: float = 0.0
    blob_size: float = 0.03
    edge_holes: int = 0
    edge_jump: float = 0.05
    shadow_baseline: float = 0.0

    def noise(self) -> SensorNoise:
        """The sensor model of the synthetic pairs, from the ``[data]`` sensor keys."""
        return SensorNoise(
            depth_std=self.depth_noise,
            drop_rate=self.drop_rate,
            image_std=self.image_noise,
            hole_blobs=self.hole_blobs,
            blob_size=self.blob_size,
            edge_holes=self.edge_holes,
            edge_jump=self.edge_jump,
            shadow_baseline=self.shadow_baseline,
        )

    def __post_init__(self) -> None:
        check_choice(self.kind, "[data] kind", DataKind)
        if self.kind == "matr" and not self.root:
            raise ValueError("[data] root: required for kind = 'matr'")
        if self.kind in ("synthetic", "stream") and self.seed == self.test_seed:
            raise ValueError(
                f"[data] seed: the training scenes must differ from the held-out ones "
                f"(test_seed), both are {self.seed}"
            )
        if self.workers < 0:
            raise ValueError(f"[data] workers: expected >= 0, got {self.workers}")
        try:
            check_noise(self.noise())
        except ValueError as exc:  # name the [data] key, not the SensorNoise field
            msg = str(exc)
            for field, key in (("depth_std", "depth_noise"), ("image_std", "image_noise")):
                msg = msg.replace(f"noise.{field}:", f"noise.{key}:")
            raise ValueError(msg.replace("noise.", "[data] ", 1)) from None


@dataclass
class TrainConfig:
    """The ``[train]`` table.

    Attributes:
        out_dir: folder of checkpoints (``last.pt``) and the log (``log.jsonl``).
        steps: optimiser steps.
        batch_size: samples per process and step.
        optimizer: ``"adamw"`` or ``"sgd"`` (momentum 0.9).
        lr: learning rate (cosine decay to 5 % over ``steps``).
        weight_decay: weight decay.
        grad_clip: gradient-norm clip (0: none).
        seed: seed of initialisation, sample order and random draws.
        log_every: steps between log lines.
        ckpt_every: steps between checkpoints (and at the end).
        resume: continue from ``out_dir/last.pt`` when it exists; ``log.jsonl`` is cut
            back to its step (a run that starts at step 0 starts a new log).
        device: ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
        threads: torch CPU threads per process (0: torch's default).
        eval_batch_size: batch size of :func:`evaluate`.
    """

    out_dir: str = "runs/reference"
    steps: int = 100
    batch_size: int = 4
    optimizer: str = "adamw"
    lr: float = 2e-3
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 100
    resume: bool = True
    device: str = "auto"
    threads: int = 0
    eval_batch_size: int = 4


def load_config(path: str | Path) -> tuple[ModelConfig, DataConfig, TrainConfig]:
    """Read a TOML config (tables ``[model]``, ``[data]``, ``[train]``; all optional).

    Args:
        path: the TOML file.

    Returns:
        ``(model, data, train)`` configs.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unknown tables or keys (the message lists the valid ones), bad values.
    """
    raw = read_tables(path, ("model", "data", "train"))
    return (
        ModelConfig.from_dict(raw["model"]),
        from_table(DataConfig, raw["data"], "data"),
        from_table(TrainConfig, raw["train"], "train"),
    )


class PreparedPairs(torch.utils.data.Dataset[Sample]):
    """Pairs whose clouds are subsampled to ``num_points``, deterministically per index.

    Args:
        base: a dataset of :class:`~diffreg_ops.data.Sample`.
        num_points: points kept per cloud (with repetition when a cloud is smaller).
        seed: seed of the subsampling.

    Raises:
        ValueError: ``num_points < 1``.
    """

    def __init__(self, base: Any, num_points: int, seed: int = 0) -> None:
        if num_points < 1:
            raise ValueError(f"num_points: expected >= 1, got {num_points}")
        self.base, self.num_points, self.seed = base, num_points, seed
        self._cache: dict[int, Sample] = {}

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> Sample:
        if index not in self._cache:
            s = self.base[index]
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + index)
            n = s.points.shape[0]
            if n >= self.num_points:
                idx = torch.randperm(n, generator=g)[: self.num_points]
            else:
                idx = torch.randint(0, n, (self.num_points,), generator=g)
            self._cache[index] = s._replace(points=s.points[idx].float())
        return self._cache[index]

    def batch(self, indices: list[int]) -> SampleBatch:
        """The items ``indices`` as a float32 :class:`~diffreg_ops.data.SampleBatch`."""
        return _float32([self[i] for i in indices])


def _float32(items: list[Sample]) -> SampleBatch:
    """Samples whose clouds have one size as a float32 :class:`~diffreg_ops.data.SampleBatch`."""
    return collate_samples([_as_float32(s) for s in items])


def _as_float32(s: Sample) -> Sample:
    return s._replace(
        image=s.image.float(),
        depth=s.depth.float(),
        points=s.points.float(),
        K=s.K.float(),
        R=s.R.float(),
        t=s.t.float(),
        depth_gt=None if s.depth_gt is None else s.depth_gt.float(),
    )


def _stream_loader(
    data: DataConfig, batch_size: int, rank: int, world: int, start_step: int
) -> Iterator[SampleBatch]:
    """Batches of the training stream, resumed after ``start_step`` steps without repeats."""
    workers = max(data.workers, 1)
    # scenes each sub-stream has used by then, plus what its shuffle buffer held
    used = start_step * batch_size // (data.pairs_per_scene * workers)
    start = used + data.shuffle_buffer // data.pairs_per_scene + 2 if start_step else 0
    stream = SyntheticStream(
        data.seed,
        data.pairs_per_scene,
        num_points=data.num_points,
        rank=rank,
        world_size=world,
        start=start,
        shuffle_buffer=data.shuffle_buffer,
        height=data.height,
        width=data.width,
        noise=data.noise(),
    )
    loader = torch.utils.data.DataLoader(
        stream,
        batch_size=batch_size,
        num_workers=data.workers,
        collate_fn=_float32,
        persistent_workers=data.workers > 0,
        prefetch_factor=4 if data.workers > 0 else None,
    )
    return iter(loader)


def make_dataset(data: DataConfig, split: str) -> PreparedPairs:
    """The training (``split="train"``) or held-out (``"test"``) pairs of a data config.

    Args:
        data: the config.
        split: ``"train"`` or ``"test"``.

    Returns:
        :class:`PreparedPairs`.

    Raises:
        ValueError: an unknown split.
    """
    if split not in ("train", "test"):
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    if data.kind == "stream" and split == "train":
        raise ValueError("kind = 'stream': the training pairs are a stream, not a dataset")
    if split == "test" and (data.test_root or data.kind == "matr"):
        root = data.test_root or data.root  # a folder of held-out pairs, for any kind
        base: Any = MatrDataset(root, data.test_split, image_scale=data.image_scale)
    elif data.kind == "matr":
        base = MatrDataset(data.root, data.train_split, image_scale=data.image_scale)
    elif split == "train":
        base = SyntheticPairs(
            data.scenes,
            data.pairs_per_scene,
            data.seed,
            height=data.height,
            width=data.width,
            noise=data.noise(),
        )
    else:
        base = SyntheticPairs(
            data.test_scenes,
            data.test_pairs_per_scene,
            data.test_seed,
            height=data.height,
            width=data.width,
            noise=data.noise(),
        )
    return PreparedPairs(base, data.num_points, seed=0 if split == "train" else 1)


def resolve_device(name: str) -> torch.device:
    """The device of a ``[train] device`` value: ``"auto"`` (CUDA when available), ``"cpu"``
    or ``"cuda"``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"[train] device: expected 'auto', 'cpu' or 'cuda', got {name!r}")
    return torch.device(name)


def save_checkpoint(
    path: str | Path,
    model: ReferenceModel,
    optimizer: torch.optim.Optimizer | None = None,
    step: int = 0,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint of plain values and tensors (loadable with ``weights_only=True``).

    Args:
        path: the file.
        model: the model (its config is stored with it).
        optimizer: optional optimiser state.
        step: the step reached.
        extra: other plain values (e.g. the train config).

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": model.config.to_dict(),
        "step": step,
        "extra": extra or {},
    }
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[ReferenceModel, dict[str, Any]]:
    """Load a checkpoint safely (``torch.load(weights_only=True)``).

    Args:
        path: the file.
        map_location: where to load the tensors.

    Returns:
        ``(model, state)``: the model with its weights (in eval mode) and the raw state
        (``step``, ``optimizer``, ``extra``).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: the file is not a readable checkpoint (truncated, corrupt, of
            another kind, or weights that do not match its ``model_config``).
    """
    state = read_checkpoint(path, map_location, keys=("model", "model_config"))
    try:
        config = ModelConfig.from_dict(dict(state["model_config"]))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint (model_config: {exc})") from exc
    model = ReferenceModel(config)
    load_weights(model, state["model"], path, "its model_config")
    return model.eval(), state


def shipped_data_config() -> DataConfig:
    """The ``[data]`` table of the shipped ``reference.toml``: the image size and cloud
    density the shipped checkpoint (:func:`load_pretrained`) runs at."""
    ref = resources.files("diffreg_ops.models").joinpath("configs/reference.toml")
    with resources.as_file(ref) as p:
        return load_config(p)[1]


def load_pretrained() -> ReferenceModel:
    """The checkpoint shipped with the package (trained on synthetic pairs; see docs).

    Returns:
        A :class:`~diffreg_ops.models.ReferenceModel` in eval mode.
    """
    ref = resources.files("diffreg_ops.models").joinpath("checkpoints/reference.pt")
    with resources.as_file(ref) as p:
        return load_checkpoint(p)[0]


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank() if world > 1 else 0
    return rank, world


def train(
    model_cfg: ModelConfig, data_cfg: DataConfig, train_cfg: TrainConfig, progress: bool = True
) -> Path:
    """Train the reference model; returns the path of the last checkpoint.

    Args:
        model_cfg: model config.
        data_cfg: data config.
        train_cfg: train config.
        progress: show a tqdm bar (rank 0 only).

    Returns:
        ``out_dir/last.pt``.

    Raises:
        ValueError: bad configs.
        CheckpointError: ``resume`` and ``out_dir/last.pt`` is not a readable checkpoint
            of this model (a :class:`ValueError`).
    """
    from tqdm import tqdm

    rank, world = _dist()
    if train_cfg.threads > 0:
        torch.set_num_threads(train_cfg.threads)
    device = resolve_device(train_cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    torch.manual_seed(train_cfg.seed)
    model = ReferenceModel(model_cfg).to(device)
    if train_cfg.optimizer == "adamw":
        opt: torch.optim.Optimizer = torch.optim.AdamW(
            model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay
        )
    elif train_cfg.optimizer == "sgd":
        opt = torch.optim.SGD(
            model.parameters(),
            lr=train_cfg.lr,
            momentum=0.9,
            weight_decay=train_cfg.weight_decay,
        )
    else:
        raise ValueError(
            f"[train] optimizer: expected 'adamw' or 'sgd', got {train_cfg.optimizer!r}"
        )

    def lr_at(s: int) -> float:
        frac = min(s, train_cfg.steps) / train_cfg.steps
        return train_cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))

    out = Path(train_cfg.out_dir)
    last = out / "last.pt"
    start = 0
    if train_cfg.resume and last.exists():
        state = read_checkpoint(last, device, keys=("model", "step"))
        load_weights(model, state["model"], last, "the config's [model] (resume = true)")
        if "optimizer" in state:
            opt.load_state_dict(state["optimizer"])
        start = int(state["step"])
    net: torch.nn.Module = model
    if world > 1:
        # without DCT the offset MLP takes no part in the loss
        net = torch.nn.parallel.DistributedDataParallel(
            model, find_unused_parameters=not model_cfg.use_dct
        )
    stream = (
        _stream_loader(data_cfg, train_cfg.batch_size, rank, world, start)
        if (data_cfg.kind == "stream")
        else None
    )
    data = make_dataset(data_cfg, "train") if stream is None else None
    gb = train_cfg.batch_size * world
    log = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        truncate_log(out / "log.jsonl", start)
        log = open(out / "log.jsonl", "a")
    bar = tqdm(
        total=train_cfg.steps, initial=start, desc="train", disable=not progress or rank != 0
    )
    model.train()
    for step in range(start, train_cfg.steps):
        t_data = time.perf_counter()
        if stream is not None:
            b = next(stream).to(device)
        else:
            assert data is not None
            n = len(data)
            epoch, pos = divmod(step * gb, n)
            perm = torch.randperm(
                n, generator=torch.Generator().manual_seed(train_cfg.seed + epoch)
            )
            order = torch.cat((perm, perm))  # wrap within the epoch
            glob = order[pos : pos + gb].tolist()
            mine = glob[rank * train_cfg.batch_size : (rank + 1) * train_cfg.batch_size]
            b = data.batch(mine).to(device)
        gen = torch.Generator().manual_seed(train_cfg.seed * 7919 + step * 101 + rank)
        t0 = time.perf_counter()
        # the sensor's depth is the input, the clean one the supervision
        res = net(b.image, b.points, b.K, b.depth, b.R, b.t, generator=gen, depth_gt=b.depth_gt)
        opt.zero_grad(set_to_none=True)
        res.loss.backward()
        if train_cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        opt.step()
        if rank == 0:
            vals = {k: float(v.detach()) for k, v in res._asdict().items()}
            bar.set_postfix(loss=f"{vals['loss']:.3f}", csd=f"{vals['csd']:.3g}")
            bar.update(1)
            if log is not None and ((step + 1) % train_cfg.log_every == 0 or step == start):
                vals.update(
                    step=step + 1,
                    lr=opt.param_groups[0]["lr"],
                    sec=time.perf_counter() - t0,
                    data_sec=t0 - t_data,
                )
                log.write(json.dumps(vals) + "\n")
                log.flush()
            if (step + 1) % train_cfg.ckpt_every == 0 or step + 1 == train_cfg.steps:
                save_checkpoint(last, model, opt, step + 1, {"train": asdict(train_cfg)})
    bar.close()
    if log is not None:
        log.close()
    if world > 1:
        torch.distributed.barrier()
    return last
