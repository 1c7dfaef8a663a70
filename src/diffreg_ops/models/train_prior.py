"""Training of the learned CSD prior: ``diffreg-ops train-prior CONFIG``.

A config is a TOML file with three tables: ``[prior]``
(:class:`~diffreg_ops.models.PriorConfig`, the architecture), ``[data]``
(:class:`~diffreg_ops.models.DataConfig`; ``kind = "stream"``: freshly generated scenes,
never the evaluation seeds) and ``[train]`` (:class:`PriorTrainConfig`); see
``src/diffreg_ops/models/configs/prior.toml``.

Each training example is one synthetic pair: the image's latents
(:class:`~diffreg_ops.models.PixelLatents`) and the control image of the depth that CSD
gives the prior, :func:`~diffreg_ops.depth_control_image` of
:func:`~diffreg_ops.render_depth` of the pair's cloud under the true pose. The loss is the
DDPM noise-prediction error :math:`\\|\\hat\\epsilon(z_t, t, c) - \\epsilon\\|^2`,
:math:`t` uniform over the schedule, optionally min-SNR weighted. Rendering a scene costs
more than a training step uses, so the examples pass through a replay buffer: every step
``fresh`` new pairs replace random slots of a buffer of ``buffer_size`` and the batch is
drawn from the buffer (each draw gets new noise, a new timestep and a random mirror flip).
The exported prior is the exponential moving average of the weights.

Resume: ``out_dir/last.pt`` holds the weights, their average, the optimiser and the step;
the buffer is refilled from the stream (after the scenes already used) on resume.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..csd import depth_control_image
from ..csd_prior import controlnet_unet
from ..render import render_depth
from ._checkpoint import load_weights, read_checkpoint, truncate_log
from .config import from_table, read_tables
from .learned_prior import PixelLatents, PriorConfig, build_prior_modules, save_trained_prior
from .train import DataConfig, _stream_loader, resolve_device

__all__ = ["PriorTrainConfig", "load_prior_config", "prior_examples", "train_prior"]


@dataclass
class PriorTrainConfig:
    """The ``[train]`` table of a prior config.

    Attributes:
        out_dir: folder of ``last.pt``, ``log.jsonl`` and the exported prior (``prior/``).
        steps: optimiser steps.
        batch_size: examples per step (drawn from the replay buffer).
        fresh: new pairs entering the buffer per step.
        buffer_size: examples the replay buffer holds.
        lr: AdamW learning rate (linear warm-up, then cosine decay to 5 %).
        warmup: warm-up steps.
        weight_decay: AdamW weight decay.
        grad_clip: gradient-norm clip (0: none).
        ema_decay: decay of the weights' moving average (the exported weights).
        min_snr_gamma: the min-SNR loss weighting (Hang et al. 2023): each example's
            noise error is weighted by :math:`\\min(\\mathrm{SNR}_t, \\gamma) /
            \\mathrm{SNR}_t`, :math:`\\mathrm{SNR}_t = \\bar\\alpha_t / (1 - \\bar\\alpha_t)`,
            so that the nearly clean timesteps (fine texture, which the depth cannot
            predict) do not dominate the ones where the image's layout is decided (where
            the depth control helps); 0: the plain noise error.
        seed: seed of initialisation and of every random draw.
        log_every: steps between log lines.
        ckpt_every: steps between checkpoints and exports (and at the end).
        resume: continue from ``out_dir/last.pt`` when it exists; ``log.jsonl`` is cut
            back to its step (a run that starts at step 0 starts a new log).
        device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
        threads: torch CPU threads (0: torch's default).
    """

    out_dir: str = "runs/prior"
    steps: int = 100
    batch_size: int = 16
    fresh: int = 4
    buffer_size: int = 256
    lr: float = 5e-4
    warmup: int = 200
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    min_snr_gamma: float = 0.0
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 100
    resume: bool = True
    device: str = "auto"
    threads: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "fresh", "buffer_size", "ckpt_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"[train] {name}: expected >= 1, got {getattr(self, name)}")
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"[train] buffer_size: expected >= batch_size ({self.batch_size}), "
                f"got {self.buffer_size}"
            )
        if not self.min_snr_gamma >= 0.0:
            raise ValueError(f"[train] min_snr_gamma: expected >= 0, got {self.min_snr_gamma}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"[train] ema_decay: expected in [0, 1), got {self.ema_decay}")


def load_prior_config(path: str | Path) -> tuple[PriorConfig, DataConfig, PriorTrainConfig]:
    """Read a prior config (tables ``[prior]``, ``[data]``, ``[train]``).

    Args:
        path: the TOML file.

    Returns:
        ``(prior, data, train)`` configs.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unknown tables or keys, bad values, or a data kind other than
            ``"stream"``, or a data size other than the prior's ``image_size``.
    """
    raw = read_tables(path, ("prior", "data", "train"))
    prior = PriorConfig.from_dict(raw["prior"])
    data = from_table(DataConfig, {"kind": "stream", **raw["data"]}, "data")
    if data.kind != "stream":
        raise ValueError(f"[data] kind: the prior trains on the stream, got {data.kind!r}")
    if (data.height, data.width) != prior.image_size:
        raise ValueError(
            f"[data] height, width: {(data.height, data.width)} differ from [prior] "
            f"image_size {prior.image_size}"
        )
    return prior, data, from_table(PriorTrainConfig, raw["train"], "train")


def prior_examples(
    image: torch.Tensor,
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    config: PriorConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Training examples of the prior: the image latents and the true-pose control image.

    Args:
        image: :math:`(B, 3, H, W)` RGB in ``[0, 1]`` at ``config.image_size``.
        points: :math:`(B, N, 3)` the clouds.
        R: :math:`(B, 3, 3)` the true cloud-to-camera rotations.
        t: :math:`(B, 3)` the true translations.
        K: :math:`(B, 3, 3)` intrinsics.
        config: the prior's config.

    Returns:
        ``(latents, control)``: :math:`(B, 3, h, w)` each, at ``config.latent_size``.
    """
    with torch.no_grad():
        depth = render_depth(points, R, t, K, tuple(image.shape[-2:]))
        control = depth_control_image(depth, size=config.latent_size)
        latents = PixelLatents(config.factor)(image)
    return latents, control


def _lr_at(cfg: PriorTrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = min(step - cfg.warmup, cfg.steps) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


class _Buffer:
    """The replay buffer of (latents, control) examples."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.items: torch.Tensor | None = None  # (n, 6, h, w)

    def __len__(self) -> int:
        return 0 if self.items is None else self.items.shape[0]

    def add(self, examples: torch.Tensor, generator: torch.Generator) -> None:
        if self.items is None:
            self.items = examples[: self.size].clone()
            examples = examples[self.size :]
        room = self.size - self.items.shape[0]
        if room > 0:
            self.items = torch.cat((self.items, examples[:room]))
            examples = examples[room:]
        if examples.shape[0]:
            slots = torch.randperm(self.size, generator=generator)[: examples.shape[0]]
            self.items[slots] = examples

    def draw(self, n: int, generator: torch.Generator) -> torch.Tensor:
        assert self.items is not None
        idx = torch.randint(0, self.items.shape[0], (n,), generator=generator)
        return self.items[idx]


def train_prior(
    prior_cfg: PriorConfig,
    data_cfg: DataConfig,
    train_cfg: PriorTrainConfig,
    progress: bool = True,
) -> Path:
    """Train a prior; returns the folder of the exported prior (``out_dir/prior``).

    Args:
        prior_cfg: the architecture.
        data_cfg: the stream (``kind = "stream"``).
        train_cfg: the optimisation.
        progress: show a tqdm bar.

    Returns:
        ``out_dir/prior``, loadable with :func:`~diffreg_ops.models.load_trained_prior`.

    Raises:
        ImportError: if diffusers is not installed.
        ValueError: bad configs.
        CheckpointError: ``resume`` and ``out_dir/last.pt`` is not a readable checkpoint
            of this prior (a :class:`ValueError`).
    """
    from tqdm import tqdm

    if data_cfg.kind != "stream":
        raise ValueError(f"[data] kind: the prior trains on the stream, got {data_cfg.kind!r}")
    if train_cfg.threads > 0:
        torch.set_num_threads(train_cfg.threads)
    device = resolve_device(train_cfg.device)
    torch.manual_seed(train_cfg.seed)
    unet, controlnet, scheduler = build_prior_modules(prior_cfg)
    embeds = torch.nn.Parameter(torch.randn(1, prior_cfg.embed_tokens, prior_cfg.embed_dim))
    modules = torch.nn.ModuleDict({"unet": unet, "controlnet": controlnet}).to(device)
    embeds.data = embeds.data.to(device)
    params = [*modules.parameters(), embeds]
    ema = [p.detach().clone() for p in params]
    opt = torch.optim.AdamW(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    alphas = scheduler.alphas_cumprod.to(device, torch.float32)
    T = alphas.shape[0]

    out = Path(train_cfg.out_dir)
    last = out / "last.pt"
    start = 0
    if train_cfg.resume and last.exists():
        keys = ("modules", "prompt_embeds", "ema", "optimizer", "step")
        state = read_checkpoint(last, device, keys=keys)
        load_weights(modules, state["modules"], last, "the config's [prior] (resume = true)")
        embeds.data.copy_(state["prompt_embeds"])
        for e, v in zip(ema, state["ema"], strict=True):
            e.copy_(v)
        opt.load_state_dict(state["optimizer"])
        start = int(state["step"])
    out.mkdir(parents=True, exist_ok=True)
    # pairs the buffer has taken before `start`: skip their scenes on resume
    taken = (start * train_cfg.fresh + train_cfg.buffer_size) // train_cfg.fresh if start else 0
    stream = _stream_loader(data_cfg, train_cfg.fresh, 0, 1, taken)
    buffer = _Buffer(train_cfg.buffer_size)
    fill = torch.Generator().manual_seed(train_cfg.seed * 7919 + start)

    def pull() -> None:
        b = next(stream)
        lat, ctl = prior_examples(b.image, b.points, b.R, b.t, b.K, prior_cfg)
        buffer.add(torch.cat((lat, ctl), 1), fill)

    while len(buffer) < train_cfg.buffer_size:
        pull()

    def export(step: int) -> Path:
        u, c = copy.deepcopy(unet).cpu(), copy.deepcopy(controlnet).cpu()
        averaged = [*u.parameters(), *c.parameters()]
        for p, e in zip(averaged, ema[:-1], strict=True):
            p.data.copy_(e)
        return save_trained_prior(
            out / "prior",
            prior_cfg,
            u,
            c,
            scheduler,
            ema[-1].cpu(),
            {"step": step, "train": asdict(train_cfg), "data": asdict(data_cfg)},
        )

    truncate_log(out / "log.jsonl", start)  # steps logged after last.pt would repeat
    log = open(out / "log.jsonl", "a")
    bar = tqdm(total=train_cfg.steps, initial=start, desc="train-prior", disable=not progress)
    modules.train()
    folder = out / "prior"
    for step in range(start, train_cfg.steps):
        t_data = time.perf_counter()
        pull()
        g = torch.Generator().manual_seed(train_cfg.seed * 104729 + step)
        x = buffer.draw(train_cfg.batch_size, g).to(device)
        flip = torch.rand(x.shape[0], generator=g) < 0.5
        x = torch.where(flip.to(device)[:, None, None, None], x.flip(-1), x)
        z, control = x[:, :3], x[:, 3:]
        tt = torch.randint(0, T, (x.shape[0],), generator=g).to(device)
        eps = torch.randn(z.shape, generator=g).to(device)
        ab = alphas[tt].view(-1, 1, 1, 1)
        z_t = ab.sqrt() * z + (1 - ab).sqrt() * eps
        t0 = time.perf_counter()
        emb = embeds.expand(x.shape[0], -1, -1)
        err = (
            (controlnet_unet(unet, controlnet, z_t, tt, emb, control) - eps)
            .square()
            .mean((1, 2, 3))
        )
        if train_cfg.min_snr_gamma > 0:
            snr = ab.flatten() / (1 - ab.flatten())
            err = err * snr.clamp(max=train_cfg.min_snr_gamma) / snr
        loss = err.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if train_cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, train_cfg.grad_clip)
        for group in opt.param_groups:
            group["lr"] = _lr_at(train_cfg, step)
        opt.step()
        decay = min(train_cfg.ema_decay, (1 + step) / (10 + step))
        with torch.no_grad():
            for e, p in zip(ema, params, strict=True):
                e.lerp_(p.detach(), 1 - decay)
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        bar.update(1)
        if (step + 1) % train_cfg.log_every == 0 or step == start:
            vals = {
                "step": step + 1,
                "loss": float(loss.detach()),
                "lr": opt.param_groups[0]["lr"],
                "sec": time.perf_counter() - t0,
                "data_sec": t0 - t_data,
            }
            log.write(json.dumps(vals) + "\n")
            log.flush()
        if (step + 1) % train_cfg.ckpt_every == 0 or step + 1 == train_cfg.steps:
            tmp = last.with_suffix(".pt.tmp")
            torch.save(
                {
                    "modules": {k: v.detach().cpu() for k, v in modules.state_dict().items()},
                    "prompt_embeds": embeds.detach().cpu(),
                    "ema": [e.cpu() for e in ema],
                    "optimizer": opt.state_dict(),
                    "step": step + 1,
                    "config": prior_cfg.to_dict(),
                },
                tmp,
            )
            tmp.replace(last)
            folder = export(step + 1)
    bar.close()
    log.close()
    if start >= train_cfg.steps and not (folder / "prior.json").exists():
        folder = export(start)
    return folder
