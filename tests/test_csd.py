"""Tests of diffreg_ops.csd: the gradient hook and score distillation with analytic priors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st

import diffreg_ops as dro
from tests.helpers import gradcheck, tol


def sd_alphas_cumprod(dtype: torch.dtype = torch.float64, T: int = 1000) -> torch.Tensor:
    """Stable Diffusion's scaled-linear schedule (beta 0.00085 .. 0.012)."""
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, T, dtype=torch.float64) ** 2
    return torch.cumprod(1.0 - betas, 0).to(dtype)


class AnalyticPrior:
    """eps_hat = eps + delta: recovers the added noise from z_t and the known clean latents."""

    def __init__(self, clean: torch.Tensor, alphas_cumprod: torch.Tensor, delta: torch.Tensor):
        self.clean, self.ab, self.delta = clean, alphas_cumprod, delta
        self.calls: list[dict[str, object]] = []

    def __call__(self, z_t: torch.Tensor, t: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        self.calls.append(
            {"grad_enabled": torch.is_grad_enabled(), "control": control, "t": t, "z_t": z_t}
        )
        ab = self.ab.to(z_t)[t].view(-1, 1, 1, 1)
        eps = (z_t - ab.sqrt() * self.clean) / (1.0 - ab).sqrt()
        return eps + self.delta


def _weights(name: str, ab: torch.Tensor) -> torch.Tensor:
    return {"sds": 1.0 - ab, "uniform": torch.ones_like(ab), "fantasia3d": ab.sqrt() * (1 - ab)}[
        name
    ]


def _problem(
    dtype: torch.dtype, device: torch.device, B: int = 3, C: int = 4, h: int = 6, w: int = 5
):
    g = torch.Generator().manual_seed(1)
    latents = torch.randn(B, C, h, w, generator=g, dtype=dtype).to(device)
    delta = torch.randn(B, C, h, w, generator=g, dtype=dtype).to(device)
    depth = (1.0 + 4.0 * torch.rand(B, 1, h, w, generator=g, dtype=dtype)).to(device)
    depth[:, :, :2, :2] = 0.0  # unknown depth: outside the default mask
    return latents, delta, depth


# ---------------------------------------------------------------- inject_gradient


def test_inject_gradient_backward_is_grad_times_upstream(dtype, device) -> None:
    x = torch.randn(2, 3, 4, dtype=dtype, device=device, requires_grad=True)
    g = torch.randn(2, 3, 4, dtype=dtype, device=device)
    loss = dro.inject_gradient(x, g)
    assert loss.shape == ()
    torch.testing.assert_close(loss, 0.5 * (g * g).sum())
    (-2.5 * loss).backward()
    torch.testing.assert_close(x.grad, -2.5 * g, **tol(dtype))


def test_inject_gradient_accumulates_and_treats_grad_as_constant() -> None:
    x = torch.randn(5, requires_grad=True)
    g = torch.randn(5, requires_grad=True)
    (dro.inject_gradient(x, g) + dro.inject_gradient(x, 2 * g)).backward()
    torch.testing.assert_close(x.grad, 3 * g.detach())
    assert g.grad is None


def test_inject_gradient_under_amp_style_loss_scaling() -> None:
    x = torch.randn(4, 4, requires_grad=True)
    g = torch.randn(4, 4)
    scale = torch.tensor(65536.0)
    (dro.inject_gradient(x, g) * scale).backward()
    torch.testing.assert_close(x.grad / scale, g)


def test_inject_gradient_is_differentiable_once() -> None:
    x = torch.randn(3, requires_grad=True)
    upstream = torch.tensor(2.0, requires_grad=True)
    loss = dro.inject_gradient(x, torch.ones(3))
    (gx,) = torch.autograd.grad(loss, x, grad_outputs=upstream, create_graph=True)
    torch.testing.assert_close(gx.detach(), torch.full((3,), 2.0))
    with pytest.raises(RuntimeError, match="double backward through inject_gradient"):
        gx.sum().backward()


def test_inject_gradient_rejects_bad_input() -> None:
    x = torch.zeros(2, 3)
    with pytest.raises(dro.ShapeError, match="grad"):
        dro.inject_gradient(x, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="grad: dtype"):
        dro.inject_gradient(x, torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="x: expected a floating-point"):
        dro.inject_gradient(torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, 3))


# ---------------------------------------------------------------- CSD with an analytic prior


