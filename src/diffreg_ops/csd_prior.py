"""A depth-conditioned diffusion prior for CSD built from diffusers components.

:class:`DiffusersControlNetPrior` is a noise predictor
``prior(noisy_latents, timesteps, control) -> eps_hat`` for
:class:`diffreg_ops.ControlSideScoreDistillation`, made of a diffusers
``UNet2DConditionModel``, a ``ControlNetModel`` and a scheduler (for the noise schedule and
the prediction type). It does what the ControlNet pipelines of diffusers do at one
denoising step, and what the released Diff2I2P code does not: the ControlNet sees the
**noisy** latents ``z_t`` and the same text embedding as the UNet branch it feeds, and
classifier-free guidance is the standard ``eps_u + s (eps_c - eps_u)``.

diffusers is an optional dependency (``pip install 'diffreg-ops[diffusers]'``): it is
imported only when a prior is built or loaded, so ``import diffreg_ops`` never needs it.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from typing import Any

import torch

from ._checks import ShapeError, check_float, check_shape

__all__ = ["DiffusersControlNetPrior"]

_PREDICTION_TYPES = ("epsilon", "v_prediction")


def _require(module: str, what: str) -> Any:
    """Import an optional dependency, or raise an ImportError that says how to get it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{what} needs the optional dependency {module!r}, which is not installed: "
            f"pip install 'diffreg-ops[diffusers]' (or pip install {module})"
        ) from err


def _encode_prompts(tokenizer: Any, text_encoder: Any, prompts: list[str]) -> torch.Tensor:
    """CLIP text embeddings as Stable Diffusion's pipelines compute them (padded to the
    tokenizer's max length, last hidden state), :math:`(P, L, D)`."""
    tokens = tokenizer(
        prompts,
        padding="max_length",
        max_length=tokenizer.model_max_length,
        truncation=True,
        return_tensors="pt",
    )
    device = next(iter(text_encoder.parameters())).device
    with torch.no_grad():
        out = text_encoder(tokens.input_ids.to(device))
    emb: torch.Tensor = out[0]
    return emb.detach()


def _as_prompt_list(prompt: str | Sequence[str], name: str) -> list[str]:
    if isinstance(prompt, str):
        return [prompt]
    prompts = list(prompt)
    if not prompts or not all(isinstance(p, str) for p in prompts):
        raise ValueError(f"{name}: expected a string or a non-empty sequence of strings")
    return prompts


def controlnet_unet(
    unet: Any,
    controlnet: Any,
    x: torch.Tensor,
    t: torch.Tensor,
    emb: torch.Tensor,
    control: torch.Tensor,
    conditioning_scale: float = 1.0,
    guess_mode: bool = False,
) -> torch.Tensor:
    """One ControlNet + UNet noise prediction: the ControlNet's residuals on ``x`` are
    added to the UNet's skip connections (what the prior runs and what train-prior trains)."""
    down, mid = controlnet(
        x,
        t,
        encoder_hidden_states=emb,
        controlnet_cond=control,
        conditioning_scale=conditioning_scale,
        guess_mode=guess_mode,
        return_dict=False,
    )
    out: torch.Tensor = unet(
        x,
        t,
        encoder_hidden_states=emb,
        down_block_additional_residuals=down,
        mid_block_additional_residual=mid,
        return_dict=False,
    )[0]
    return out


