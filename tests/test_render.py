"""Tests of depth projection and rendering (diffreg_ops.render)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffreg_ops as dro
from diffreg_ops import render as rd

from .helpers import gradcheck

K0 = torch.tensor([[20.0, 0.3, 11.5], [0.0, 19.0, 8.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
SIZE = (18, 24)


def _cloud(B: int, N: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([1.2, 0.9, 1.5], dtype=dtype)
    return torch.randn(B, N, 3, generator=g, dtype=dtype) * scale + torch.tensor(
        [0.0, 0.0, 3.0], dtype=dtype
    )


def _pose(
    B: int, seed: int, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = dro.axis_angle_to_matrix(torch.randn(B, 3, generator=g, dtype=dtype) * 0.15)
    return R, torch.randn(B, 3, generator=g, dtype=dtype) * 0.1


def zbuffer_loop(
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    size: tuple[int, int],
    near: float = 1e-3,
    far: float = math.inf,
) -> torch.Tensor:
    """Per-point loop reference: round to the nearest pixel, keep the nearest point."""
    H, W = size
    x = dro.transform_points(points, R, t)
    uv, z = dro.project_points(x, K.to(points.dtype))
    out = torch.zeros(points.shape[0], 1, H, W, dtype=points.dtype)
    for b in range(points.shape[0]):
        for i in range(points.shape[1]):
            zi = float(z[b, i])
            if not (near < zi < far):
                continue
            c, r = math.floor(float(uv[b, i, 0]) + 0.5), math.floor(float(uv[b, i, 1]) + 0.5)
            if 0 <= c < W and 0 <= r < H and (out[b, 0, r, c] == 0 or zi < out[b, 0, r, c]):
                out[b, 0, r, c] = zi
    return out


# ---------------------------------------------------------------- project_depth


@pytest.mark.parametrize("far", [None, 3.5])
def test_zbuffer_equals_a_per_point_loop(dtype: torch.dtype, far: float | None) -> None:
    pts = _cloud(2, 600, seed=0, dtype=dtype)
    R, t = _pose(2, seed=1, dtype=dtype)
    K = K0.to(dtype)
    ours = dro.project_depth(pts, R, t, K, SIZE, far=far)
    ref = zbuffer_loop(pts, R, t, K, SIZE, far=math.inf if far is None else far)
    assert ours.shape == (2, 1, *SIZE) and ours.dtype == dtype
    torch.testing.assert_close(ours, ref, rtol=1e-6 if dtype == torch.float32 else 1e-14, atol=0)
    assert torch.equal(ours > 0, ref > 0)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**20), N=st.integers(1, 300), H=st.integers(1, 12), W=st.integers(1, 12)
)
def test_zbuffer_equals_a_per_point_loop_on_any_size(seed: int, N: int, H: int, W: int) -> None:
    pts = _cloud(1, N, seed)
    R, t = _pose(1, seed + 1)
    K = torch.tensor([[8.0, 0, W / 2 - 0.5], [0, 8.0, H / 2 - 0.5], [0, 0, 1]], dtype=torch.float64)
    ours = dro.project_depth(pts, R, t, K, (H, W))
    ref = zbuffer_loop(pts, R, t, K, (H, W))
    torch.testing.assert_close(ours, ref, rtol=1e-14, atol=0)


def test_rounds_to_the_nearest_pixel_centre() -> None:
    K = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]], dtype=torch.float64)
    # camera-frame points at z = 1: pixel (u, v) = (x, y)
    uv = torch.tensor([[2.49, 1.0], [3.5, 2.0], [0.0, -0.5], [-0.51, 0.0], [4.49, 3.49]])
    pts = torch.cat([uv, torch.ones(5, 1)], -1).to(torch.float64)[None]
    d = dro.project_depth(
        pts,
        torch.eye(3, dtype=torch.float64)[None],
        torch.zeros(1, 3, dtype=torch.float64),
        K,
        (4, 5),
    )
    assert d[0, 0, 1, 2] == 1 and d[0, 0, 2, 4] == 1 and d[0, 0, 0, 0] == 1 and d[0, 0, 3, 4] == 1
    assert int((d > 0).sum()) == 4  # (-0.51, 0) rounds to column -1: outside


def test_nothing_visible_gives_zeros_and_no_gradient() -> None:
    pts = _cloud(2, 100, seed=2)
    pts[..., 2] = -pts[..., 2].abs() - 0.1  # all behind the camera
    pts.requires_grad_()
    R, t = _pose(2, seed=3)
    R = R.clone().requires_grad_()
    d = dro.project_depth(pts, R, t, K0, SIZE)
    assert torch.equal(d, torch.zeros_like(d))
    d.sum().backward()
    assert pts.grad is not None and R.grad is not None
    assert torch.equal(pts.grad, torch.zeros_like(pts)) and torch.equal(R.grad, torch.zeros_like(R))


def test_points_behind_near_beyond_far_or_not_finite_are_ignored() -> None:
    K = torch.tensor([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]], dtype=torch.float64)
    eye, z0 = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64)
    front = torch.tensor([[[0.0, 0.0, 2.0]]], dtype=torch.float64)
    others = torch.tensor(
        [
            [
                [0.0, 0.0, -2.0],
                [0.0, 0.0, 1e-4],
                [0.0, 0.0, 50.0],
                [math.nan, 0, 1],
                [0, math.inf, 1],
            ]
        ],
        dtype=torch.float64,
    )
    d = dro.project_depth(torch.cat([front, others], 1), eye, z0, K, (10, 10), far=10.0)
    assert d[0, 0, 4, 4] == 0 and d[0, 0, 5, 5] == 2.0 and int((d > 0).sum()) == 1


def test_ties_have_a_single_winner() -> None:
    pts = _cloud(1, 50, seed=4)
    pts = torch.cat([pts, pts], 1).requires_grad_()  # every point twice
    R, t = _pose(1, seed=5)
    d = dro.project_depth(pts, R, t, K0, SIZE)
    d.sum().backward()
    assert pts.grad is not None
    gz = pts.grad @ R[0, 2]  # d(sum)/dz per point, since dz/dp = R[2]
    torch.testing.assert_close(gz.sum(), (d > 0).sum().to(gz.dtype))
    assert torch.all((gz == 0) | (gz.sub(1).abs() < 1e-12))


def test_project_depth_gradcheck() -> None:
    pts = _cloud(2, 40, seed=6)
    R, t = _pose(2, seed=7)
    assert gradcheck(lambda p, R, t: dro.project_depth(p, R, t, K0, SIZE), (pts, R, t))


def test_project_depth_gradient_is_through_z_only() -> None:
    pts = _cloud(1, 300, seed=8)
    R, t = _pose(1, seed=9)
    t = t.clone().requires_grad_()
    dro.project_depth(pts, R, t, K0, SIZE).sum().backward()
    assert t.grad is not None
    assert t.grad[0, 0] == 0 and t.grad[0, 1] == 0 and t.grad[0, 2] > 0


def test_project_depth_batched_equals_per_image() -> None:
    pts = _cloud(3, 200, seed=10)
    R, t = _pose(3, seed=11)
    d = dro.project_depth(pts, R, t, K0, SIZE)
    for b in range(3):
        assert torch.equal(
            d[b : b + 1], dro.project_depth(pts[b : b + 1], R[b : b + 1], t[b : b + 1], K0, SIZE)
        )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image_size": (0, 5)}, "image_size"),
        ({"image_size": (5,)}, "image_size"),
        ({"image_size": (5.0, 5)}, "image_size"),
        ({"near": -1.0}, "near"),
        ({"near": math.nan}, "near"),
        ({"far": 1e-4}, "far"),
    ],
)
def test_project_depth_bad_options(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"image_size": SIZE}
    args.update(kwargs)
    pts = _cloud(1, 5, seed=0)
    R, t = _pose(1, seed=0)
    size = args.pop("image_size")
    with pytest.raises(ValueError, match=match):
        dro.project_depth(pts, R, t, K0, size, **args)  # type: ignore[arg-type]


def test_project_depth_bad_shapes() -> None:
    pts = _cloud(2, 5, seed=0)
    R, t = _pose(2, seed=0)
    with pytest.raises(dro.ShapeError, match="points"):
        dro.project_depth(pts[0], R, t, K0, SIZE)
    with pytest.raises(dro.ShapeError, match="t"):
        dro.project_depth(pts, R, t[:1], K0, SIZE)
    with pytest.raises(ValueError, match="points"):
        dro.project_depth(pts.to(torch.int64), R, t, K0, SIZE)
    with pytest.raises(ValueError, match="K"):
        dro.project_depth(pts, R, t, K0.float(), SIZE)


# ---------------------------------------------------------------- render_depth


def room(spacing: float = 0.03, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A synthetic scene with depth edges: back wall, floor and two boxes (1, N, 3)."""
    planes = [
        ([-3.0, -2.0, 5.0], [6.0, 0, 0], [0, 3.2, 0]),  # back wall at z = 5
        ([-3.0, 1.2, 1.0], [6.0, 0, 0], [0, 0, 4.0]),  # floor at y = 1.2
        ([-1.2, -0.5, 2.5], [0.8, 0, 0], [0, 1.7, 0]),  # box A, front face
        ([-1.2, -0.5, 2.5], [0, 0, 0.6], [0, 1.7, 0]),  # box A, side face
        ([0.5, -1.0, 3.5], [0.8, 0, 0], [0, 1.0, 0]),  # box B, front face
    ]
    pts = []
    for o, u, v in planes:
        nu = max(2, int(torch.tensor(u).norm() / spacing))
        nv = max(2, int(torch.tensor(v).norm() / spacing))
        a, b = torch.meshgrid(
            torch.linspace(0, 1, nu, dtype=dtype),
            torch.linspace(0, 1, nv, dtype=dtype),
            indexing="ij",
        )
        p = torch.tensor(o, dtype=dtype) + a[..., None] * torch.tensor(u, dtype=dtype)
        pts.append((p + b[..., None] * torch.tensor(v, dtype=dtype)).reshape(-1, 3))
    return torch.cat(pts)[None]