@pytest.mark.parametrize("weighting", ["sds", "uniform", "fantasia3d"])
@pytest.mark.parametrize("channel_reduce", ["sum", "mean"])
def test_depth_grad_is_weighted_masked_reduced_residual(dtype, device, weighting, channel_reduce):
    latents, delta, depth = _problem(dtype, device)
    ab = sd_alphas_cumprod(dtype).to(device)
    prior = AnalyticPrior(latents, ab, delta)
    depth.requires_grad_()
    out = dro.control_side_score_distillation(
        latents,
        depth,
        prior,
        ab,
        generator=torch.Generator(device=device).manual_seed(0),
        weighting=weighting,
        channel_reduce=channel_reduce,
    )
    out.loss.backward()
    m = (depth.detach() > 0).to(dtype)
    w = _weights(weighting, ab[out.timesteps]).view(-1, 1, 1, 1)
    red = delta.sum(1, keepdim=True) if channel_reduce == "sum" else delta.mean(1, keepdim=True)
    expected = w * m * red
    torch.testing.assert_close(depth.grad, expected, **tol(dtype))
    torch.testing.assert_close(out.grad, expected, **tol(dtype))
    assert (depth.grad[:, :, :2, :2] == 0).all()  # masked region: exactly zero
    torch.testing.assert_close(out.weights, w.flatten(), **tol(dtype))
    torch.testing.assert_close(
        out.residual_norm, (m * delta).flatten(1).norm(dim=1), atol=1e-4, rtol=1e-4
    )
    assert out.finite.all()
    assert out.timesteps.dtype == torch.int64 and out.timesteps.device.type == device.type
    assert prior.calls[0]["grad_enabled"] is False
    # the loss value is 0.5 ||g||^2 (for logging)
    torch.testing.assert_close(out.loss, 0.5 * (expected * expected).sum(), **tol(dtype))


def test_explicit_mask_and_soft_cells(dtype) -> None:
    latents, delta, depth = _problem(dtype, torch.device("cpu"), h=4, w=4)
    ab = sd_alphas_cumprod(dtype)
    depth = F.interpolate(depth, scale_factor=2, mode="nearest").requires_grad_()
    mask = torch.ones_like(depth, dtype=torch.bool)
    mask[:, :, :, :3] = False  # latent column 0 fully masked, column 1 half masked
    out = dro.control_side_score_distillation(
        latents,
        depth,
        AnalyticPrior(latents, ab, delta),
        ab,
        mask=mask,
        weighting="uniform",
        generator=torch.Generator().manual_seed(3),
    )
    out.loss.backward()
    m_cell = F.avg_pool2d(mask.to(dtype), 2)  # the valid fraction of each latent cell
    g = m_cell * delta.sum(1, keepdim=True)
    torch.testing.assert_close(out.grad, g, **tol(dtype))
    # area-resize adjoint: each pixel of a cell gets a quarter of its gradient, masked get 0
    expected = mask.to(dtype) * F.interpolate(g, scale_factor=2, mode="nearest") / 4.0
    torch.testing.assert_close(depth.grad, expected, **tol(dtype))
    assert (depth.grad[..., :3] == 0).all()


def test_depth_grad_equals_autograd_of_explicit_surrogate() -> None:
    """The injected gradient is resize(depth * m)ᵀ g, for a non-integer size ratio too."""
    dtype = torch.float64
    g0 = torch.Generator().manual_seed(7)
    latents = torch.randn(2, 4, 5, 7, generator=g0, dtype=dtype)
    delta = torch.randn(2, 4, 5, 7, generator=g0, dtype=dtype)
    depth = (1 + torch.rand(2, 1, 13, 19, generator=g0, dtype=dtype)).requires_grad_()
    ab = sd_alphas_cumprod(dtype)
    out = dro.control_side_score_distillation(
        latents, depth, AnalyticPrior(latents, ab, delta), ab, weighting="fantasia3d"
    )
    out.loss.backward()
    ref = depth.detach().clone().requires_grad_()
    (F.adaptive_avg_pool2d(ref, (5, 7)) * out.grad).sum().backward()
    torch.testing.assert_close(depth.grad, ref.grad, **tol(dtype))


