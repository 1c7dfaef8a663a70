"""The library's main job, ``diffreg-ops demo``: image-to-point-cloud registration, end to end.

It renders synthetic image / point cloud pairs (:class:`~diffreg_ops.data.SyntheticPairs`,
scenes held out from training), registers them with the reference model's shipped
checkpoint (:func:`~diffreg_ops.models.load_pretrained`: coarse matching, a coarse pose by
:func:`~diffreg_ops.pnp_ransac` on the patch pairs, fine matching, DCT offsets, then
:func:`~diffreg_ops.pnp_ransac` seeded with that pose and :func:`~diffreg_ops.bpnp`
refinement; no 3-D fit: a config with the depth verification, ``reference_verified.toml``,
takes a rigid fit as the pose instead), prints IR / FMR / RR / RRE / RTE and the time, and
writes a picture like the paper's qualitative figure, one row per pair: the image and the
cloud side by side with the correspondences the pose was fitted to (the inliers of the fit;
green within 5 cm under the ground truth, red otherwise), and the cloud projected under the
predicted pose over the image. :func:`demo_figure` labels it for a reader who has not read
this: a heading that says what the model saw (RGB-D or RGB), a title over every panel, each
pair's RMSE, and a legend of the colours.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from .camera import project_points, transform_points

__all__ = [
    "DemoFigure",
    "FigureText",
    "demo_figure",
    "figure_scale",
    "qualitative_figure",
    "run_demo",
]

GREEN = (40, 220, 60)
RED = (230, 40, 40)
PANEL_TITLES = (
    "image",
    "point cloud, seen from its own frame",
    "cloud under the predicted pose, over the image",
)


def _project(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple:
    uv, z = project_points(transform_points(points[None], R[None], t[None]), K)
    return uv[0].numpy(), z[0].numpy()


def _splat(canvas: np.ndarray, uv: np.ndarray, z: np.ndarray, colours: np.ndarray) -> np.ndarray:
    h, w = canvas.shape[:2]
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    order = np.argsort(-z[ok])  # far first, so the nearest point wins
    canvas[vi[ok][order], ui[ok][order]] = colours[ok][order]
    return canvas


def qualitative_figure(
    image: torch.Tensor,
    points: torch.Tensor,
    K: torch.Tensor,
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    corr_points: torch.Tensor,
    corr_pixels: torch.Tensor,
    correct: torch.Tensor,
    scale: int = 3,
) -> np.ndarray:
    """The paper-style picture of one registration.

    Left: the image; middle: the cloud seen from its own frame (coloured by depth); lines
    join each correspondence (green when correct, red otherwise). Right: the image, dimmed,
    with the cloud projected under the predicted pose.

    Args:
        image: :math:`(3, H, W)` RGB in ``[0, 1]``.
        points: :math:`(N, 3)` the cloud.
        K: :math:`(3, 3)` intrinsics.
        R_pred: :math:`(3, 3)` predicted rotation.
        t_pred: :math:`(3,)` predicted translation.
        corr_points: :math:`(M, 3)` corresponding points.
        corr_pixels: :math:`(M, 2)` corresponding pixels.
        correct: :math:`(M,)` bool.
        scale: pixel upscaling of the figure.

    Returns:
        :math:`(s H, 3 s W, 3)` uint8 RGB.

    Raises:
        ValueError: a bad ``scale``.

    Example:
        >>> K = torch.tensor([[20.0, 0, 7.5], [0, 20, 5.5], [0, 0, 1]])
        >>> pts = torch.rand(50, 3) + torch.tensor([-0.5, -0.5, 2.0])
        >>> fig = qualitative_figure(torch.rand(3, 12, 16), pts, K, torch.eye(3), torch.zeros(3),
        ...     pts[:5], torch.rand(5, 2) * 10, torch.rand(5) > 0.5, scale=2)
        >>> fig.shape
        (24, 96, 3)
    """
    from PIL import Image, ImageDraw

    from .data import depth_colormap

    if scale < 1:
        raise ValueError(f"scale: expected >= 1, got {scale}")
    f = torch.float64
    img = image.detach().cpu().to(f).clamp(0, 1)
    h, w = img.shape[-2:]
    rgb = np.round(img.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    pts, Kd = points.detach().cpu().to(f), K.detach().cpu().to(f)
    eye, zero = torch.eye(3, dtype=f), torch.zeros(3, dtype=f)
    uv_c, z_c = _project(pts, Kd, eye, zero)
    zmax = float(np.percentile(z_c[z_c > 0], 98)) if (z_c > 0).any() else 1.0
    cloud = _splat(np.full((h, w, 3), 24, np.uint8), uv_c, z_c, depth_colormap(z_c, zmax))
    uv_p, z_p = _project(pts, Kd, R_pred.detach().cpu().to(f), t_pred.detach().cpu().to(f))
    over = _splat((rgb * 0.45).astype(np.uint8), uv_p, z_p, depth_colormap(z_p, zmax))
    panel = np.concatenate((rgb, cloud, over), axis=1)
    fig = Image.fromarray(panel).resize((3 * w * scale, h * scale), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(fig)
    cuv, _ = _project(corr_points.detach().cpu().to(f), Kd, eye, zero)
    pix = corr_pixels.detach().cpu().to(f).numpy()
    good = correct.detach().cpu().numpy()
    for k in np.argsort(good):  # red first, green on top
        a = ((pix[k, 0] + 0.5) * scale, (pix[k, 1] + 0.5) * scale)
        b = ((cuv[k, 0] + 0.5 + w) * scale, (cuv[k, 1] + 0.5) * scale)
        draw.line((a, b), fill=GREEN if good[k] else RED, width=1)
    return np.asarray(fig)


class FigureText(NamedTuple):
    """A text drawn into a :class:`DemoFigure`.

    Attributes:
        text: what it says.
        box: ``(left, top, right, bottom)`` pixels of the figure it covers.
    """

    text: str
    box: tuple[int, int, int, int]


class DemoFigure(NamedTuple):
    """The labelled demo figure.

    Attributes:
        image: :math:`(H', W', 3)` uint8 RGB.
        texts: every text drawn in it, top to bottom: the heading, per row the pair's
            caption and the three panel titles, then the legend.
    """

    image: np.ndarray
    texts: tuple[FigureText, ...]


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size only
        return ImageFont.load_default()


def demo_figure(
    rows: Sequence[np.ndarray],
    captions: Sequence[str],
    heading: str,
    font_size: int = 16,
) -> DemoFigure:
    """Label rows of :func:`qualitative_figure` panels: heading, titles, captions, legend.

    Each row gets a caption band (e.g. the pair's RMSE) and a title over each of its three
    panels (``PANEL_TITLES``); the figure starts with ``heading`` (e.g. what the model
    saw) and ends with a legend: what the green and the red lines are, and the depth
    colours of the cloud.

    Args:
        rows: :math:`(h, 3 w, 3)` uint8 panel rows of one size.
        captions: one per row.
        heading: the figure's first line.
        font_size: text height in pixels (smaller where a title would not fit its panel).

    Returns:
        :class:`DemoFigure`: the image, :math:`(H', 3 w, 3)`, and where each text is.

    Raises:
        ValueError: no rows, rows of different sizes, or a caption count that differs.

    Example:
        >>> row = np.zeros((60, 240, 3), np.uint8)
        >>> fig = demo_figure([row, row], ["pair 0", "pair 1"], "model input: RGB-D")
        >>> fig.image.shape[1], len(fig.texts) > 8
        (240, True)
    """
    from PIL import Image, ImageDraw

    from .data import depth_colormap

    if not rows:
        raise ValueError("rows: expected at least one panel row, got none")
    if len(captions) != len(rows):
        raise ValueError(f"captions: expected {len(rows)} (one per row), got {len(captions)}")
    shapes = {r.shape for r in rows}
    if len(shapes) != 1 or rows[0].ndim != 3 or rows[0].shape[2] != 3:
        raise ValueError(f"rows: expected (h, 3 w, 3) arrays of one shape, got {sorted(shapes)}")
    h, width = rows[0].shape[:2]
    panel = width // 3
    pad = 4
    font = _font(font_size)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    while font_size > 8 and max(probe.textlength(t, font=font) for t in PANEL_TITLES) > (
        panel - 2 * pad
    ):
        font_size -= 1
        font = _font(font_size)
    line = font_size + 8  # one band of text
    legend = 3 * line
    height = line + len(rows) * (2 * line + h) + legend
    fig = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(fig)
    texts: list[FigureText] = []

    def write(x: int, y: int, text: str) -> int:
        """Draw ``text`` with its top left at ``(x, y)``; returns its right edge."""
        draw.text((x, y), text, fill=(0, 0, 0), font=font)
        left, top, right, bottom = (int(v) for v in draw.textbbox((x, y), text, font=font))
        texts.append(FigureText(text, (left, top, right, bottom)))
        return right

    write(pad, pad, heading)
    y = line
    for row, caption in zip(rows, captions, strict=True):
        draw.rectangle((0, y, width - 1, y + line - 1), fill=(228, 228, 228))  # rows apart
        write(pad, y + pad, caption)
        for k, title in enumerate(PANEL_TITLES):
            write(k * panel + pad, y + line + pad, title)
        fig.paste(Image.fromarray(row), (0, y + 2 * line))
        y += 2 * line + h
    # legend: a swatch of each line colour, then the depth colours of the cloud
    x, yl = pad, y + pad
    for colour, text in (
        (GREEN, "a pixel-point match the pose was fitted to (an inlier), correct: within 5 cm"),
        (
            RED,
            "such a match off by more than 5 cm under the true pose, or at a pixel with no depth",
        ),
    ):
        mid = yl + font_size // 2 + 1
        draw.line(((x, mid), (x + 24, mid)), fill=colour, width=3)
        write(x + 30, yl, ("green: " if colour == GREEN else "red: ") + text)
        yl += line
    ramp = depth_colormap(np.linspace(0.0, 1.0, 96), 1.0).astype(np.uint8)
    right = write(x, yl, "cloud colour: depth, near")
    strip = np.repeat(ramp[None], font_size, axis=0)
    fig.paste(Image.fromarray(strip), (right + 6, yl + 2))
    write(right + 6 + ramp.shape[0] + 6, yl, "far")
    return DemoFigure(np.asarray(fig), tuple(texts))


def figure_scale(width: int) -> int:
    """The demo figure's upscaling of an image ``width`` pixels wide: panels at least 480
    pixels wide (3 at 160, 2 at 320)."""
    return max(1, -(-480 // width))


def run_demo(
    batch: int = 2,
    num_points: int | None = None,
    seed: int = 0,
    out: str | Path | None = "diffreg-demo.png",
    height: int | None = None,
    width: int | None = None,
) -> dict[str, float]:
    """Run the demo and print a short report; returns the figures it printed.

    Args:
        batch: synthetic pairs to register (one scene).
        num_points: points each cloud is subsampled to (``None``: the shipped config's,
            :func:`~diffreg_ops.models.train.shipped_data_config`).
        seed: the scene's seed (the training scenes used seed 0 and the held-out ones
            1000; the demo uses ``5000 + seed``, never seen in training).
        out: PNG of the first pair (``None``: none).
        height: image rows (multiple of 8; ``None``: the shipped config's).
        width: image columns (multiple of 8; ``None``: the shipped config's).

    Returns:
        ``ir``, ``fmr``, ``rr``, ``rre_deg``, ``rte_m`` (means over the pairs; RRE / RTE over
        the registered ones, NaN if none), ``converged`` (fraction), ``seconds``; with
        ``out``, also ``inliers_correct``: the share of the first pair's inliers
        (the correspondences drawn in the figure) within 5 cm.

    Raises:
        ValueError: bad sizes.
    """
    from .data import SyntheticPairs
    from .metrics import inlier_ratio, registration_rmse
    from .metrics import relative_rotation_error as rre_fn
    from .metrics import relative_translation_error as rte_fn
    from .models.train import PreparedPairs, load_pretrained, shipped_data_config

    if batch < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    if num_points is None or height is None or width is None:
        shipped = shipped_data_config()
        num_points = shipped.num_points if num_points is None else num_points
        height = shipped.height if height is None else height
        width = shipped.width if width is None else width
    t0 = time.perf_counter()
    data = PreparedPairs(
        SyntheticPairs(1, batch, 5000 + seed, height=height, width=width), num_points, seed=2
    )
    b = data.batch(list(range(batch)))
    t_data = time.perf_counter() - t0
    model = load_pretrained()
    t1 = time.perf_counter()
    rgbd = model.config.image_input == "rgbd"
    reg = model.register(
        b.image,
        b.points,
        b.K,
        b.depth if rgbd else None,
        generator=torch.Generator().manual_seed(seed),
    )
    t_reg = time.perf_counter() - t1
    u = (reg.pixels[..., 0] / 2).round().long()
    v = (reg.pixels[..., 1] / 2).round().long()
    pix_depth = b.depth[:, 0, ::2, ::2][torch.arange(batch)[:, None], v, u]
    ir = inlier_ratio(reg.points_3d, reg.pixels, pix_depth, b.K, b.R, b.t, threshold=0.05)
    rmse = registration_rmse(b.points, reg.R, reg.t, b.R, b.t)
    ok = rmse < 0.1
    rre, rte = rre_fn(reg.R, b.R), rte_fn(reg.t, b.t)
    nan = float("nan")
    res = {
        "ir": float(ir.mean()),
        "fmr": float((ir >= 0.1).double().mean()),
        "rr": float(ok.double().mean()),
        "rre_deg": float(rre[ok].mean()) if ok.any() else nan,
        "rte_m": float(rte[ok].mean()) if ok.any() else nan,
        "converged": float(reg.converged.double().mean()),
    }
    seen = "RGB-D: the image and its own depth map" if rgbd else "RGB: the image only"
    if out is not None:
        from PIL import Image

        from .camera import backproject_pixels

        cam = transform_points(reg.points_3d, b.R, b.t)
        target = backproject_pixels(reg.pixels, pix_depth, b.K)
        correct = ((cam - target).norm(dim=-1) < 0.05) & (pix_depth > 0)
        rows, captions = [], []
        for i in range(batch):
            used = reg.inliers[i]  # the correspondences the pose was fitted to
            share = float(correct[i][used].double().mean()) if used.any() else nan
            if i == 0:
                res["inliers_correct"] = share
            rows.append(
                qualitative_figure(
                    b.image[i],
                    b.points[i],
                    b.K[i],
                    reg.R[i],
                    reg.t[i],
                    reg.points_3d[i][used],
                    reg.pixels[i][used],
                    correct[i][used],
                    scale=figure_scale(width),
                )
            )
            verdict = "registered" if ok[i] else "not registered"
            captions.append(
                f"pair {i}: RMSE {100 * float(rmse[i]):.1f} cm ({verdict}: < 10 cm), "
                f"RRE {float(rre[i]):.2f} deg, RTE {100 * float(rte[i]):.1f} cm; "
                f"{int(used.sum())} inliers, {100 * share:.0f} % of them correct"
            )
        heading = f"diffreg-ops demo. The model saw {seen}, and the point cloud"
        figure = demo_figure(rows, captions, heading)
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(figure.image).save(out)
    res["seconds"] = time.perf_counter() - t0
    print(
        f"diffreg_ops demo: {batch} synthetic {height}x{width} image / point cloud pairs "
        f"(held-out scene), {num_points} points per cloud"
    )
    print(f"  model input: {seen} (and the point cloud)")
    cfg = model.config
    if cfg.coarse_verify > 0:
        print("  reference model (shipped checkpoint): coarse matching -> verified with the")
        print("  depth (one rigid motion of the patch pairs) -> fine matching -> DCT ->")
        if cfg.fine_verify:
            radii = ", ".join(f"{100 * r:g}" for r in cfg.fine_verify)
            print(f"  the motion refit on the fine matches within {radii} cm in 3-D")
            if cfg.verified_pose == "rigid":
                print("  (the refit motion is the pose)")
            else:
                print(f"  -> bpnp refinement from it on those within {cfg.verify_threshold:g} px")
        else:
            print(f"  bpnp refinement from it on the matches within {cfg.verify_threshold:g} px")
    elif cfg.coarse_pnp > 0:
        print("  reference model (shipped checkpoint): coarse matching -> coarse PnP")
        print("  (pnp_ransac on the patch pairs) -> fine matching -> DCT -> pnp_ransac from")
        print("  that pose -> bpnp refinement (no 3-D fit)")
    else:
        print("  reference model (shipped checkpoint): coarse-to-fine matching -> DCT ->")
        print("  pnp_ransac -> bpnp refinement")
    print(f"  IR  (inlier ratio, 5 cm):        {100 * res['ir']:.1f} %")
    print(f"  FMR (IR >= 10 %):                {100 * res['fmr']:.1f} %")
    print(f"  RR  (RMSE < 10 cm):              {100 * res['rr']:.1f} %")
    print(f"  RRE (registered pairs):          {res['rre_deg']:.2f} deg")
    print(f"  RTE (registered pairs):          {100 * res['rte_m']:.1f} cm")
    for i in range(batch):
        print(
            f"    pair {i}: RMSE {100 * float(rmse[i]):.1f} cm, RRE {float(rre[i]):.2f} deg, "
            f"RTE {100 * float(rte[i]):.1f} cm, IR {100 * float(ir[i]):.1f} %"
        )
    if out is not None:
        print(
            f"  figure: {out} (a row per pair; pair 0: the {int(reg.inliers[0].sum())} "
            f"inliers, {100 * res['inliers_correct']:.0f} % of them within 5 cm: green)"
        )
    print(f"  time: {res['seconds']:.2f} s (data {t_data:.2f} s, registration {t_reg:.2f} s)")
    return res
