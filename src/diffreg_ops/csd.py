"""Control-Side Score Distillation (CSD): a diffusion prior's score as a gradient on depth.

A depth-conditioned diffusion model (Stable Diffusion with a depth ControlNet) is asked to
denoise the image's latents ``z`` while it looks at the depth map ``d`` rendered under the
predicted pose. If ``d`` disagrees with the image, the model's noise prediction
:math:`\\hat\\epsilon` departs from the noise :math:`\\epsilon` that was added, and the
score-distillation residual

.. math:: g = w(t)\\, m \\odot \\mathrm{reduce}_C(\\hat\\epsilon(z_t, t, c(d)) - \\epsilon)

is injected as the gradient of the depth map resized to the latent size, skipping the
Jacobian of the UNet and the ControlNet (score distillation sampling, Poole et al. 2022;
Diff2I2P, ICCV 2025). ``jacobian="full"`` instead back-propagates the same residual through
the prior and the control image: the exact gradient of the weighted denoising error.
Here :math:`z_t = \\sqrt{\\bar\\alpha_t} z + \\sqrt{1-\\bar\\alpha_t}
\\epsilon`, :math:`t` is drawn uniformly per sample and :math:`m` is the valid region.

The prior is any callable ``noise_predictor(noisy_latents, timesteps, control) -> eps_hat``
(:class:`diffreg_ops.DiffusersControlNetPrior` wraps diffusers models), so the op is
model-agnostic and testable with analytic predictors. See ``docs/csd.rst``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple, get_args

import torch
import torch.nn.functional as F
from torch.autograd.function import FunctionCtx

from ._checks import (
    ShapeError,
    check_choice,
    check_float,
    check_image_size,
    check_like,
    check_shape,
)
from ._func import first_order_only, transforms_active

__all__ = [
    "CSDOutput",
    "ControlSideScoreDistillation",
    "control_side_score_distillation",
    "depth_control_image",
    "inject_gradient",
]

NoisePredictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
DepthToControl = Callable[[torch.Tensor], torch.Tensor]

Weighting = Literal["sds", "uniform", "fantasia3d"]
ChannelReduction = Literal["sum", "mean"]
Jacobian = Literal["skip", "full"]
WEIGHTINGS = get_args(Weighting)
CHANNEL_REDUCTIONS = get_args(ChannelReduction)
JACOBIANS = get_args(Jacobian)

# Stable Diffusion's VAE (and its depth ControlNet's conditioning encoder) downsample by 8:
# the control image of a 64x64 latent is 512x512.
_DEFAULT_CONTROL_SCALE = 8


class _InjectGradient(torch.autograd.Function):
    """Scalar ``0.5 * ||grad||^2`` whose gradient wrt ``x`` is ``grad`` (times upstream)."""

    @staticmethod
    def forward(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        # The value is that of the usual surrogate 0.5 * ||x - sg(x - grad)||^2, so that
        # logging it shows the size of the injected gradient; it does not depend on x.
        return 0.5 * (grad * grad).sum().to(x.dtype)

    @staticmethod
    def setup_context(
        ctx: FunctionCtx, inputs: tuple[torch.Tensor, torch.Tensor], output: torch.Tensor
    ) -> None:
        _, grad = inputs
        ctx.save_for_backward(grad)

    # forward and backward are plain torch ops: torch.func derives the vmap rule
    generate_vmap_rule = True

    @staticmethod
    def backward(ctx: FunctionCtx, upstream: torch.Tensor) -> tuple[torch.Tensor | None, None]:
        # The injected gradient is a constant (the score's Jacobian is skipped on purpose),
        # so there is no second derivative to provide: differentiating it raises, naming
        # the layer.
        (grad,) = ctx.saved_tensors  # type: ignore[attr-defined]
        (out,) = first_order_only((upstream * grad,), "inject_gradient (score distillation)")
        return out, None


def inject_gradient(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """A scalar whose backward puts ``grad`` on ``x``: ``d loss / d x == grad * upstream``.

    The usual way to apply a gradient that is not the derivative of a computable loss
    (score distillation): ``loss.backward()`` accumulates ``grad`` into ``x.grad``, and a
    loss weight or AMP's loss scale multiplies it, as for any loss (the upstream
    gradient is multiplied in). The value is ``0.5 * ||grad||²`` (that of the surrogate
    ``0.5 * ||x - sg(x - grad)||²``), independent of ``x``; it is only for logging.
    ``grad`` itself receives no gradient (it is treated as a constant), and the loss is
    differentiable once: a second derivative raises an error that names it.

    Args:
        x: :math:`(*)` the tensor that receives the gradient.
        grad: :math:`(*)` the gradient to inject, same shape, dtype and device as ``x``.

    Returns:
        :math:`()` scalar loss.

    Raises:
        ShapeError: if ``grad``'s shape differs from ``x``'s.
        ValueError: if they are not floating point or differ in dtype or device.

    Example:
        >>> x = torch.zeros(2, 3, requires_grad=True)
        >>> loss = inject_gradient(x, torch.ones(2, 3))
        >>> (2.0 * loss).backward()
        >>> loss.shape, x.grad.shape
        (torch.Size([]), torch.Size([2, 3]))
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"x: expected a torch.Tensor, got {type(x).__name__}")
    check_shape(grad, "grad", tuple(x.shape))
    check_float(x, "x")
    check_float(grad, "grad")
    check_like(grad, "grad", x, "x")
    out: torch.Tensor = _InjectGradient.apply(x, grad.detach())
    return out


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Differentiable resize of :math:`(B, C, H, W)` maps: area average when shrinking
    (each output cell is the mean of the pixels it covers, so its adjoint spreads a cell's
    gradient evenly over them), bilinear when growing, identity at the same size."""
    H, W = x.shape[-2:]
    if (H, W) == tuple(size):
        return x
    if H % size[0] == 0 and W % size[1] == 0:
        # the same area average as a reshape-mean: its backward is deterministic on CUDA,
        # where adaptive_avg_pool2d's raises under torch.use_deterministic_algorithms
        h, w = size
        return x.reshape(*x.shape[:-2], h, H // h, w, W // w).mean((-3, -1))
    if H >= size[0] and W >= size[1]:
        return F.adaptive_avg_pool2d(x, size)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def depth_control_image(depth: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
    """A depth ControlNet's hint image from metric depth: normalised inverse depth.

    Follows the convention the ControlNet depth models were trained with (MiDaS-style
    relative inverse depth): per image, ``1 / d`` is min-max normalised over the valid
    pixels (``d > 0`` and finite) to :math:`[0, 1]`, so the **nearest point is bright
    (1)** and the farthest dark (0); invalid pixels are 0. (The released Diff2I2P code
    feeds normalised depth, dark-near: the opposite.) The map is resized to ``size``
    (bilinear, antialiased when shrinking) and repeated on 3 channels. An image whose
    valid pixels all have one depth gives 1 on them; an image without valid pixels gives
    zeros: no NaN in either case. Differentiable, though CSD uses it on detached depth.

    Args:
        depth: :math:`(B, 1, H, W)` metric depth, 0 where unknown.
        size: ``(H', W')`` of the control image, the model's resolution (8 times the
            latent size for Stable Diffusion); ``None`` keeps ``(H, W)``.

    Returns:
        :math:`(B, 3, H', W')` control image in :math:`[0, 1]`.

    Raises:
        ShapeError: if ``depth`` is not :math:`(B, 1, H, W)`.
        ValueError: if ``depth`` is not floating point or ``size`` is not two positive ints.

    Example:
        >>> depth = torch.full((2, 1, 16, 16), 3.0)
        >>> depth_control_image(depth, size=(64, 64)).shape
        torch.Size([2, 3, 64, 64])
    """
    check_shape(depth, "depth", (None, 1, None, None))
    check_float(depth, "depth")
    if size is not None:
        size = check_image_size(size, "size")
    valid = torch.isfinite(depth) & (depth > 0)
    inv = torch.where(valid, 1.0 / torch.where(valid, depth, torch.ones_like(depth)), 0.0)
    big = torch.finfo(depth.dtype).max
    lo = torch.where(valid, inv, big).amin(dim=(1, 2, 3), keepdim=True)
    hi = torch.where(valid, inv, -big).amax(dim=(1, 2, 3), keepdim=True)
    span = hi - lo
    flat = span <= torch.finfo(depth.dtype).eps * hi.abs().clamp_min(1.0)
    safe_span = torch.where(flat, torch.ones_like(span), span)
    safe_lo = torch.where(flat, torch.zeros_like(lo), lo)
    norm = torch.where(flat, torch.ones_like(inv), (inv - safe_lo) / safe_span)
    control = torch.where(valid, norm.clamp(0.0, 1.0), torch.zeros_like(norm))
    if size is not None and tuple(control.shape[-2:]) != size:
        shrink = control.shape[-2] > size[0] or control.shape[-1] > size[1]
        control = F.interpolate(
            control, size=size, mode="bilinear", align_corners=False, antialias=shrink
        )
    return control.expand(-1, 3, -1, -1).contiguous()


def _check_options(
    t_range: tuple[float, float],
    weighting: str,
    channel_reduce: str,
    grad_clip: float | None,
    jacobian: str = "skip",
) -> tuple[float, float]:
    check_choice(weighting, "weighting", Weighting)
    check_choice(channel_reduce, "channel_reduce", ChannelReduction)
    check_choice(jacobian, "jacobian", Jacobian)
    try:
        lo, hi = (float(v) for v in t_range)
    except (TypeError, ValueError):
        raise ValueError(f"t_range: expected two floats (lo, hi), got {t_range!r}") from None
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"t_range: expected 0 <= lo <= hi <= 1, got {t_range!r}")
    if grad_clip is not None and not float(grad_clip) > 0.0:
        raise ValueError(f"grad_clip: expected None or a positive float, got {grad_clip!r}")
    return lo, hi


def _check_alphas_cumprod(alphas_cumprod: torch.Tensor) -> None:
    check_shape(alphas_cumprod, "alphas_cumprod", ("T",))
    check_float(alphas_cumprod, "alphas_cumprod")
    if alphas_cumprod.numel() == 0:
        raise ValueError("alphas_cumprod: expected at least one timestep, got an empty tensor")


def _timestep_bounds(t_range: tuple[float, float], T: int) -> tuple[int, int]:
    lo = min(max(round(t_range[0] * T), 0), T - 1)
    hi = min(max(round(t_range[1] * T), lo), T - 1)
    return lo, hi


class CSDOutput(NamedTuple):
    """The result of one CSD step.

    Attributes:
        loss: :math:`()` scalar surrogate; its backward puts ``grad`` on the depth resized
            to the latent size (and from there on ``depth``), or, with
            ``jacobian="full"``, on ``depth`` itself. Its value is ``0.5 * ||grad||²``, for
            logging only.
        timesteps: :math:`(B,)` int64 diffusion timesteps drawn.
        weights: :math:`(B,)` the weights :math:`w(t)`.
        residual_norm: :math:`(B,)` the norm of :math:`m \\odot (\\hat\\epsilon - \\epsilon)`
            over channels and pixels (after zeroing non-finite entries).
        grad: :math:`(B, 1, h, w)` the gradient injected at latent size (weighted, masked,
            clipped, channel-reduced); with ``jacobian="full"``, :math:`(B, 1, H, W)` the
            gradient put on ``depth``.
        finite: :math:`(B,)` bool, False where the noise prediction (or, with
            ``jacobian="full"``, its back-propagated gradient) had non-finite entries in the
            valid region (they contribute zero; the other samples are unaffected).
    """

    loss: torch.Tensor
    timesteps: torch.Tensor
    weights: torch.Tensor
    residual_norm: torch.Tensor
    grad: torch.Tensor
    finite: torch.Tensor


def control_side_score_distillation(
    latents: torch.Tensor,
    depth: torch.Tensor,
    noise_predictor: NoisePredictor,
    alphas_cumprod: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    t_range: tuple[float, float] = (0.02, 0.98),
    weighting: str = "sds",
    channel_reduce: str = "sum",
    grad_clip: float | None = None,
    depth_to_control: DepthToControl | None = None,
    jacobian: str = "skip",
) -> CSDOutput:
    """One Control-Side Score Distillation step: a diffusion prior's gradient on depth.

    Per sample, draws an integer timestep ``t`` uniformly in
    ``[round(lo T), min(round(hi T), T - 1)]`` (``(lo, hi) = t_range``, ``T`` the length of
    ``alphas_cumprod``) and noise :math:`\\epsilon \\sim N(0, I)`, both from ``generator``,
    forms :math:`z_t = \\sqrt{\\bar\\alpha_t} z + \\sqrt{1 - \\bar\\alpha_t}\\epsilon`, and
    runs ``noise_predictor(z_t, t, control)`` under :func:`torch.no_grad` (no activation
    memory, no parameter gradients) with ``control = depth_to_control(depth.detach())``.
    The gradient

    .. math:: g = \\mathrm{clip}\\big(\\mathrm{nan\\_to\\_num}(w(t)\\, m \\odot
              (\\hat\\epsilon - \\epsilon))\\big) \\text{ reduced over the } C
              \\text{ latent channels}

    is injected on ``resize(m_full * depth)`` at the latent size ``(h, w)`` (area average;
    identity when ``depth`` already has that size), so ``depth`` receives
    :math:`m_{full} \\odot \\mathrm{resize}^\\top(g)`: every pixel of a latent cell gets
    its share, masked pixels get exactly zero. ``m`` is the mask reduced to ``(h, w)`` by
    area (the valid fraction of each cell). Weightings: ``"sds"``
    :math:`w = 1 - \\bar\\alpha_t`; ``"uniform"`` :math:`w = 1`; ``"fantasia3d"``
    :math:`w = \\sqrt{\\bar\\alpha_t}(1 - \\bar\\alpha_t)`. Non-finite entries become 0
    (reported in ``finite``); ``grad_clip`` clamps each entry to ``[-c, c]`` before the
    channel reduction (``"sum"`` as the paper's release, or ``"mean"``).

    ``jacobian="full"`` keeps the prior's Jacobian: the prediction runs with autograd on
    ``control = depth_to_control(depth)`` (no parameter gradient is formed), and ``depth``
    receives :math:`m_{full} \\odot J^\\top (m \\odot g_C)`, ``g_C`` the clipped gradient
    before the channel reduction and ``J`` the Jacobian of :math:`\\hat\\epsilon` wrt
    ``depth``: without clipping, the exact gradient of
    :math:`\\sum_b \\tfrac{w(t_b)}{2} \\| m \\odot (\\hat\\epsilon - \\epsilon) \\|^2`.
    It costs a backward pass through the prior and keeps its activations; on the learned
    prior its pose gradient points to the true pose, where the skipped Jacobian's does not
    (``docs/csd.rst``).

    Args:
        latents: :math:`(B, C, h, w)` clean image latents (detached; no gradient flows to
            them).
        depth: :math:`(B, 1, H, W)` differentiable metric depth, 0 where unknown; same
            dtype and device as ``latents``.
        noise_predictor: ``f(noisy_latents (B, C, h, w), timesteps (B,) int64,
            control (B, 3, H', W')) -> eps_hat (B, C, h, w)``.
        alphas_cumprod: :math:`(T,)` the noise schedule's :math:`\\bar\\alpha_t`.
        mask: :math:`(B, 1, H, W)` bool or float valid region; default ``depth > 0``.
        generator: the random generator for ``t`` and :math:`\\epsilon` (its device may
            differ from the data's); ``None`` uses the global one.
        t_range: ``(lo, hi)`` fractions of ``T``, ``0 <= lo <= hi <= 1``.
        weighting: ``"sds"``, ``"uniform"`` or ``"fantasia3d"``.
        channel_reduce: ``"sum"`` or ``"mean"`` over the latent channels.
        grad_clip: ``None`` or ``c > 0``: clamp the gradient entries to ``[-c, c]``.
        depth_to_control: ``f(depth (B, 1, H, W)) -> control (B, 3, H', W')`` applied to the
            detached depth (differentiable for ``jacobian="full"``). ``None``:
            :func:`depth_control_image` at ``s`` times the latent size,
            ``s = noise_predictor.control_scale_factor`` if it has one, else 8 (Stable
            Diffusion).
        jacobian: ``"skip"`` (score distillation, the paper's) or ``"full"`` (back-propagate
            through the prior; ``noise_predictor`` must be differentiable wrt ``control``).

    Returns:
        A :class:`CSDOutput` (``loss``, ``timesteps``, ``weights``, ``residual_norm``,
        ``grad``, ``finite``).

    Raises:
        ShapeError: wrong shapes of ``latents``, ``depth``, ``mask``, ``alphas_cumprod``, or
            of the noise prediction.
        ValueError: invalid options, non-float tensors, dtype or device mismatches.

    Example:
        >>> ab = torch.linspace(0.99, 0.01, 1000)
        >>> predictor = lambda z_t, t, control: torch.zeros_like(z_t)
        >>> depth = torch.full((2, 1, 32, 32), 4.0, requires_grad=True)
        >>> out = control_side_score_distillation(torch.randn(2, 4, 8, 8), depth, predictor, ab)
        >>> out.loss.backward()
        >>> depth.grad.shape, out.timesteps.shape, out.grad.shape
        (torch.Size([2, 1, 32, 32]), torch.Size([2]), torch.Size([2, 1, 8, 8]))
    """
    t_lo, t_hi = _check_options(t_range, weighting, channel_reduce, grad_clip, jacobian)
    dims = check_shape(latents, "latents", ("B", "C", "h", "w"))
    check_shape(depth, "depth", ("B", 1, "H", "W"), dims)
    check_float(latents, "latents")
    check_float(depth, "depth")
    check_like(depth, "depth", latents, "latents")
    _check_alphas_cumprod(alphas_cumprod)
    if mask is None:
        mask = depth.detach() > 0
    else:
        check_shape(mask, "mask", ("B", 1, "H", "W"), dims)
        if mask.dtype != torch.bool and not mask.is_floating_point():
            raise ValueError(f"mask: expected a bool or floating-point tensor, got {mask.dtype}")
        if mask.device != depth.device:
            raise ValueError(f"mask: device {mask.device} does not match depth's {depth.device}")
    B, _, h, w = latents.shape
    device, dtype = latents.device, latents.dtype
    T = alphas_cumprod.shape[0]
    lo, hi = _timestep_bounds((t_lo, t_hi), T)

    gen_device = generator.device if generator is not None else device
    t = torch.randint(lo, hi + 1, (B,), generator=generator, device=gen_device).to(device)
    eps = torch.randn(latents.shape, generator=generator, device=gen_device, dtype=dtype)
    eps = eps.to(device)
    ab = alphas_cumprod.to(device)[t].to(dtype)
    if weighting == "sds":
        weights = 1.0 - ab
    elif weighting == "uniform":
        weights = torch.ones_like(ab)
    else:
        weights = ab.sqrt() * (1.0 - ab)

    z = latents.detach()
    abv = ab.view(B, 1, 1, 1)
    z_t = abv.sqrt() * z + (1.0 - abv).sqrt() * eps
    full = jacobian == "full"
    if full and transforms_active():
        raise RuntimeError(
            'jacobian="full" does not run under torch.func transforms: it takes '
            "torch.autograd.grad through the prior inside (use it in eager or compiled code)"
        )
    d_in = depth.detach()
    if full:  # (requires_grad_ only here: torch.func refuses it on its wrapped tensors)
        d_in.requires_grad_(True)
    with torch.set_grad_enabled(full):
        if depth_to_control is None:
            scale = int(getattr(noise_predictor, "control_scale_factor", _DEFAULT_CONTROL_SCALE))
            control = depth_control_image(d_in, size=(scale * h, scale * w))
        else:
            control = depth_to_control(d_in)
        eps_hat_out = noise_predictor(z_t, t, control)
    check_shape(eps_hat_out, "noise_predictor output", tuple(latents.shape))
    eps_hat = eps_hat_out.detach().to(dtype)

    m_full = mask.detach().to(dtype)
    m = _resize(m_full, (h, w))
    residual = m * (eps_hat - eps)
    finite = (torch.isfinite(residual) | (m == 0)).flatten(1).all(dim=1)
    residual = torch.nan_to_num(residual, nan=0.0, posinf=0.0, neginf=0.0)
    grad = weights.view(B, 1, 1, 1) * residual
    if grad_clip is not None:
        grad = grad.clamp(-float(grad_clip), float(grad_clip))
    if full:
        grad, finite = _full_jacobian(eps_hat_out, d_in, m * grad, m_full, finite)
        loss = inject_gradient(depth, grad)
    else:
        grad = grad.sum(1, keepdim=True) if channel_reduce == "sum" else grad.mean(1, keepdim=True)
        loss = inject_gradient(_resize(depth * m_full, (h, w)), grad)
    return CSDOutput(
        loss=loss,
        timesteps=t,
        weights=weights,
        residual_norm=residual.flatten(1).norm(dim=1),
        grad=grad,
        finite=finite,
    )


def _full_jacobian(
    eps_hat: torch.Tensor,
    depth: torch.Tensor,
    cotangent: torch.Tensor,
    m_full: torch.Tensor,
    finite: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``m_full * J^T cotangent`` (B, 1, H, W), ``J = d eps_hat / d depth``, its non-finite
    entries zeroed (and reported in ``finite``). Only ``depth`` gets a gradient: the
    prior's parameters are not among the inputs, so no ``.grad`` is formed for them."""
    if not eps_hat.requires_grad:
        raise ValueError(
            'jacobian="full": the noise prediction does not depend on the control image '
            "through autograd (is noise_predictor differentiable, outside torch.no_grad?)"
        )
    (g,) = torch.autograd.grad(
        eps_hat, depth, grad_outputs=cotangent.to(eps_hat.dtype), allow_unused=True
    )
    g = torch.zeros_like(depth) if g is None else g.to(depth.dtype) * m_full
    finite = finite & (torch.isfinite(g) | (m_full == 0)).flatten(1).all(dim=1)
    return torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0), finite


class ControlSideScoreDistillation(torch.nn.Module):
    """Module form of :func:`control_side_score_distillation`: holds the prior and options.

    The noise predictor is registered as a submodule when it is an ``nn.Module`` (so
    ``.to(device)`` moves it) and ``alphas_cumprod`` as a non-persistent buffer.

    Args:
        noise_predictor: ``f(noisy_latents (B, C, h, w), timesteps (B,) int64,
            control (B, 3, H', W')) -> eps_hat (B, C, h, w)``, e.g. a
            :class:`diffreg_ops.DiffusersControlNetPrior`.
        alphas_cumprod: :math:`(T,)` the noise schedule's :math:`\\bar\\alpha_t`, values in
            ``(0, 1]``.
        t_range: ``(lo, hi)`` fractions of ``T`` for the timestep, default ``(0.02, 0.98)``.
        weighting: ``"sds"`` (:math:`1 - \\bar\\alpha_t`), ``"uniform"`` or
            ``"fantasia3d"`` (:math:`\\sqrt{\\bar\\alpha_t}(1 - \\bar\\alpha_t)`).
        channel_reduce: ``"sum"`` (the paper's release) or ``"mean"`` over latent channels.
        grad_clip: ``None`` or ``c > 0`` to clamp gradient entries.
        depth_to_control: ``f(depth (B, 1, H, W)) -> (B, 3, H', W')``; ``None`` for
            :func:`depth_control_image` at the model's resolution.
        jacobian: ``"skip"`` (score distillation) or ``"full"`` (back-propagate through
            the prior).

    Raises:
        ShapeError: if ``alphas_cumprod`` is not 1-D.
        ValueError: invalid options, or ``alphas_cumprod`` not float or outside ``(0, 1]``.

    Example:
        >>> ab = torch.linspace(0.99, 0.01, 1000)
        >>> csd = ControlSideScoreDistillation(lambda z, t, c: torch.zeros_like(z), ab)
        >>> depth = torch.full((1, 1, 16, 16), 2.0, requires_grad=True)
        >>> out = csd(torch.randn(1, 4, 16, 16), depth)
        >>> out.loss.backward()
        >>> depth.grad.shape
        torch.Size([1, 1, 16, 16])
    """

    alphas_cumprod: torch.Tensor

    def __init__(
        self,
        noise_predictor: NoisePredictor,
        alphas_cumprod: torch.Tensor,
        *,
        t_range: tuple[float, float] = (0.02, 0.98),
        weighting: str = "sds",
        channel_reduce: str = "sum",
        grad_clip: float | None = None,
        depth_to_control: DepthToControl | None = None,
        jacobian: str = "skip",
    ) -> None:
        super().__init__()
        self.t_range = _check_options(t_range, weighting, channel_reduce, grad_clip, jacobian)
        _check_alphas_cumprod(alphas_cumprod)
        if not bool(((alphas_cumprod > 0) & (alphas_cumprod <= 1)).all()):
            raise ValueError("alphas_cumprod: expected values in (0, 1]")
        if not callable(noise_predictor):
            raise ValueError("noise_predictor: expected a callable f(noisy_latents, t, control)")
        self.noise_predictor = noise_predictor
        self.register_buffer("alphas_cumprod", alphas_cumprod.detach().clone(), persistent=False)
        self.weighting = weighting
        self.channel_reduce = channel_reduce
        self.grad_clip = grad_clip
        self.depth_to_control = depth_to_control
        self.jacobian = jacobian

    def forward(
        self,
        latents: torch.Tensor,
        depth: torch.Tensor,
        mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> CSDOutput:
        """One CSD step; see :func:`control_side_score_distillation` for the shapes."""
        return control_side_score_distillation(
            latents,
            depth,
            self.noise_predictor,
            self.alphas_cumprod,
            mask=mask,
            generator=generator,
            t_range=self.t_range,
            weighting=self.weighting,
            channel_reduce=self.channel_reduce,
            grad_clip=self.grad_clip,
            depth_to_control=self.depth_to_control,
            jacobian=self.jacobian,
        )

    def extra_repr(self) -> str:
        return (
            f"T={self.alphas_cumprod.shape[0]}, t_range={self.t_range}, "
            f"weighting={self.weighting!r}, channel_reduce={self.channel_reduce!r}, "
            f"grad_clip={self.grad_clip}, jacobian={self.jacobian!r}"
        )