def test_timesteps_follow_the_generator_and_range() -> None:
    latents, delta, depth = _problem(torch.float32, torch.device("cpu"), B=64)
    ab = sd_alphas_cumprod(torch.float32)
    prior = AnalyticPrior(latents, ab, delta)

    def run(seed: int, t_range: tuple[float, float] = (0.02, 0.98)) -> dro.CSDOutput:
        return dro.control_side_score_distillation(
            latents,
            depth,
            prior,
            ab,
            t_range=t_range,
            generator=torch.Generator().manual_seed(seed),
        )

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a.timesteps, b.timesteps) and torch.equal(a.grad, b.grad)
    assert not torch.equal(a.timesteps, c.timesteps)
    assert int(a.timesteps.min()) >= 20 and int(a.timesteps.max()) <= 980
    assert len(set(a.timesteps.tolist())) > 32  # per sample, not one t for the batch
    narrow = run(0, (0.5, 0.5))
    assert (narrow.timesteps == 500).all()
    top = run(0, (1.0, 1.0))
    assert (top.timesteps == 999).all()
    # z_t uses the drawn t: the prior saw sqrt(ab) z + sqrt(1 - ab) eps for those t
    assert torch.equal(prior.calls[0]["t"], a.timesteps)


@given(
    seed=st.integers(0, 2**31 - 1),
    lo=st.floats(0.0, 1.0),
    width=st.floats(0.0, 1.0),
    T=st.integers(1, 2000),
)
def test_timesteps_lie_in_range(seed: int, lo: float, width: float, T: int) -> None:
    hi = min(1.0, lo + width)
    ab = torch.linspace(0.999, 0.01, T)
    latents = torch.zeros(16, 1, 2, 2)
    out = dro.control_side_score_distillation(
        latents,
        torch.ones(16, 1, 2, 2),
        lambda z, t, c: torch.zeros_like(z),
        ab,
        t_range=(lo, hi),
        generator=torch.Generator().manual_seed(seed),
    )
    t_lo = min(round(lo * T), T - 1)
    t_hi = max(min(round(hi * T), T - 1), t_lo)
    assert int(out.timesteps.min()) >= t_lo and int(out.timesteps.max()) <= t_hi


def test_noise_is_standard_normal_and_z_t_is_the_forward_process() -> None:
    B, C, h, w = 8, 4, 16, 16
    latents = torch.randn(B, C, h, w, dtype=torch.float64)
    ab = sd_alphas_cumprod()
    seen: dict[str, torch.Tensor] = {}

    def spy(z_t: torch.Tensor, t: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        seen["z_t"], seen["t"] = z_t, t
        return torch.zeros_like(z_t)

    out = dro.control_side_score_distillation(
        latents,
        torch.ones(B, 1, h, w, dtype=torch.float64),
        spy,
        ab,
        weighting="uniform",
        generator=torch.Generator().manual_seed(5),
    )
    a = ab[seen["t"]].view(-1, 1, 1, 1)
    eps = (seen["z_t"] - a.sqrt() * latents) / (1 - a).sqrt()
    assert abs(float(eps.mean())) < 0.05 and abs(float(eps.std()) - 1.0) < 0.05
    # eps_hat = 0, uniform weights, sum over channels: grad = -sum_C eps
    torch.testing.assert_close(out.grad, -eps.sum(1, keepdim=True))


def test_grad_clip_clamps_entries_before_the_channel_reduction() -> None:
    latents, delta, depth = _problem(torch.float64, torch.device("cpu"))
    ab = sd_alphas_cumprod()
    delta = 10.0 * delta
    out = dro.control_side_score_distillation(
        latents, depth, AnalyticPrior(latents, ab, delta), ab, weighting="uniform", grad_clip=0.5
    )
    m = (depth > 0).double()
    expected = (m * delta).clamp(-0.5, 0.5).sum(1, keepdim=True)
    torch.testing.assert_close(out.grad, expected, **tol(torch.float64))


def test_non_finite_prediction_is_zeroed_and_reported_per_sample() -> None:
    latents, delta, depth = _problem(torch.float32, torch.device("cpu"))
    ab = sd_alphas_cumprod(torch.float32)
    delta = delta.clone()
    delta[0, 1, 3, 3] = float("nan")
    delta[1, 0, 4, 4] = float("inf")
    delta[2, 0, 0, 0] = float("nan")  # inside the masked corner: does not count
    depth.requires_grad_()
    out = dro.control_side_score_distillation(
        latents, depth, AnalyticPrior(latents, ab, delta), ab, weighting="uniform"
    )
    out.loss.backward()
    assert out.finite.tolist() == [False, False, True]
    assert torch.isfinite(depth.grad).all() and torch.isfinite(out.loss)
    clean = torch.nan_to_num(delta, nan=0.0, posinf=0.0) * (depth.detach() > 0)
    torch.testing.assert_close(depth.grad, clean.sum(1, keepdim=True), **tol(torch.float32))


def test_default_control_image_at_model_resolution_and_detached() -> None:
    latents, delta, depth = _problem(torch.float32, torch.device("cpu"), B=2, h=4, w=6)
    ab = sd_alphas_cumprod(torch.float32)
    prior = AnalyticPrior(latents, ab, delta)
    depth.requires_grad_()
    dro.control_side_score_distillation(latents, depth, prior, ab)
    control = prior.calls[0]["control"]
    assert control.shape == (2, 3, 32, 48)  # 8x the latent size (Stable Diffusion)
    assert not control.requires_grad
    torch.testing.assert_close(control, dro.depth_control_image(depth.detach(), (32, 48)))
    prior.control_scale_factor = 2  # type: ignore[attr-defined]
    dro.control_side_score_distillation(latents, depth, prior, ab)
    assert prior.calls[1]["control"].shape == (2, 3, 8, 12)
    custom = lambda d: d.expand(-1, 3, -1, -1) * 0.5
    dro.control_side_score_distillation(latents, depth, prior, ab, depth_to_control=custom)
    torch.testing.assert_close(prior.calls[2]["control"], custom(depth.detach()))


def test_model_parameters_get_no_gradient() -> None:
    conv = torch.nn.Conv2d(4, 4, 3, padding=1)
    latents = torch.randn(2, 4, 8, 8)
    depth = torch.rand(2, 1, 16, 16, requires_grad=True)
    csd = dro.ControlSideScoreDistillation(
        lambda z, t, c: conv(z), sd_alphas_cumprod(torch.float32)
    )
    csd(latents, depth).loss.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all()
    assert all(p.grad is None for p in conv.parameters())


def test_module_equals_function(dtype) -> None:
    latents, delta, depth = _problem(dtype, torch.device("cpu"))
    ab = sd_alphas_cumprod(dtype)
    prior = AnalyticPrior(latents, ab, delta)
    opts = {"t_range": (0.1, 0.9), "weighting": "fantasia3d", "channel_reduce": "mean"}
    csd = dro.ControlSideScoreDistillation(prior, ab, grad_clip=0.3, **opts)
    a = csd(latents, depth, generator=torch.Generator().manual_seed(2))
    b = dro.control_side_score_distillation(
        latents, depth, prior, ab, generator=torch.Generator().manual_seed(2), grad_clip=0.3, **opts
    )
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)
    assert "fantasia3d" in repr(csd)