K_ROOM = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]], dtype=torch.float64)
SIZE_ROOM = (96, 128)


def test_render_value_is_the_densified_zbuffer() -> None:
    pts = room()
    R, t = _pose(1, seed=12)
    sparse = dro.project_depth(pts, R, t, K_ROOM, SIZE_ROOM)
    for densify in (
        None,
        {"preset": "diff2i2p", "sigma": 0.8},
        dro.DepthDensifier(extrapolate=True),
    ):
        opts = (
            {} if densify is None else (densify if isinstance(densify, dict) else densify.options)
        )
        ref = dro.densify_depth(sparse, **opts)
        for gradient in ("warp", "z"):
            Rg, tg = R.clone().requires_grad_(), t.clone().requires_grad_()
            out = dro.render_depth(
                pts, Rg, tg, K_ROOM, SIZE_ROOM, densify=densify, gradient=gradient
            )
            assert torch.equal(out.detach(), ref)


def _camera_frame_pose(
    w: torch.Tensor, tau: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose (R0, t0) followed by the camera-frame increment (exp(w), tau)."""
    dR = dro.axis_angle_to_matrix(w)
    return dR @ R0, (dR @ t0[..., None])[..., 0] + tau


def _depth_loss(
    pts: torch.Tensor, R: torch.Tensor, t: torch.Tensor, target: torch.Tensor, gradient: str
) -> torch.Tensor:
    D = dro.render_depth(pts, R, t, K_ROOM, SIZE_ROOM, gradient=gradient)
    m = ((D > 0) & (target > 0)).to(D.dtype).detach()
    return ((D - target) ** 2 * m).sum() / m.sum()


@pytest.mark.parametrize(
    ("dof", "offset"),
    [(0, 1.0), (1, 1.0), (2, 1.0), (3, 0.03), (4, 0.03), (5, 0.03)],
    ids=["rx_1deg", "ry_1deg", "rz_1deg", "tx_3cm", "ty_3cm", "tz_3cm"],
)
def test_warp_gradient_sign_and_size_match_finite_differences(dof: int, offset: float) -> None:
    """Offset one camera-frame pose parameter (degrees / metres); the gradient of a depth
    loss points back to the true pose and is within a factor of 4 of a central difference."""
    pts = room()
    R0 = dro.axis_angle_to_matrix(torch.tensor([[0.02, -0.03, 0.01]], dtype=torch.float64))
    t0 = torch.tensor([[0.05, -0.02, 0.1]], dtype=torch.float64)
    target = dro.render_depth(pts, R0, t0, K_ROOM, SIZE_ROOM)
    delta = math.radians(offset) if dof < 3 else offset
    for sign in (1.0, -1.0):
        x = torch.zeros(1, 6, dtype=torch.float64)
        x[0, dof] = sign * delta
        x.requires_grad_()
        R, t = _camera_frame_pose(x[:, :3], x[:, 3:], R0, t0)
        (g,) = torch.autograd.grad(_depth_loss(pts, R, t, target, "warp"), x)
        h = delta / 2
        with torch.no_grad():
            e = torch.zeros(1, 6, dtype=torch.float64)
            e[0, dof] = h
            lp = _depth_loss(
                pts, *_camera_frame_pose((x + e)[:, :3], (x + e)[:, 3:], R0, t0), target, "warp"
            )
            lm = _depth_loss(
                pts, *_camera_frame_pose((x - e)[:, :3], (x - e)[:, 3:], R0, t0), target, "warp"
            )
        fd = float(lp - lm) / (2 * h)
        grad = float(g[0, dof])
        assert math.copysign(1.0, grad) == sign and math.copysign(1.0, fd) == sign
        assert 0.25 < grad / fd < 4.0


def test_z_gradient_is_zero_for_tx_ty_and_the_optical_axis() -> None:
    pts = room()
    R0, t0 = _pose(1, seed=13)
    target = dro.render_depth(pts, R0, t0, K_ROOM, SIZE_ROOM)
    x = torch.zeros(1, 6, dtype=torch.float64)
    x[0, 4] = x[0, 5] = 0.02  # off in t_y and t_z; at zero rotation increment
    x.requires_grad_()
    R, t = _camera_frame_pose(x[:, :3], x[:, 3:], R0, t0)
    (gz,) = torch.autograd.grad(_depth_loss(pts, R, t, target, "z"), x)
    assert gz[0, 2] == 0 and gz[0, 3] == 0 and gz[0, 4] == 0
    assert gz[0, 0] != 0 and gz[0, 5] != 0
    R, t = _camera_frame_pose(x[:, :3], x[:, 3:], R0, t0)
    (gw,) = torch.autograd.grad(_depth_loss(pts, R, t, target, "warp"), x)
    assert torch.all(gw != 0)


def test_warp_and_z_give_the_same_gradient_to_points() -> None:
    pts = room(spacing=0.06)
    R, t = _pose(1, seed=14)
    w = torch.randn(
        1, 1, *SIZE_ROOM, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    grads = []
    for gradient in ("warp", "z"):
        p = pts.clone().requires_grad_()
        Rg = R.clone().requires_grad_()
        (dro.render_depth(p, Rg, t, K_ROOM, SIZE_ROOM, gradient=gradient) * w).sum().backward()
        grads.append(p.grad)
    assert grads[0] is not None and grads[1] is not None
    torch.testing.assert_close(grads[0], grads[1])
    assert grads[0].abs().sum() > 0


def _gradient_reference(D: torch.Tensor, dim: int) -> torch.Tensor:
    """Central difference between valid neighbours, one-sided at the valid border."""
    valid = D > 0
    L = D.shape[dim]
    out = torch.zeros_like(D)
    for i in range(L):
        c = D.select(dim, i)
        nxt_ok = valid.select(dim, i + 1) if i + 1 < L else torch.zeros_like(valid.select(dim, i))
        prv_ok = valid.select(dim, i - 1) if i > 0 else torch.zeros_like(valid.select(dim, i))
        nxt = D.select(dim, i + 1) if i + 1 < L else torch.zeros_like(c)
        prv = D.select(dim, i - 1) if i > 0 else torch.zeros_like(c)
        both = (nxt - prv) / 2
        g = torch.where(
            nxt_ok & prv_ok, both, torch.where(nxt_ok, nxt - c, torch.where(prv_ok, c - prv, 0.0))
        )
        out.select(dim, i).copy_(torch.where(valid.select(dim, i), g, 0.0))
    return out


@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_warp_backward_is_the_first_order_warp(skew: float) -> None:
    """The closed-form backward equals autograd through the explicit first-order model
    D + [dR X + dt - X]_z + grad(D) . (pi(dR^T (X - dt)) - q) at dR = I, dt = 0."""
    pts = room(spacing=0.05)
    R, t = _pose(1, seed=15)
    K = K_ROOM.clone()
    K[0, 1], K[1, 1] = skew, 90.0
    D = dro.render_depth(pts, R, t, K, SIZE_ROOM)
    D[:, :, 40:50, 60:70] = 0  # a hole: its border uses one-sided differences
    H, W = D.shape[-2:]
    Du, Dv = _gradient_reference(D[:, 0], 2), _gradient_reference(D[:, 0], 1)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=D.dtype), torch.arange(W, dtype=D.dtype), indexing="ij"
    )
    q = torch.stack([u, v], -1)[None]
    valid = (D[:, 0] > 0).to(D.dtype)
    rays = dro.pixel_rays(q, K)
    X = D[:, 0, ..., None] * rays
    X_safe = torch.where(valid[..., None] > 0, X, rays)  # no 0/0 where nothing is seen
    wts = torch.randn(1, 1, H, W, generator=torch.Generator().manual_seed(1), dtype=D.dtype)

    dR = torch.eye(3, dtype=D.dtype)[None].requires_grad_()
    dt = torch.zeros(1, 3, dtype=D.dtype, requires_grad=True)
    moved = dro.transform_points(X, dR, dt)
    back = dro.transform_points(
        X_safe - dt[:, None, None], dR.transpose(-1, -2), torch.zeros_like(dt)
    )
    uv, _ = dro.project_points(back, K)
    flow = torch.where(valid[..., None] > 0, uv - q, 0.0)
    model = D[:, 0] + valid * (moved[..., 2] - X[..., 2] + Du * flow[..., 0] + Dv * flow[..., 1])
    ref_R, ref_t = torch.autograd.grad((model * wts[:, 0]).sum(), (dR, dt))

    dR2 = torch.eye(3, dtype=D.dtype)[None].requires_grad_()
    dt2 = torch.zeros(1, 3, dtype=D.dtype, requires_grad=True)
    out = rd._PoseWarp.apply(D, dR2, dt2, K[None])
    got_R, got_t = torch.autograd.grad((out * wts).sum(), (dR2, dt2))
    torch.testing.assert_close(got_R, ref_R)
    torch.testing.assert_close(got_t, ref_t)


def test_render_batched_equals_per_image() -> None:
    pts = room(spacing=0.06).expand(2, -1, -1).contiguous()
    R, t = _pose(2, seed=16)
    Rg, tg = R.clone().requires_grad_(), t.clone().requires_grad_()
    w = torch.randn(
        2, 1, *SIZE_ROOM, generator=torch.Generator().manual_seed(2), dtype=torch.float64
    )
    out = dro.render_depth(pts, Rg, tg, K_ROOM, SIZE_ROOM)
    (out * w).sum().backward()
    for b in range(2):
        Rb, tb = R[b : b + 1].clone().requires_grad_(), t[b : b + 1].clone().requires_grad_()
        ob = dro.render_depth(pts[b : b + 1], Rb, tb, K_ROOM, SIZE_ROOM)
        (ob * w[b : b + 1]).sum().backward()
        assert torch.equal(ob.detach(), out[b : b + 1].detach())
        assert (
            Rg.grad is not None
            and tg.grad is not None
            and Rb.grad is not None
            and tb.grad is not None
        )
        torch.testing.assert_close(Rg.grad[b : b + 1], Rb.grad)
        torch.testing.assert_close(tg.grad[b : b + 1], tb.grad)


def test_render_bad_options() -> None:
    pts = _cloud(1, 10, seed=0)
    R, t = _pose(1, seed=0)
    with pytest.raises(ValueError, match="warp"):
        dro.render_depth(pts, R, t, K0, SIZE, gradient="bicubic")
    with pytest.raises(ValueError, match="densify"):
        dro.render_depth(pts, R, t, K0, SIZE, densify="ip_basic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="valid keys"):
        dro.render_depth(pts, R, t, K0, SIZE, densify={"kernel_size": 5})
    with pytest.raises(ValueError, match="preset"):
        dro.render_depth(pts, R, t, K0, SIZE, densify={"preset": "multiscale"})
    with pytest.raises(ValueError, match="gradient"):
        dro.DepthRenderer(SIZE, gradient="none")
    with pytest.raises(ValueError, match="image_size"):
        dro.DepthRenderer((0, 1))


def test_renderer_module_equals_function() -> None:
    pts = room(spacing=0.06)
    R, t = _pose(1, seed=17)
    densifier = dro.DepthDensifier(preset="diff2i2p")
    m = dro.DepthRenderer(SIZE_ROOM, densify=densifier, gradient="z", far=4.5)
    ref = dro.render_depth(pts, R, t, K_ROOM, SIZE_ROOM, densify=densifier, gradient="z", far=4.5)
    assert torch.equal(m(pts, R, t, K_ROOM), ref)
    assert m.densifier is densifier and "gradient='z'" in repr(m)


def test_device_agrees_with_cpu(device: torch.device) -> None:
    pts = room(spacing=0.06)
    R, t = _pose(1, seed=18)
    ref = dro.render_depth(pts, R, t, K_ROOM, SIZE_ROOM)
    out = dro.render_depth(pts.to(device), R.to(device), t.to(device), K_ROOM.to(device), SIZE_ROOM)
    torch.testing.assert_close(out.cpu(), ref)
    Rg = R.clone().to(device).requires_grad_()
    dro.render_depth(
        pts.to(device), Rg, t.to(device), K_ROOM.to(device), SIZE_ROOM
    ).sum().backward()
    Rc = R.clone().requires_grad_()
    dro.render_depth(pts, Rc, t, K_ROOM, SIZE_ROOM).sum().backward()
    assert Rg.grad is not None and Rc.grad is not None
    torch.testing.assert_close(Rg.grad.cpu(), Rc.grad)