class DiffusersControlNetPrior(torch.nn.Module):
    """Noise predictor from a diffusers UNet and depth ControlNet, with classifier-free guidance.

    ``forward(z_t, t, control)`` runs the ControlNet on the noisy latents with the control
    image, adds its residuals to the UNet's skip connections, and combines the
    unconditional and conditional predictions as :math:`\\epsilon_u + s(\\epsilon_c -
    \\epsilon_u)` (``s = guidance_scale``; both branches in one batch of :math:`2B`, as the
    diffusers pipelines do; ``s == 1`` runs the conditional branch only). The ControlNet
    residuals are multiplied by ``conditioning_scale``; in ``guess_mode`` the ControlNet
    runs on the conditional branch only (the unconditional one gets no control) and its
    residuals are scaled from 0.1 (shallow) to 1 (deep), as in diffusers. A
    ``v_prediction`` model's output is converted to :math:`\\epsilon`. Models run in their
    own dtype; the result has the input's dtype.

    Text conditioning is given either as embeddings (``prompt_embeds``,
    ``negative_prompt_embeds``: :math:`(1, L, D)` or :math:`(B, L, D)`; the negative one is
    needed when ``guidance_scale != 1``: in Stable Diffusion it is the embedding of the
    empty prompt ``""``), or as a ``tokenizer`` and ``text_encoder`` (transformers CLIP)
    with ``prompt`` and ``negative_prompt`` strings, encoded once here (the text encoder is
    not kept). Call ``.eval()`` and ``.requires_grad_(False)`` on models you build
    yourself (:meth:`from_pretrained` does); CSD runs the prior under ``torch.no_grad``.

    Args:
        unet: a diffusers ``UNet2DConditionModel``.
        controlnet: a diffusers ``ControlNetModel`` with the same cross-attention size.
        scheduler: a diffusers scheduler with ``alphas_cumprod`` (e.g. ``DDPMScheduler``) and
            ``config.prediction_type`` ``"epsilon"`` or ``"v_prediction"``.
        prompt_embeds: :math:`(1 \\text{ or } B, L, D)` conditional text embeddings.
        negative_prompt_embeds: :math:`(1 \\text{ or } B, L, D)` unconditional embeddings.
        tokenizer: a tokenizer (``tokenizer(prompts, ...).input_ids``), with
            ``text_encoder``, instead of embeddings.
        text_encoder: a text encoder whose output ``[0]`` is :math:`(P, L, D)`.
        prompt: the prompt(s) for ``tokenizer`` + ``text_encoder``.
        negative_prompt: the negative prompt(s) (default ``""``).
        guidance_scale: classifier-free guidance scale ``s`` (the paper's release: 4).
        conditioning_scale: multiplier of the ControlNet residuals (default 1).
        guess_mode: ControlNet on the conditional branch only, depth-scaled residuals.

    Raises:
        ImportError: if diffusers is not installed.
        ShapeError: if the embeddings are not :math:`(P, L, D)`.
        ValueError: missing or conflicting text conditioning, a non-float embedding,
            an unsupported prediction type, or invalid scales.

    Example:
        >>> from diffusers import ControlNetModel, DDPMScheduler, UNet2DConditionModel
        >>> unet = UNet2DConditionModel(
        ...     sample_size=8, block_out_channels=(4, 8), layers_per_block=1,
        ...     down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        ...     up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        ...     cross_attention_dim=32, norm_num_groups=2, attention_head_dim=2)
        >>> controlnet = ControlNetModel.from_unet(unet, conditioning_embedding_out_channels=(4, 8))
        >>> scheduler = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085,
        ...                           beta_end=0.012)
        >>> prior = DiffusersControlNetPrior(
        ...     unet, controlnet, scheduler, prompt_embeds=torch.randn(1, 7, 32),
        ...     negative_prompt_embeds=torch.zeros(1, 7, 32))
        >>> z_t, t = torch.randn(2, 4, 8, 8), torch.tensor([20, 500])
        >>> size = 8 * prior.control_scale_factor
        >>> control = torch.rand(2, 3, size, size)
        >>> prior(z_t, t, control).shape
        torch.Size([2, 4, 8, 8])
    """

    prompt_embeds: torch.Tensor
    negative_prompt_embeds: torch.Tensor | None

    def __init__(
        self,
        unet: torch.nn.Module,
        controlnet: torch.nn.Module,
        scheduler: Any,
        *,
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        tokenizer: Any = None,
        text_encoder: Any = None,
        prompt: str | Sequence[str] | None = None,
        negative_prompt: str | Sequence[str] = "",
        guidance_scale: float = 4.0,
        conditioning_scale: float = 1.0,
        guess_mode: bool = False,
    ) -> None:
        _require("diffusers", "DiffusersControlNetPrior")
        super().__init__()
        guidance_scale = float(guidance_scale)
        conditioning_scale = float(conditioning_scale)
        if not guidance_scale >= 0.0 or guidance_scale == float("inf"):
            raise ValueError(f"guidance_scale: expected a finite value >= 0, got {guidance_scale}")
        if not conditioning_scale >= 0.0 or conditioning_scale == float("inf"):
            raise ValueError(
                f"conditioning_scale: expected a finite value >= 0, got {conditioning_scale}"
            )
        use_cfg = guidance_scale != 1.0

        by_text = tokenizer is not None or text_encoder is not None or prompt is not None
        if by_text:
            if prompt_embeds is not None or negative_prompt_embeds is not None:
                raise ValueError(
                    "prompt_embeds: give either embeddings or tokenizer + text_encoder + "
                    "prompt, not both"
                )
            if tokenizer is None or text_encoder is None or prompt is None:
                raise ValueError(
                    "tokenizer, text_encoder, prompt: all three are needed to encode a prompt"
                )
            prompt_embeds = _encode_prompts(
                tokenizer, text_encoder, _as_prompt_list(prompt, "prompt")
            )
            if use_cfg:
                negative_prompt_embeds = _encode_prompts(
                    tokenizer, text_encoder, _as_prompt_list(negative_prompt, "negative_prompt")
                )
        if prompt_embeds is None:
            raise ValueError(
                "prompt_embeds: text conditioning is required (prompt_embeds, or tokenizer + "
                "text_encoder + prompt)"
            )
        dims = check_shape(prompt_embeds, "prompt_embeds", ("P", "L", "D"))
        check_float(prompt_embeds, "prompt_embeds")
        if use_cfg:
            if negative_prompt_embeds is None:
                raise ValueError(
                    "negative_prompt_embeds: required when guidance_scale != 1 (for Stable "
                    "Diffusion, the embedding of the empty prompt '')"
                )
            check_shape(negative_prompt_embeds, "negative_prompt_embeds", (None, "L", "D"), dims)
            check_float(negative_prompt_embeds, "negative_prompt_embeds")
        else:
            negative_prompt_embeds = None

        prediction_type = getattr(scheduler.config, "prediction_type", "epsilon")
        if prediction_type not in _PREDICTION_TYPES:
            raise ValueError(
                f"scheduler: prediction_type must be one of {_PREDICTION_TYPES}, "
                f"got {prediction_type!r}"
            )
        alphas_cumprod = getattr(scheduler, "alphas_cumprod", None)
        if not isinstance(alphas_cumprod, torch.Tensor):
            raise ValueError("scheduler: expected an alphas_cumprod tensor (e.g. DDPMScheduler)")

        self.unet = unet
        self.controlnet = controlnet
        self.prediction_type: str = prediction_type
        self.guidance_scale = guidance_scale
        self.conditioning_scale = conditioning_scale
        self.guess_mode = bool(guess_mode)
        # float32 copies; not buffers, so .to(torch.float16) on the prior leaves them exact
        self._alphas_cumprod = alphas_cumprod.detach().to(torch.float32).clone()
        self.register_buffer("prompt_embeds", prompt_embeds.detach().clone(), persistent=False)
        self.register_buffer(
            "negative_prompt_embeds",
            None if negative_prompt_embeds is None else negative_prompt_embeds.detach().clone(),
            persistent=False,
        )

    @property
    def alphas_cumprod(self) -> torch.Tensor:
        """:math:`(T,)` float32 :math:`\\bar\\alpha_t` of the scheduler, for CSD."""
        return self._alphas_cumprod

    @property
    def control_scale_factor(self) -> int:
        """Control-image pixels per latent pixel (8 for Stable Diffusion's ControlNets):
        the ControlNet's conditioning encoder halves the resolution at each but the first
        of its ``conditioning_embedding_out_channels``."""
        config: Any = self.controlnet.config
        return int(2 ** (len(config.conditioning_embedding_out_channels) - 1))

    def _embeddings(self, batch: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        def expand(e: torch.Tensor, name: str) -> torch.Tensor:
            if e.shape[0] not in (1, batch):
                raise ShapeError(
                    f"{name}: has {e.shape[0]} prompts, expected 1 or the batch size {batch}"
                )
            return e.to(dtype).expand(batch, -1, -1)

        cond = expand(self.prompt_embeds, "prompt_embeds")
        if self.negative_prompt_embeds is None:
            return cond, cond
        return expand(self.negative_prompt_embeds, "negative_prompt_embeds"), cond

    def forward(
        self, noisy_latents: torch.Tensor, timesteps: torch.Tensor, control: torch.Tensor
    ) -> torch.Tensor:
        """Guided noise prediction.

        Args:
            noisy_latents: :math:`(B, C, h, w)` noisy latents :math:`z_t`.
            timesteps: :math:`(B,)` int64 timesteps.
            control: :math:`(B, 3, s h, s w)` control image in :math:`[0, 1]`
                (``s = control_scale_factor``).

        Returns:
            :math:`(B, C, h, w)` :math:`\\hat\\epsilon`, in ``noisy_latents``' dtype.

        Raises:
            ShapeError: if the shapes do not agree.
        """
        dims = check_shape(noisy_latents, "noisy_latents", ("B", "C", "h", "w"))
        check_shape(timesteps, "timesteps", ("B",), dims)
        check_shape(control, "control", ("B", 3, None, None), dims)
        B = noisy_latents.shape[0]
        model_dtype = next(iter(self.unet.parameters())).dtype
        x = noisy_latents.to(model_dtype)
        c = control.to(model_dtype)
        uncond, cond = self._embeddings(B, model_dtype)
        s = self.guidance_scale
        if self.negative_prompt_embeds is None:
            eps = self._predict(x, timesteps, cond, c, self.guess_mode)
        elif self.guess_mode:
            down, mid = self.controlnet(
                x,
                timesteps,
                encoder_hidden_states=cond,
                controlnet_cond=c,
                conditioning_scale=self.conditioning_scale,
                guess_mode=True,
                return_dict=False,
            )
            down = [torch.cat([torch.zeros_like(d), d]) for d in down]
            mid = torch.cat([torch.zeros_like(mid), mid])
            out = self.unet(
                torch.cat([x, x]),
                torch.cat([timesteps, timesteps]),
                encoder_hidden_states=torch.cat([uncond, cond]),
                down_block_additional_residuals=down,
                mid_block_additional_residual=mid,
                return_dict=False,
            )[0]
            eps_u, eps_c = out.chunk(2)
            eps = eps_u + s * (eps_c - eps_u)
        else:
            out = self._predict(
                torch.cat([x, x]),
                torch.cat([timesteps, timesteps]),
                torch.cat([uncond, cond]),
                torch.cat([c, c]),
                False,
            )
            eps_u, eps_c = out.chunk(2)
            eps = eps_u + s * (eps_c - eps_u)
        if self.prediction_type == "v_prediction":
            # v = sqrt(ab) eps - sqrt(1 - ab) z_0 and z_t = sqrt(ab) z_0 + sqrt(1 - ab) eps
            # give eps = sqrt(ab) v + sqrt(1 - ab) z_t.
            ab = self._alphas_cumprod.to(noisy_latents.device)[timesteps].to(eps.dtype)
            ab = ab.view(B, 1, 1, 1)
            eps = ab.sqrt() * eps + (1.0 - ab).sqrt() * x
        return eps.to(noisy_latents.dtype)

    def _predict(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        emb: torch.Tensor,
        control: torch.Tensor,
        guess_mode: bool,
    ) -> torch.Tensor:
        return controlnet_unet(
            self.unet, self.controlnet, x, t, emb, control, self.conditioning_scale, guess_mode
        )

    @staticmethod
    def encode_image(vae: Any, image: torch.Tensor) -> torch.Tensor:
        """Clean latents of RGB images for CSD: the VAE posterior's mean, scaled.

        ``latents = (vae.encode(2 image - 1).latent_dist.mean - shift) * scaling_factor``
        (``shift`` = ``vae.config.shift_factor`` when set, else 0), without gradient.

        Args:
            vae: a diffusers ``AutoencoderKL``.
            image: :math:`(B, 3, H, W)` RGB in :math:`[0, 1]` (``H`` and ``W`` multiples of
                the VAE's downsampling, 8 for Stable Diffusion).

        Returns:
            :math:`(B, C, H / 8, W / 8)` latents in ``image``'s dtype.

        Raises:
            ShapeError: if ``image`` is not :math:`(B, 3, H, W)`.
            ValueError: if ``image`` is not floating point.
        """
        check_shape(image, "image", (None, 3, None, None))
        check_float(image, "image")
        vae_dtype = next(iter(vae.parameters())).dtype
        with torch.no_grad():
            posterior = vae.encode(2.0 * image.to(vae_dtype) - 1.0).latent_dist
            z = posterior.mean
            shift = getattr(vae.config, "shift_factor", None)
            if shift is not None:
                z = z - shift
            z = z * vae.config.scaling_factor
        return z.to(image.dtype)

    @classmethod
    def from_pretrained(
        cls,
        stable_diffusion: str | os.PathLike[str],
        controlnet: str | os.PathLike[str],
        *,
        prompt: str | Sequence[str] = "",
        negative_prompt: str | Sequence[str] = "",
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        guidance_scale: float = 4.0,
        conditioning_scale: float = 1.0,
        guess_mode: bool = False,
        torch_dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        local_files_only: bool = True,
    ) -> DiffusersControlNetPrior:
        """Load the prior from local diffusers checkpoints, e.g. SD-1.5 and its depth ControlNet.

        ``stable_diffusion`` is a diffusers pipeline folder (``unet/``, ``scheduler/``,
        ``tokenizer/``, ``text_encoder/``; e.g. a snapshot of
        ``stable-diffusion-v1-5/stable-diffusion-v1-5``), ``controlnet`` a ControlNet folder
        (e.g. ``lllyasviel/control_v11f1p_sd15_depth``). Nothing is downloaded unless
        ``local_files_only=False``. The scheduler is read as a ``DDPMScheduler`` (the
        training noise schedule). The prompts are encoded with the pipeline's CLIP
        tokenizer and text encoder (needs transformers), which are then dropped; pass
        ``prompt_embeds`` (and ``negative_prompt_embeds``) to skip them. The UNet and the
        ControlNet are put in eval mode with ``requires_grad_(False)``. Load the VAE for
        :meth:`encode_image` with ``AutoencoderKL.from_pretrained(stable_diffusion,
        subfolder="vae")``.

        Args:
            stable_diffusion: path of the Stable Diffusion pipeline folder.
            controlnet: path of the ControlNet folder.
            prompt: the prompt(s) (the paper: ``""``; a scene description helps).
            negative_prompt: the negative prompt(s), default ``""``.
            prompt_embeds: :math:`(1 \\text{ or } B, L, D)` embeddings instead of ``prompt``.
            negative_prompt_embeds: :math:`(1 \\text{ or } B, L, D)` instead of
                ``negative_prompt``.
            guidance_scale: classifier-free guidance scale.
            conditioning_scale: ControlNet residual multiplier.
            guess_mode: see the class.
            torch_dtype: dtype of the models (e.g. ``torch.float16`` on GPU).
            device: where to put the prior.
            local_files_only: forwarded to diffusers' ``from_pretrained``.

        Returns:
            The prior.

        Raises:
            ImportError: if diffusers (or, to encode a prompt, transformers) is missing.
            OSError: if a checkpoint is not found.
        """
        diffusers = _require("diffusers", "DiffusersControlNetPrior.from_pretrained")
        opts: dict[str, Any] = {"local_files_only": local_files_only}
        if torch_dtype is not None:
            opts["torch_dtype"] = torch_dtype
        unet = diffusers.UNet2DConditionModel.from_pretrained(
            stable_diffusion, subfolder="unet", **opts
        )
        control_net = diffusers.ControlNetModel.from_pretrained(controlnet, **opts)
        scheduler = diffusers.DDPMScheduler.from_pretrained(
            stable_diffusion, subfolder="scheduler", local_files_only=local_files_only
        )
        text: dict[str, Any] = {}
        if prompt_embeds is None:
            transformers = _require("transformers", "encoding a prompt")
            tokenizer = transformers.CLIPTokenizer.from_pretrained(
                stable_diffusion, subfolder="tokenizer", local_files_only=local_files_only
            )
            text_encoder = transformers.CLIPTextModel.from_pretrained(
                stable_diffusion, subfolder="text_encoder", local_files_only=local_files_only
            )
            text_encoder.to(device if device is not None else "cpu")
            text.update(
                tokenizer=tokenizer,
                text_encoder=text_encoder,
                prompt=prompt,
                negative_prompt=negative_prompt,
            )
        else:
            text.update(prompt_embeds=prompt_embeds, negative_prompt_embeds=negative_prompt_embeds)
        prior = cls(
            unet.eval().requires_grad_(False),
            control_net.eval().requires_grad_(False),
            scheduler,
            guidance_scale=guidance_scale,
            conditioning_scale=conditioning_scale,
            guess_mode=guess_mode,
            **text,
        )
        if device is not None:
            prior.to(device)
        return prior

    def extra_repr(self) -> str:
        return (
            f"guidance_scale={self.guidance_scale}, conditioning_scale={self.conditioning_scale}, "
            f"guess_mode={self.guess_mode}, prediction_type={self.prediction_type!r}"
        )