def test_module_moves_its_schedule_and_predictor() -> None:
    conv = torch.nn.Conv2d(4, 4, 1)
    csd = dro.ControlSideScoreDistillation(conv, sd_alphas_cumprod(torch.float32))
    csd.to(torch.float64)
    assert csd.alphas_cumprod.dtype == torch.float64 and conv.weight.dtype == torch.float64
    wrapped = lambda z, t, c: conv(z)
    out = dro.control_side_score_distillation(
        torch.randn(1, 4, 4, 4, dtype=torch.float64),
        torch.ones(1, 1, 4, 4, dtype=torch.float64),
        wrapped,
        csd.alphas_cumprod,
    )
    assert out.grad.dtype == torch.float64


def test_bad_options_and_shapes_raise_naming_the_argument() -> None:
    ab = sd_alphas_cumprod(torch.float32)
    pred = lambda z, t, c: torch.zeros_like(z)
    z, d = torch.zeros(2, 4, 4, 4), torch.ones(2, 1, 8, 8)
    with pytest.raises(
        ValueError, match="weighting: expected one of 'sds', 'uniform', 'fantasia3d', got"
    ):
        dro.ControlSideScoreDistillation(pred, ab, weighting="sjc")
    with pytest.raises(ValueError, match="channel_reduce: expected one of 'sum', 'mean', got"):
        dro.control_side_score_distillation(z, d, pred, ab, channel_reduce="max")
    with pytest.raises(ValueError, match="t_range"):
        dro.ControlSideScoreDistillation(pred, ab, t_range=(0.9, 0.1))
    with pytest.raises(ValueError, match="t_range"):
        dro.ControlSideScoreDistillation(pred, ab, t_range=(0.0, 1.5))
    with pytest.raises(ValueError, match="grad_clip"):
        dro.ControlSideScoreDistillation(pred, ab, grad_clip=0.0)
    with pytest.raises(ValueError, match=r"alphas_cumprod: expected values in \(0, 1\]"):
        dro.ControlSideScoreDistillation(pred, torch.linspace(1.0, 0.0, 10))
    with pytest.raises(dro.ShapeError, match="alphas_cumprod"):
        dro.ControlSideScoreDistillation(pred, ab[None])
    with pytest.raises(ValueError, match="noise_predictor"):
        dro.ControlSideScoreDistillation(None, ab)  # type: ignore[arg-type]
    with pytest.raises(dro.ShapeError, match="latents"):
        dro.control_side_score_distillation(z[0], d, pred, ab)
    with pytest.raises(dro.ShapeError, match="depth"):
        dro.control_side_score_distillation(z, d[:1], pred, ab)
    with pytest.raises(dro.ShapeError, match="depth"):
        dro.control_side_score_distillation(z, d.expand(2, 2, 8, 8), pred, ab)
    with pytest.raises(dro.ShapeError, match="mask"):
        dro.control_side_score_distillation(z, d, pred, ab, mask=torch.ones(2, 1, 4, 4))
    with pytest.raises(ValueError, match="mask: expected a bool"):
        dro.control_side_score_distillation(
            z, d, pred, ab, mask=torch.ones_like(d, dtype=torch.long)
        )
    with pytest.raises(ValueError, match="depth: dtype"):
        dro.control_side_score_distillation(z, d.double(), pred, ab)
    with pytest.raises(dro.ShapeError, match="noise_predictor output"):
        dro.control_side_score_distillation(z, d, lambda z, t, c: z[:, :1], ab)


