"""A small depth-conditioned diffusion prior trained on the synthetic scenes, for CSD offline.

The prior is a diffusers ``UNet2DConditionModel`` with a ``ControlNetModel``, built from a
:class:`PriorConfig`, trained by ``diffreg-ops train-prior`` (:mod:`.train_prior`) to predict
the noise added to an image given the depth control image of the scene, and saved as
``save_pretrained`` folders (safetensors). It works in **pixel space** at a low resolution:
the "latents" of an image are the image area-averaged to ``latent_size`` and mapped to
``[-1, 1]`` (:class:`PixelLatents`); the ControlNet's conditioning encoder keeps that
resolution (``control_scale_factor`` 1), so CSD's control image is
:func:`~diffreg_ops.depth_control_image` of the depth at ``latent_size``, exactly what the
prior was trained on. A fixed learnt embedding (``prompt_embeds``) stands in for CLIP's
text embedding; there is no classifier-free guidance (``guidance_scale`` 1).

:func:`load_trained_prior` loads the prior shipped in the wheel (or any folder written by
:func:`save_trained_prior`) through the real diffusers path, ``from_pretrained`` on a local
folder, without network access. diffusers is an optional dependency
(``pip install 'diffreg-ops[diffusers]'``), imported only here, when a prior is built.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .._checks import ShapeError, check_float, check_image_size, check_shape
from ..csd_prior import DiffusersControlNetPrior, _require
from ._checkpoint import CheckpointError
from .config import from_table

__all__ = [
    "PixelLatents",
    "PriorConfig",
    "build_prior_modules",
    "load_trained_prior",
    "save_trained_prior",
]

_INFO = "prior.json"
_EMBEDS = "prompt_embeds.safetensors"


@dataclass
class PriorConfig:
    """The ``[prior]`` table: the architecture and resolution of a learned prior.

    Attributes:
        image_size: ``(H, W)`` of the data's images (what :class:`PixelLatents` takes).
        latent_size: ``(h, w)`` the prior works at: the image size divided by one integer
            factor (:attr:`factor`).
        block_out_channels: channels of the UNet's levels (and the ControlNet's).
        layers_per_block: resnet layers per level.
        attention_levels: how many of the deepest levels use (self + cross) attention.
        attention_head_dim: channels per attention head.
        norm_num_groups: group-norm groups (divides every ``block_out_channels``).
        embed_dim: width of the stand-in text embedding (the cross-attention size).
        embed_tokens: tokens of the stand-in text embedding.
        conditioning_channels: channels of the ControlNet's conditioning encoder (one
            stage: it keeps the resolution).
        num_train_timesteps: length of the DDPM schedule.
        beta_start: first beta (Stable Diffusion's ``scaled_linear`` schedule).
        beta_end: last beta.
    """

    image_size: tuple[int, int] = (120, 160)
    latent_size: tuple[int, int] = (30, 40)
    block_out_channels: tuple[int, ...] = (32, 64, 64)
    layers_per_block: int = 1
    attention_levels: int = 1
    attention_head_dim: int = 8
    norm_num_groups: int = 8
    embed_dim: int = 32
    embed_tokens: int = 1
    conditioning_channels: int = 16
    num_train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012

    def __post_init__(self) -> None:
        self.image_size = check_image_size(self.image_size, "image_size")
        self.latent_size = check_image_size(self.latent_size, "latent_size")
        (H, W), (h, w) = self.image_size, self.latent_size
        if H % h or W % w or H // h != W // w:
            raise ValueError(
                f"latent_size: {self.latent_size} must divide image_size {self.image_size} "
                "by one factor along both axes"
            )
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if not self.block_out_channels or any(
            c % self.norm_num_groups for c in self.block_out_channels
        ):
            raise ValueError(
                "block_out_channels: expected channels divisible by norm_num_groups, got "
                f"{self.block_out_channels} and {self.norm_num_groups}"
            )
        if not 0 <= self.attention_levels <= len(self.block_out_channels):
            raise ValueError(
                f"attention_levels: expected 0..{len(self.block_out_channels)}, "
                f"got {self.attention_levels}"
            )
        if min(self.layers_per_block, self.embed_dim, self.embed_tokens) < 1:
            raise ValueError("layers_per_block, embed_dim, embed_tokens: expected >= 1")

    @property
    def factor(self) -> int:
        """Image pixels per latent pixel along each axis."""
        return self.image_size[0] // self.latent_size[0]

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PriorConfig:
        """A config from a mapping; unknown keys raise ValueError listing the valid ones."""
        config: PriorConfig = from_table(cls, values, "prior")
        return config

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values."""
        d = asdict(self)
        for k in ("image_size", "latent_size", "block_out_channels"):
            d[k] = list(d[k])
        return d


class PixelLatents(nn.Module):
    """The prior's "encoder": images area-averaged by ``factor``, mapped to ``[-1, 1]``.

    At the data's resolution (``PriorConfig.image_size``) the latents have the prior's
    ``latent_size``; other sizes (multiples of ``factor``) scale with the image.

    Args:
        factor: image pixels per latent pixel, along each axis.

    Raises:
        ValueError: ``factor < 1``.

    Example:
        >>> PixelLatents(4)(torch.rand(2, 3, 120, 160)).shape
        torch.Size([2, 3, 30, 40])
    """

    def __init__(self, factor: int) -> None:
        super().__init__()
        if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
            raise ValueError(f"factor: expected an int >= 1, got {factor!r}")
        self.factor = factor

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """:math:`(B, 3, H, W)` RGB in ``[0, 1]`` -> :math:`(B, 3, H / f, W / f)` in
        ``[-1, 1]`` (``H`` and ``W`` multiples of ``f``)."""
        check_shape(image, "image", (None, 3, None, None))
        check_float(image, "image")
        H, W = image.shape[-2:]
        if H % self.factor or W % self.factor:
            raise ShapeError(
                f"image: size {H}x{W} is not a multiple of the latent factor {self.factor}"
            )
        return 2.0 * torch.nn.functional.avg_pool2d(image, self.factor) - 1.0

    def extra_repr(self) -> str:
        return f"factor={self.factor}"


def build_prior_modules(config: PriorConfig) -> tuple[Any, Any, Any]:
    """Untrained diffusers modules of a prior: ``(unet, controlnet, scheduler)``.

    Args:
        config: the architecture.

    Returns:
        A ``UNet2DConditionModel`` (3 channels in and out, at ``latent_size``), a
        ``ControlNetModel`` made from it (``ControlNetModel.from_unet``) whose conditioning
        encoder keeps the resolution, and a ``DDPMScheduler`` (epsilon prediction).

    Raises:
        ImportError: if diffusers is not installed.
    """
    diffusers = _require("diffusers", "build_prior_modules")
    n = len(config.block_out_channels)
    plain = n - config.attention_levels
    down = ("DownBlock2D",) * plain + ("CrossAttnDownBlock2D",) * config.attention_levels
    up = ("CrossAttnUpBlock2D",) * config.attention_levels + ("UpBlock2D",) * plain
    unet = diffusers.UNet2DConditionModel(
        sample_size=config.latent_size,
        in_channels=3,
        out_channels=3,
        block_out_channels=config.block_out_channels,
        layers_per_block=config.layers_per_block,
        down_block_types=down,
        up_block_types=up,
        cross_attention_dim=config.embed_dim,
        attention_head_dim=config.attention_head_dim,
        norm_num_groups=config.norm_num_groups,
    )
    controlnet = diffusers.ControlNetModel.from_unet(
        unet, conditioning_embedding_out_channels=(config.conditioning_channels,)
    )
    scheduler = diffusers.DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule="scaled_linear",
        prediction_type="epsilon",
    )
    return unet, controlnet, scheduler


