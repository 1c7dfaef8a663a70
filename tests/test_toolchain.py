"""The layers in PyTorch 2's toolchain: torch.compile, torch.func, double backward,
autocast, host synchronisations and deterministic adjoints (docs/compile.rst).

Compiling the densification or the circle kernel takes 15-60 s on a CPU, so those checks
(compiled against eager at realistic sizes, inductor and ``aot_eager``) run only with
``DIFFREG_OPS_COMPILE_TESTS=1``; the layers that compile within seconds are checked always.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch.func import grad, jacfwd, jacrev, vmap

import diffreg_ops as dro
from diffreg_ops import _morphology as mo

from .helpers import count_syncs

F64 = torch.float64
heavy_compile = pytest.mark.skipif(
    os.environ.get("DIFFREG_OPS_COMPILE_TESTS") != "1",
    reason="compiles for 15-60 s; DIFFREG_OPS_COMPILE_TESTS=1 runs it",
)


@pytest.fixture(autouse=True, scope="module")
def _fresh_dynamo() -> Any:
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


# ---------------------------------------------------------------- problems


def _circle_problem(B: int = 2, M: int = 300, N: int = 200, seed: int = 0) -> tuple[Any, ...]:
    g = torch.Generator().manual_seed(seed)
    d = torch.rand(B, M, N, generator=g, dtype=F64) * 2
    pos = torch.rand(B, M, N, generator=g) < 0.01  # many rows without a positive
    neg = (torch.rand(B, M, N, generator=g) < 0.5) & ~pos
    return d, pos, neg


def _fine_problem(B: int = 2, M: int = 300, N: int = 200, C: int = 16) -> tuple[Any, ...]:
    """Pixels on the integer grid and points back-projected from them (with noise): the
    masks' distances land near the radii, where a rounding difference flips a pair."""
    g = torch.Generator().manual_seed(1)
    H, W = 120, 160
    idx = torch.stack([torch.randperm(H * W, generator=g)[:M] for _ in range(B)])
    pix = torch.stack([idx % W, idx // W], -1).to(F64)
    depth = 1 + 2 * torch.rand(B, M, generator=g, dtype=F64)
    depth[:, ::9] = 0.0  # pixels without depth
    K = torch.tensor([[100.0, 0, 79.5], [0, 100, 59.5], [0, 0, 1]], dtype=F64)
    R = dro.axis_angle_to_matrix(0.1 * torch.randn(B, 3, generator=g, dtype=F64))
    t = 0.1 * torch.randn(B, 3, generator=g, dtype=F64)
    noise = 0.02 * torch.randn(B, N, 3, generator=g, dtype=F64)
    cam = dro.backproject_pixels(pix[:, :N], depth[:, :N].clamp_min(1.0), K) + noise
    pts = dro.transform_points(cam - t[:, None], R.transpose(-1, -2), torch.zeros_like(t))
    f2 = torch.randn(B, M, C, generator=g, dtype=F64)
    f3 = torch.randn(B, N, C, generator=g, dtype=F64)
    return f2, f3, pix, depth, pts, K, R, t


def _scene(dtype: torch.dtype = F64, B: int = 1, N: int = 3000) -> tuple[Any, ...]:
    g = torch.Generator().manual_seed(2)
    wall = torch.rand(B, N, 3, generator=g, dtype=dtype) * torch.tensor([3.0, 2.0, 0.6])
    pts = wall - torch.tensor([1.5, 1.0, -3.0], dtype=dtype)
    K = torch.tensor([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]], dtype=dtype)
    R = dro.axis_angle_to_matrix(torch.tensor([[0.02, -0.01, 0.03]], dtype=dtype)).expand(B, 3, 3)
    t = torch.tensor([[0.05, 0.0, 0.1]], dtype=dtype).expand(B, 3).contiguous()
    return pts, R, t, K


def _sparse(dtype: torch.dtype = F64, B: int = 2, H: int = 12, W: int = 14) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    sp = torch.zeros(B, 1, H, W, dtype=dtype)
    sp[:, :, ::3, ::3] = 1 + 4 * torch.rand(B, 1, (H + 2) // 3, (W + 2) // 3, generator=g)
    sp[:, :, 1, 1] = 20.0  # a medium and a far bin for the multiscale variant
    sp[:, :, H // 2, 4] = 40.0
    return sp


# ---------------------------------------------------------------- torch.compile (inductor)


def _value_and_grad(fn: Callable[..., torch.Tensor], argnum: int) -> Callable[..., Any]:
    def run(*args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        args = list(args)
        x = args[argnum] = args[argnum].detach().requires_grad_(True)
        out = fn(*args)
        (g,) = torch.autograd.grad((out * out).sum(), x)
        return out.detach(), g

    return run


@pytest.fixture(scope="module")
def compiled_circle() -> Callable[..., Any]:
    return torch.compile(_value_and_grad(lambda d, p, n: dro.circle_loss(d, p, n), 0))


@heavy_compile
@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_strict_circle_loss_equals_eager_at_realistic_size(compiled_circle, seed):
    d, pos, neg = _circle_problem(seed=seed)
    eager = _value_and_grad(lambda d, p, n: dro.circle_loss(d, p, n), 0)(d, pos, neg)
    for c, e in zip(compiled_circle(d, pos, neg), eager, strict=True):
        assert _rel(c, e) < 1e-6


@heavy_compile
def test_compiled_fine_and_coarse_circle_losses_equal_eager() -> None:
    f2, f3, pix, depth, pts, K, R, t = _fine_problem()
    fine = _value_and_grad(dro.fine_circle_loss, 0)
    args = (f2, f3, pix, depth, pts, K, R, t)
    for c, e in zip(torch.compile(fine)(*args), fine(*args), strict=True):
        assert _rel(c, e) < 1e-6
    g = torch.Generator().manual_seed(4)
    o2 = torch.rand(f2.shape[0], f2.shape[1], f3.shape[1], generator=g, dtype=F64) ** 4
    o3 = (o2 + 0.1 * torch.rand(o2.shape, generator=g, dtype=F64)).clamp(0, 1)
    coarse = _value_and_grad(dro.coarse_circle_loss, 0)
    for c, e in zip(torch.compile(coarse)(f2, f3, o2, o3), coarse(f2, f3, o2, o3), strict=True):
        assert _rel(c, e) < 1e-6


class _UserModel(torch.nn.Module):
    """A user's model around the layers: a renderer and a loss on its output."""

    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__()
        self.renderer = dro.DepthRenderer(size)
        self.scale = torch.nn.Parameter(torch.tensor(1.0, dtype=F64))

    def forward(self, pts, R, t, K):
        return self.renderer(pts * self.scale, R, t, K)


@heavy_compile
def test_compiled_render_depth_in_a_module_equals_eager_forward_and_backward() -> None:
    pts, R, t, K = _scene()
    model = _UserModel((48, 64))

    def step(m, pts, t):
        t = t.detach().requires_grad_(True)
        depth = m(pts, R, t, K)
        loss = (depth * depth).mean()
        g_t, g_s = torch.autograd.grad(loss, (t, m.scale))
        return depth.detach(), g_t, g_s

    compiled = torch.compile(step)
    for c, e in zip(compiled(model, pts, t), step(model, pts, t), strict=True):
        assert _rel(c, e) < 1e-6


# ---------------------------------------------------------------- torch.compile (tracing)


def _aot(fn: Callable[..., Any]) -> Callable[..., Any]:
    return torch.compile(fn, backend="aot_eager")


def _traced_case(name: str) -> tuple[Callable[..., Any], tuple[torch.Tensor, ...]]:
    sp = _sparse()
    pts, R, t, K = _scene(N=300)
    if name == "multiscale":
        return _value_and_grad(dro.densify_depth_multiscale, 0), (sp,)
    if name in ("freereg", "ip_basic", "diff2i2p"):
        return _value_and_grad(lambda x: dro.densify_depth(x, preset=name), 0), (sp,)
    if name == "project_depth":
        return _value_and_grad(lambda p: dro.project_depth(p, R, t, K, (48, 64)), 0), (pts,)
    if name == "camera":

        def cam(p):
            uv, z = dro.project_points(p, K, R, t)
            back = dro.backproject_pixels(uv, z, K, R, t)
            return back + dro.matrix_to_axis_angle(dro.axis_angle_to_matrix(p[:, :5]))[:, :1]

        return _value_and_grad(cam, 0), (pts,)
    uv, z = dro.project_points(pts, K, R, t)
    fn = _value_and_grad(lambda o: dro.offset_loss(pts, o, uv, z, K, R, t), 0)
    return fn, (0.01 * torch.ones_like(pts),)


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("freereg", marks=heavy_compile),
        pytest.param("ip_basic", marks=heavy_compile),
        pytest.param("diff2i2p", marks=heavy_compile),
        pytest.param("multiscale", marks=heavy_compile),
        "project_depth",
        "camera",
        "offset",
    ],
)
def test_layers_trace_under_compile_and_equal_eager(name: str) -> None:
    fn, args = _traced_case(name)
    compiled = torch.compile(fn, backend="aot_eager")
    for c, e in zip(compiled(*args), fn(*args), strict=True):
        assert _rel(c, e) < 1e-12


# ---------------------------------------------------------------- torch.func


def _jacobian(f: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    return torch.autograd.functional.jacobian(f, x)


DENSIFIERS = {
    "freereg": lambda x: dro.densify_depth(x),
    "ip_basic": lambda x: dro.densify_depth(x, preset="ip_basic"),
    "diff2i2p": lambda x: dro.densify_depth(x, preset="diff2i2p"),
    "multiscale": lambda x: dro.densify_depth_multiscale(x),
}


@pytest.mark.parametrize("name", list(DENSIFIERS))
def test_densify_under_torch_func(name: str) -> None:
    f = DENSIFIERS[name]
    sp = _sparse()
    ref = _jacobian(f, sp)
    torch.testing.assert_close(jacrev(f)(sp), ref, rtol=1e-12, atol=1e-12)
    g = grad(lambda x: (f(x) ** 2).sum())(sp)
    torch.testing.assert_close(g, torch.einsum("bchw,bchwBCHW->BCHW", 2 * f(sp), ref))
    batch = torch.stack([sp, 1.5 * sp, 0.5 * sp])
    torch.testing.assert_close(vmap(f)(batch), torch.stack([f(x) for x in batch]))


def test_densify_jacfwd_is_a_clear_error() -> None:
    with pytest.raises(NotImplementedError, match="jvp"):
        jacfwd(DENSIFIERS["freereg"])(_sparse())


@pytest.mark.parametrize("name", ["render_depth", "project_depth"])
def test_render_under_torch_func(name: str) -> None:
    pts, R, t, K = _scene(N=300)
    layer = dro.render_depth if name == "render_depth" else dro.project_depth
    size = (12, 14)
    K = K.clone()
    K[:2, 2] = torch.tensor([6.5, 5.5], dtype=F64)
    K[0, 0] = K[1, 1] = 10.0
    f = lambda t: layer(pts, R, t, K, size)
    torch.testing.assert_close(jacrev(f)(t), _jacobian(f, t), rtol=1e-12, atol=1e-12)
    fp = lambda p: layer(p, R, t, K, size)
    torch.testing.assert_close(jacrev(fp)(pts), _jacobian(fp, pts), rtol=1e-12, atol=1e-12)
    ts = t + 0.02 * torch.randn(3, *t.shape, dtype=F64)
    torch.testing.assert_close(vmap(f)(ts), torch.stack([f(x) for x in ts]))


@pytest.mark.parametrize("transform", ["grad", "jacrev", "jacfwd", "hessian", "vmap"])
def test_circle_loss_under_torch_func(transform: str) -> None:
    d, pos, neg = _circle_problem(2, 7, 6)
    f = lambda d: dro.circle_loss(d, pos, neg)
    if transform == "vmap":
        batch = torch.stack([d, 0.5 * d])
        got = vmap(lambda d: dro.circle_loss(d, pos, neg, reduction="none"))(batch)
        ref = torch.stack([dro.circle_loss(x, pos, neg, reduction="none") for x in batch])
        torch.testing.assert_close(got, ref)
        return
    if transform == "hessian":
        got, ref = torch.func.hessian(f)(d), torch.autograd.functional.hessian(f, d)
    else:
        got, ref = (
            {"grad": grad, "jacrev": jacrev, "jacfwd": jacfwd}[transform](f)(d),
            _jacobian(f, d),
        )
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------- double backward


def test_gradgradcheck_of_the_selections_and_the_zbuffer() -> None:
    sp = _sparse(H=7, W=8)
    where = sp > 0

    def on_measurements(f: Callable[[torch.Tensor], torch.Tensor]) -> Callable[..., Any]:
        # perturb the measurements only: the finite differences must not make empty
        # pixels negative
        return lambda v: f(torch.zeros_like(sp).masked_scatter(where, v))

    values = sp[where].clone().requires_grad_(True)
    for preset in ("freereg", "diff2i2p"):
        fn = on_measurements(lambda x, p=preset: dro.densify_depth(x, preset=p))
        assert torch.autograd.gradgradcheck(fn, (values,))
    multiscale = on_measurements(lambda x: dro.densify_depth_multiscale(x, blur="gaussian"))
    assert torch.autograd.gradgradcheck(multiscale, (values,))
    pts, R, t, K = _scene(N=40)
    K = torch.tensor([[4.0, 0, 3.5], [0, 4, 2.5], [0, 0, 1]], dtype=F64)
    args = (pts.clone().requires_grad_(), R.clone().requires_grad_(), t.clone().requires_grad_())
    assert torch.autograd.gradgradcheck(lambda p, R, t: dro.project_depth(p, R, t, K, (6, 8)), args)
    # (the circle losses' stop-gradient weights defeat finite differences: their double
    # backward is checked against the plain-autograd restatement in test_losses.py)


def _second_derivative(out: torch.Tensor, x: torch.Tensor) -> None:
    (g,) = torch.autograd.grad((out * out).sum(), x, create_graph=True)
    torch.autograd.grad(g.sum(), x)


def test_first_order_gradients_name_the_layer_when_differentiated_twice() -> None:
    pts, R, t, K = _scene(N=300)
    t = t.clone().requires_grad_(True)
    with pytest.raises(RuntimeError, match=r"double backward through render_depth"):
        _second_derivative(dro.render_depth(pts, R, t, K, (24, 32)), t)
    sp = _sparse().requires_grad_(True)
    with pytest.raises(RuntimeError, match="double backward through the bilateral blur"):
        _second_derivative(dro.densify_depth(sp, preset="ip_basic"), sp)
    # one create_graph=True pass alone (a gradient penalty elsewhere) is fine
    (g,) = torch.autograd.grad(dro.render_depth(pts, R, t, K, (24, 32)).sum(), t, create_graph=True)
    torch.testing.assert_close(
        g, torch.autograd.grad(dro.render_depth(pts, R, t, K, (24, 32)).sum(), t)[0]
    )


# ---------------------------------------------------------------- autocast


def _autocast_case(name: str) -> tuple[Callable[..., torch.Tensor], tuple[torch.Tensor, ...]]:
    pts, R, t, K = _scene(torch.float32)
    uv, z = dro.project_points(pts, K, R, t)
    if name == "project_depth":
        return lambda p, t: dro.project_depth(p, R, t, K, (48, 64)), (pts, t)
    if name == "render_depth":
        return lambda p, t: dro.render_depth(p, R, t, K, (48, 64)), (pts, t)
    if name == "densify":
        sp = dro.project_depth(pts, R, t, K, (48, 64))
        return lambda x: dro.densify_depth(x, preset="ip_basic"), (sp,)
    if name == "backproject_pixels":
        return lambda uv, z, t: dro.backproject_pixels(uv, z, K, R, t), (uv, z, t)
    if name == "offset_loss":
        return lambda o, p: dro.offset_loss(p, o, uv, z, K, R, t), (0.01 * pts, pts + 0.01)
    g = torch.Generator().manual_seed(5)
    f2, f3 = torch.randn(2, 60, 16, generator=g), torch.randn(2, 50, 16, generator=g)
    o = torch.rand(2, 60, 50, generator=g) ** 2
    return lambda a, b: dro.coarse_circle_loss(a, b, o, o), (f2, f3)


@pytest.mark.parametrize(
    "name",
    ["project_depth", "render_depth", "densify", "backproject_pixels", "offset_loss", "coarse"],
)
def test_bf16_autocast_keeps_float32(name: str) -> None:
    """Under autocast the geometric layers and the losses compute in float32 and return
    float32: equal to the float32 result, value and gradient."""
    fn, args = _autocast_case(name)
    ref_args = [a.detach().clone().requires_grad_(True) for a in args]
    amp_args = [a.detach().clone().requires_grad_(True) for a in args]
    ref = fn(*ref_args)
    (ref * ref).sum().backward()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = fn(*amp_args)
    (out * out).sum().backward()  # outside the region, as torch's AMP recipe has it
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)
    for a, b in zip(amp_args, ref_args, strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_depths_keep_their_pixels(dtype: torch.dtype) -> None:
    """The z-buffer places half-precision points exactly as float32 places the same
    (rounded) points, and densification computes in float32."""
    pts, R, t, K = _scene(torch.float32)
    pts, R, t, K = (v.to(dtype) for v in (pts, R, t, K))
    depth = dro.project_depth(pts, R, t, K, (48, 64))
    ref = dro.project_depth(*(v.float() for v in (pts, R, t, K)), (48, 64))
    assert depth.dtype == dtype
    assert torch.equal(depth > 0, ref > 0)
    torch.testing.assert_close(depth, ref.to(dtype), rtol=0, atol=0)
    dense = dro.densify_depth(depth)
    assert dense.dtype == dtype
    torch.testing.assert_close(dense, dro.densify_depth(depth.float()).to(dtype), rtol=0, atol=0)


# ---------------------------------------------------------------- host synchronisations


def _syncs(fn: Callable[[], torch.Tensor]) -> tuple[int, int]:
    fn()  # warm the host-side caches (thresholds rounded to the dtype)
    with count_syncs() as fwd:
        out = fn()
    with count_syncs() as bwd:
        out.float().sum().backward()
    return sum(fwd.values()), sum(bwd.values())


def _sync_cases(N: int, B: int) -> dict[str, tuple[Callable[[], torch.Tensor], tuple[int, int]]]:
    pts, R, t, K = _scene(torch.float32, B=B, N=N)
    pts, t = pts.requires_grad_(True), t.clone().requires_grad_(True)
    sp = dro.project_depth(pts, R, t, K, (48, 64)).detach().requires_grad_(True)
    uv, z = (v.detach() for v in dro.project_points(pts, K, R, t))
    d, pos, neg = _circle_problem(B, 30, 20)
    d = d.float().requires_grad_(True)
    f2 = torch.randn(B, 30, 8, requires_grad=True)
    f3 = torch.randn(B, 20, 8)
    return {  # the documented counts (docs/compile.rst): (forward, backward)
        "project_depth": (lambda: dro.project_depth(pts, R, t, K, (48, 64)), (0, 0)),
        "render_depth": (lambda: dro.render_depth(pts, R, t, K, (48, 64)), (1, 0)),
        "densify_depth": (lambda: dro.densify_depth(sp, preset="ip_basic"), (1, 0)),
        "circle_loss": (lambda: dro.circle_loss(d, pos, neg), (0, 0)),
        "fine_circle_loss": (
            lambda: dro.fine_circle_loss(f2, f3, uv[:, :30], z[:, :30], pts[:, :20], K, R, t),
            (0, 0),
        ),
        "offset_loss": (
            lambda: dro.offset_loss(pts[:, :30], pts[:, :30], uv[:, :30], z[:, :30], K, R, t),
            (0, 0),
        ),
        "backproject_pixels": (lambda: dro.backproject_pixels(uv, z, K, R, t), (0, 0)),
    }


@pytest.mark.parametrize("size", [(300, 1), (3000, 2)], ids=["small", "large"])
def test_host_synchronisations_per_call(size: tuple[int, int]) -> None:
    """The counts do not grow with N or B (on CUDA each would be a device sync)."""
    for name, (fn, expected) in _sync_cases(*size).items():
        assert _syncs(fn) == expected, name


# ---------------------------------------------------------------- deterministic adjoints


@pytest.mark.parametrize(("H", "W", "r"), [(7, 9, 2), (3, 3, 2), (5, 4, 3), (2, 2, 1)])
def test_reflect_fold_equals_the_padding_adjoint(H: int, W: int, r: int) -> None:
    """The scatter-free fold equals ``reflection_pad2d_backward`` (nondeterministic on
    CUDA), to round-off."""
    x = torch.randn(2, H, W, dtype=F64)
    g = torch.randn(2, H + 2 * r, W + 2 * r, dtype=F64)
    ref = torch.ops.aten.reflection_pad2d_backward(g[:, None], x[:, None], [r] * 4)[:, 0]
    torch.testing.assert_close(mo.fold_reflect101(g, x, r), ref, rtol=1e-15, atol=1e-15)


def test_area_resize_is_the_adaptive_average() -> None:
    from diffreg_ops.csd import _resize

    x = torch.randn(2, 3, 16, 24, dtype=F64)
    ref = torch.nn.functional.adaptive_avg_pool2d(x, (2, 3))
    torch.testing.assert_close(_resize(x, (2, 3)), ref, rtol=1e-15, atol=1e-15)


# ---------------------------------------------------------------- score distillation


def _csd_problem() -> tuple[Any, ...]:
    g = torch.Generator().manual_seed(6)
    latents = torch.randn(2, 4, 6, 5, generator=g, dtype=F64)
    depth = 1 + 4 * torch.rand(2, 1, 6, 5, generator=g, dtype=F64)
    ab = torch.linspace(0.99, 0.01, 1000, dtype=F64)
    w = torch.randn(4, 3, generator=g, dtype=F64)

    def prior(z_t, t, control):  # differentiable in the control image, attention-free
        return torch.tanh(z_t + torch.einsum("cd,bdhw->bchw", w, control))

    return latents, depth, prior, ab


def _csd(depth: torch.Tensor, jacobian: str = "skip") -> torch.Tensor:
    latents, _, prior, ab = _csd_problem()
    gen = torch.Generator().manual_seed(7)
    return dro.control_side_score_distillation(
        latents, depth, prior, ab, generator=gen, depth_to_control=_control, jacobian=jacobian
    ).loss


def _control(depth: torch.Tensor) -> torch.Tensor:
    return dro.depth_control_image(depth)


def test_csd_under_torch_func() -> None:
    depth = _csd_problem()[1]
    torch.testing.assert_close(grad(_csd)(depth), torch.func.vjp(_csd, depth)[1](torch.ones(()))[0])
    d = depth.clone().requires_grad_(True)
    _csd(d).backward()
    torch.testing.assert_close(grad(_csd)(depth), d.grad)
    with pytest.raises(RuntimeError, match='jacobian="full" does not run under torch.func'):
        grad(lambda d: _csd(d, "full"))(depth)


@heavy_compile
@pytest.mark.parametrize("jacobian", ["skip", "full"])
def test_compiled_csd_equals_eager(jacobian: str) -> None:
    fn = _value_and_grad(lambda d: _csd(d, jacobian), 0)
    depth = _csd_problem()[1]
    for c, e in zip(torch.compile(fn)(depth), fn(depth), strict=True):
        assert _rel(c, e) < 1e-6