# ---------------------------------------------------------------- jacobian="full"


class ControlledPrior:
    """eps_hat = eps + tanh(k * pool(control)) * coef: recovers eps, adds a smooth function
    of the control image (so the exact gradient wrt depth exists and is not zero)."""

    def __init__(self, clean: torch.Tensor, alphas_cumprod: torch.Tensor, coef: torch.Tensor):
        self.clean, self.ab, self.coef = clean, alphas_cumprod, coef

    def __call__(self, z_t: torch.Tensor, t: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        ab = self.ab.to(z_t)[t].view(-1, 1, 1, 1)
        eps = (z_t - ab.sqrt() * self.clean) / (1.0 - ab).sqrt()
        pooled = F.adaptive_avg_pool2d(control[:, :1], tuple(z_t.shape[-2:]))
        return eps + torch.tanh(3.0 * pooled) * self.coef


def _denoising_error(latents, depth, prior, ab, mask, seed, **kw) -> torch.Tensor:
    """sum_b w_b / 2 ||m (eps_hat - eps)||^2 for the draws of ``seed`` (from the outputs)."""
    out = dro.control_side_score_distillation(
        latents, depth, prior, ab, mask=mask, generator=torch.Generator().manual_seed(seed), **kw
    )
    return (0.5 * out.weights * out.residual_norm.square()).sum()


def test_full_jacobian_is_the_exact_gradient_of_the_denoising_error(dtype, device) -> None:
    g0 = torch.Generator().manual_seed(3)
    B, C, h, w = 2, 4, 5, 6
    latents = torch.randn(B, C, h, w, generator=g0, dtype=dtype).to(device)
    coef = torch.randn(B, C, h, w, generator=g0, dtype=dtype).to(device)
    depth = (1.0 + 4.0 * torch.rand(B, 1, 10, 12, generator=g0, dtype=dtype)).to(device)
    depth[:, :, :3, :3] = 0.0
    mask = depth > 0
    ab = sd_alphas_cumprod(dtype)
    prior = ControlledPrior(latents, ab, coef)
    kw = {"depth_to_control": lambda d: dro.depth_control_image(d, size=(h, w))}
    x = depth.clone().requires_grad_()
    out = dro.control_side_score_distillation(
        latents, x, prior, ab, mask=mask, generator=torch.Generator().manual_seed(5),
        jacobian="full", **kw,
    )  # fmt: skip
    out.loss.backward()
    assert x.grad is not None and out.grad.shape == depth.shape
    torch.testing.assert_close(x.grad, out.grad)
    assert (x.grad[:, :, :3, :3] == 0).all() and x.grad.abs().sum() > 0
    # autograd of the explicit error, through control image and prior
    ref = depth.clone().requires_grad_()
    t = out.timesteps
    abt = ab.to(device)[t].to(dtype).view(B, 1, 1, 1)
    delta = torch.tanh(3.0 * F.adaptive_avg_pool2d(kw["depth_to_control"](ref)[:, :1], (h, w)))
    m = F.adaptive_avg_pool2d(mask.to(dtype), (h, w))
    loss = (0.5 * (1 - abt) * (m * delta * coef).square()).sum()
    (g_ref,) = torch.autograd.grad(loss, ref)
    torch.testing.assert_close(x.grad, g_ref * mask, **tol(dtype))
    if dtype == torch.float64:  # central differences of the same draws, along valid pixels
        v = torch.randn(depth.shape, generator=g0, dtype=dtype).to(device) * mask
        e = 1e-6
        fd = (
            _denoising_error(latents, depth + e * v, prior, ab, mask, 5, **kw)
            - _denoising_error(latents, depth - e * v, prior, ab, mask, 5, **kw)
        ) / (2 * e)
        torch.testing.assert_close((x.grad * v).sum(), fd, atol=1e-7, rtol=1e-6)


def test_full_jacobian_forms_no_parameter_gradient_and_skip_ignores_the_control() -> None:
    conv = torch.nn.Conv2d(4, 4, 3, padding=1)
    ctrl = torch.nn.Conv2d(3, 4, 3, padding=1)
    pred = lambda z, t, c: conv(z) + ctrl(F.adaptive_avg_pool2d(c, z.shape[-2:]))
    latents = torch.randn(2, 4, 8, 8)
    depth = (0.5 + torch.rand(2, 1, 16, 16)).requires_grad_()
    ab = sd_alphas_cumprod(torch.float32)
    csd = dro.ControlSideScoreDistillation(pred, ab, jacobian="full")
    assert "jacobian='full'" in repr(csd)
    out = csd(latents, depth, generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all()
    assert depth.grad.abs().sum() > 0
    assert all(p.grad is None for p in (*conv.parameters(), *ctrl.parameters()))
    # the same draws without the Jacobian: another gradient, at latent size
    skip = dro.control_side_score_distillation(
        latents, depth, pred, ab, generator=torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(skip.residual_norm, out.residual_norm)
    assert skip.grad.shape == (2, 1, 8, 8)


def test_full_jacobian_rejects_a_prior_without_autograd() -> None:
    ab = sd_alphas_cumprod(torch.float32)
    z, d = torch.zeros(2, 4, 4, 4), torch.ones(2, 1, 8, 8)
    with pytest.raises(ValueError, match="jacobian: expected one of 'skip', 'full', got"):
        dro.ControlSideScoreDistillation(lambda z, t, c: z, ab, jacobian="exact")
    with pytest.raises(ValueError, match='jacobian="full": the noise prediction does not'):
        dro.control_side_score_distillation(
            z, d, lambda z, t, c: torch.zeros_like(z), ab, jacobian="full"
        )


# ---------------------------------------------------------------- the control image


def test_control_image_is_normalised_inverse_depth_near_bright(dtype) -> None:
    depth = torch.tensor([[[[1.0, 2.0], [4.0, 0.0]]], [[[3.0, 3.0], [0.0, 0.0]]]], dtype=dtype)
    c = dro.depth_control_image(depth)
    assert c.shape == (2, 3, 2, 2)
    assert torch.equal(c[:, 0], c[:, 1]) and torch.equal(c[:, 0], c[:, 2])
    # 1/d = 1, 0.5, 0.25 -> (1/d - 0.25) / 0.75 = 1, 1/3, 0; unknown depth -> 0
    expected = torch.tensor([[1.0, 1.0 / 3.0], [0.0, 0.0]], dtype=dtype)
    torch.testing.assert_close(c[0, 0], expected, **tol(dtype))
    # one depth value: the valid pixels are 1, the rest 0 (no NaN)
    torch.testing.assert_close(c[1, 0], torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=dtype))
    empty = dro.depth_control_image(torch.zeros(1, 1, 3, 3, dtype=dtype))
    assert torch.equal(empty, torch.zeros(1, 3, 3, 3, dtype=dtype))
    bad = dro.depth_control_image(torch.tensor([[[[float("nan"), float("inf"), 2.0]]]]))
    assert torch.equal(bad[0, 0, 0], torch.tensor([0.0, 0.0, 1.0]))


def test_control_image_resizes_and_is_scale_invariant() -> None:
    g = torch.Generator().manual_seed(0)
    depth = 1 + 5 * torch.rand(2, 1, 24, 32, generator=g, dtype=torch.float64)
    c = dro.depth_control_image(depth, size=(12, 16))
    assert c.shape == (2, 3, 12, 16) and float(c.min()) >= 0 and float(c.max()) <= 1
    # metric scale does not matter (normalised), only relative inverse depth
    torch.testing.assert_close(c, dro.depth_control_image(3.7 * depth, size=(12, 16)))
    assert dro.depth_control_image(depth, size=(48, 64)).shape == (2, 3, 48, 64)
    with pytest.raises(ValueError, match="size"):
        dro.depth_control_image(depth, size=(0, 4))
    with pytest.raises(dro.ShapeError, match="depth"):
        dro.depth_control_image(depth[:, 0])


def test_control_image_gradcheck() -> None:
    g = torch.Generator().manual_seed(0)
    depth = 1 + torch.rand(2, 1, 4, 5, generator=g, dtype=torch.float64)
    assert gradcheck(lambda d: dro.depth_control_image(d, size=(3, 4)), [depth])


class DepthPreferringPrior:
    """An analytic prior whose residual is the (latent-size) depth error: eps_hat - eps =
    (resize(d) - resize(d_true)) / C on each channel, with d read from the control image
    (``depth_to_control`` passes the metric depth through)."""

    def __init__(self, clean: torch.Tensor, alphas_cumprod: torch.Tensor, true_depth: torch.Tensor):
        self.clean, self.ab = clean, alphas_cumprod
        self.size = tuple(clean.shape[-2:])
        self.true_small = F.adaptive_avg_pool2d(true_depth, self.size)

    @staticmethod
    def depth_to_control(depth: torch.Tensor) -> torch.Tensor:
        return depth.expand(-1, 3, -1, -1)

    def __call__(self, z_t: torch.Tensor, t: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        ab = self.ab.to(z_t)[t].view(-1, 1, 1, 1)
        eps = (z_t - ab.sqrt() * self.clean) / (1.0 - ab).sqrt()
        d_small = F.adaptive_avg_pool2d(control[:, :1], self.size)
        return eps + (d_small - self.true_small) / z_t.shape[1]


def test_gradient_descent_on_depth_reaches_the_preferred_depth() -> None:
    """The sign convention: descending the injected gradient moves the depth toward what the
    prior prefers (here, a known depth map)."""
    g = torch.Generator().manual_seed(0)
    true_depth = 2.0 + torch.rand(2, 1, 16, 16, generator=g, dtype=torch.float64)
    latents = torch.randn(2, 4, 8, 8, generator=g, dtype=torch.float64)
    ab = sd_alphas_cumprod()
    prior = DepthPreferringPrior(latents, ab, true_depth)
    csd = dro.ControlSideScoreDistillation(
        prior, ab, weighting="uniform", depth_to_control=prior.depth_to_control
    )
    depth = true_depth + 0.5 * torch.randn(2, 1, 16, 16, generator=g, dtype=torch.float64)
    depth.requires_grad_()
    err0 = (F.avg_pool2d(depth.detach() - true_depth, 2)).norm()
    for _ in range(10):
        depth.grad = None
        csd(latents, depth).loss.backward()
        with torch.no_grad():
            depth -= 4.0 * depth.grad  # area adjoint gives each pixel 1/4 of its cell
    err = (F.avg_pool2d(depth.detach() - true_depth, 2)).norm()
    assert err < 1e-6 * err0


# ---------------------------------------------------------------- end to end: pose -> depth -> CSD


def _plane(x: tuple[float, float], y: tuple[float, float], z: float, step: float, dtype):
    xs = torch.arange(x[0], x[1], step, dtype=dtype)
    ys = torch.arange(y[0], y[1], step, dtype=dtype)
    X, Y = torch.meshgrid(xs, ys, indexing="xy")
    return torch.stack([X.flatten(), Y.flatten(), torch.full((X.numel(),), z, dtype=dtype)], -1)


def _scene(dtype: torch.dtype):
    """A wall at 5 m filling the view and two boxes at 3 m and 3.8 m (depth edges), seen
    by a 64x48 camera at a non-trivial ground-truth pose."""
    cam = torch.cat(
        [
            _plane((-4.5, 4.5), (-3.5, 3.5), 5.0, 0.06, dtype),
            _plane((-1.2, 0.4), (-0.9, 0.7), 3.0, 0.036, dtype),
            _plane((0.8, 2.0), (-0.3, 1.5), 3.8, 0.048, dtype),
        ]
    )[None]
    rvec_gt = torch.tensor([[0.1, -0.05, 0.02]], dtype=dtype)
    t_gt = torch.tensor([[0.1, -0.2, 0.3]], dtype=dtype)
    R_gt = dro.axis_angle_to_matrix(rvec_gt)
    world = (cam - t_gt[:, None]) @ R_gt  # R^T (x_cam - t), row vectors
    K = torch.tensor([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]], dtype=dtype)
    return world, cam, rvec_gt, t_gt, K, (48, 64)


def _rmse(world, cam, rvec, t) -> float:
    est = dro.transform_points(world, dro.axis_angle_to_matrix(rvec), t)
    return float((est - cam).square().sum(-1).mean().sqrt())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_end_to_end_csd_registers_a_perturbed_pose(dtype) -> None:
    """pose -> render_depth(gradient="warp") -> CSD with a prior that prefers the true depth:
    plain gradient descent on the 6 pose parameters halves the registration RMSE."""
    world, cam, rvec_gt, t_gt, K, size = _scene(dtype)
    true_depth = dro.render_depth(world, dro.axis_angle_to_matrix(rvec_gt), t_gt, K, size)
    assert bool((true_depth > 0).all())
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(1, 4, 12, 16, generator=g, dtype=dtype)  # latent size = image / 4
    ab = sd_alphas_cumprod(dtype)
    prior = DepthPreferringPrior(latents, ab, true_depth)
    csd = dro.ControlSideScoreDistillation(
        prior, ab, weighting="uniform", depth_to_control=prior.depth_to_control
    )
    offset_r = torch.tensor([[0.026, -0.017, 0.035]], dtype=dtype)  # 2.7 degrees
    offset_t = torch.tensor([[0.08, -0.06, 0.10]], dtype=dtype)  # 14 cm
    rvec = (rvec_gt + offset_r).requires_grad_()
    t = (t_gt + offset_t).requires_grad_()
    rmse0 = _rmse(world, cam, rvec.detach(), t.detach())
    # rotation gradients are ~ (mean depth) x the translation ones: scale the steps by 1/z^2
    lr_t, lr_r = 1e-3, 1e-3 / 4.5**2
    for step in range(30):
        depth = dro.render_depth(world, dro.axis_angle_to_matrix(rvec), t, K, size, gradient="warp")
        out = csd(latents, depth, mask=(depth.detach() > 0) & (true_depth > 0))
        rvec.grad, t.grad = None, None
        out.loss.backward()
        if step == 0:
            grad = torch.cat([rvec.grad, t.grad], -1)
            assert bool(torch.isfinite(grad).all())
            assert bool((grad.abs() > 1e-3 * grad.abs().max()).all()), grad  # all 6 DOF
            # a descent direction for the pose error
            assert float((grad * torch.cat([offset_r, offset_t], -1)).sum()) > 0
        with torch.no_grad():
            rvec -= lr_r * rvec.grad
            t -= lr_t * t.grad
    assert _rmse(world, cam, rvec.detach(), t.detach()) < 0.5 * rmse0


def test_end_to_end_z_gradient_misses_three_pose_dofs() -> None:
    """The paper release's z-buffer gradient gives the CSD loss no gradient for t_x, t_y and
    the rotation about the optical axis; the warp gradient reaches them."""
    dtype = torch.float64
    world, _, rvec_gt, t_gt, K, size = _scene(dtype)
    true_depth = dro.render_depth(world, dro.axis_angle_to_matrix(rvec_gt), t_gt, K, size)
    latents = torch.zeros(1, 4, 12, 16, dtype=dtype)
    ab = sd_alphas_cumprod(dtype)
    prior = DepthPreferringPrior(latents, ab, true_depth)
    csd = dro.ControlSideScoreDistillation(
        prior, ab, weighting="uniform", depth_to_control=prior.depth_to_control
    )
    grads = {}
    for mode in ("z", "warp"):
        rvec = (rvec_gt + 0.02).requires_grad_()
        t = (t_gt + 0.05).requires_grad_()
        R = dro.axis_angle_to_matrix(rvec)
        # rotation about the camera's optical axis: perturb R on the left, measure there
        w_cam = torch.zeros(1, 3, dtype=dtype, requires_grad=True)
        depth = dro.render_depth(
            world, dro.axis_angle_to_matrix(w_cam) @ R, t, K, size, gradient=mode
        )
        csd(latents, depth).loss.backward()
        grads[mode] = (w_cam.grad[0, 2], t.grad[0, 0], t.grad[0, 1])
    assert all(float(g) == 0.0 for g in grads["z"])
    assert all(float(g) != 0.0 for g in grads["warp"])