def save_trained_prior(
    folder: str | Path,
    config: PriorConfig,
    unet: Any,
    controlnet: Any,
    scheduler: Any,
    prompt_embeds: torch.Tensor,
    info: dict[str, Any] | None = None,
) -> Path:
    """Write a prior as ``save_pretrained`` folders (``unet/``, ``controlnet/``,
    ``scheduler/``), its stand-in text embedding (safetensors) and ``prior.json``.

    Args:
        folder: where to write.
        config: its architecture (stored in ``prior.json``).
        unet: the trained UNet.
        controlnet: the trained ControlNet.
        scheduler: its scheduler.
        prompt_embeds: :math:`(1, L, D)` the stand-in text embedding.
        info: other plain values for ``prior.json`` (e.g. the training step).

    Returns:
        The folder.
    """
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    unet.save_pretrained(folder / "unet")
    controlnet.save_pretrained(folder / "controlnet")
    scheduler.save_pretrained(folder / "scheduler")
    save_file({"prompt_embeds": prompt_embeds.detach().cpu().contiguous()}, folder / _EMBEDS)
    meta = {"config": config.to_dict(), **(info or {})}
    (folder / _INFO).write_text(json.dumps(meta, indent=2) + "\n")
    return folder


def _shipped_folder() -> Path:
    return Path(str(resources.files("diffreg_ops.models").joinpath("checkpoints/prior")))


# what save_trained_prior writes, relative to the folder
_WEIGHTS = (
    "unet/diffusion_pytorch_model.safetensors",
    "controlnet/diffusion_pytorch_model.safetensors",
)
_FILES = (
    _INFO,
    "unet/config.json",
    "controlnet/config.json",
    "scheduler/scheduler_config.json",
    _EMBEDS,
    *_WEIGHTS,
)


def _check_prior_files(root: Path) -> None:
    """Every file of a prior folder exists, and every safetensors file is whole.

    diffusers' own errors name the subfolder at best; these name the file. Opening a
    safetensors file reads only its header, which records the size the tensors need, so
    a truncated file is found without loading it.
    """
    from safetensors import safe_open

    if not (root / _INFO).is_file():
        raise FileNotFoundError(f"folder: no trained prior in {root} (missing {_INFO})")
    for rel in _FILES:
        if not (root / rel).is_file():
            raise FileNotFoundError(f"folder: the prior in {root} is incomplete (missing {rel})")
    for rel in (*_WEIGHTS, _EMBEDS):
        with _unreadable(root / rel), safe_open(str(root / rel), "pt"):
            pass


@contextlib.contextmanager
def _unreadable(path: Path) -> Iterator[None]:
    """Turn the readers' errors (OSError, safetensors' own) into a :class:`CheckpointError`."""
    from safetensors import SafetensorError

    try:
        yield
    except FileNotFoundError:
        raise
    except (OSError, ValueError, RuntimeError, SafetensorError) as exc:
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated or corrupt: {lines[0][:120]})"
        ) from exc


def load_trained_prior(
    folder: str | Path | None = None,
    device: torch.device | str | None = None,
) -> tuple[DiffusersControlNetPrior, PixelLatents, torch.Tensor]:
    """The learned depth-conditioned prior, from local ``save_pretrained`` folders.

    Loads the UNet, the ControlNet and the scheduler with diffusers' ``from_pretrained``
    (``local_files_only=True``: nothing is downloaded) into a
    :class:`~diffreg_ops.DiffusersControlNetPrior` (eval mode, no gradients, guidance 1).

    Args:
        folder: a folder written by :func:`save_trained_prior`; ``None``: the prior
            shipped in the package (trained by ``diffreg-ops train-prior`` on synthetic
            scenes, see ``docs/csd.rst``).
        device: where to put it (default CPU).

    Returns:
        ``(prior, to_latents, alphas_cumprod)``: the prior; ``to_latents``
        (:class:`PixelLatents`) maps a :math:`(B, 3, H, W)` image in ``[0, 1]`` at the
        data's resolution to the prior's :math:`(B, 3, h, w)` latents; the :math:`(T,)`
        float32 schedule, for :class:`~diffreg_ops.ControlSideScoreDistillation`.

    Raises:
        ImportError: if diffusers is not installed.
        FileNotFoundError: if ``folder`` holds no prior, or one of its files is missing.
        CheckpointError: one of its files is truncated or corrupt (the message names it).

    Example:
        >>> prior, to_latents, alphas = load_trained_prior()  # doctest: +SKIP
        >>> z = to_latents(torch.rand(1, 3, 120, 160))  # doctest: +SKIP
    """
    diffusers = _require("diffusers", "load_trained_prior")
    from safetensors.torch import load_file

    root = _shipped_folder() if folder is None else Path(folder)
    _check_prior_files(root)
    try:
        config = PriorConfig.from_dict(json.loads((root / _INFO).read_text())["config"])
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{root / _INFO}: not a readable prior description ({exc})") from exc
    # low_cpu_mem_usage=False: the models are small; without it diffusers asks for accelerate.
    # use_safetensors=True: never fall back to a pickled diffusion_pytorch_model.bin
    opts: dict[str, Any] = {
        "local_files_only": True,
        "low_cpu_mem_usage": False,
        "use_safetensors": True,
    }
    with _unreadable(root / "unet"):
        unet = diffusers.UNet2DConditionModel.from_pretrained(root / "unet", **opts)
    with _unreadable(root / "controlnet"):
        controlnet = diffusers.ControlNetModel.from_pretrained(root / "controlnet", **opts)
    with _unreadable(root / "scheduler"):
        scheduler = diffusers.DDPMScheduler.from_pretrained(
            root / "scheduler", local_files_only=True
        )
    with _unreadable(root / _EMBEDS):
        embeds = load_file(root / _EMBEDS)["prompt_embeds"]
    prior = DiffusersControlNetPrior(
        unet.eval().requires_grad_(False),
        controlnet.eval().requires_grad_(False),
        scheduler,
        prompt_embeds=embeds,
        guidance_scale=1.0,
    )
    dev = torch.device(device or "cpu")
    prior.to(dev)
    return prior, PixelLatents(config.factor), prior.alphas_cumprod.to(dev)
