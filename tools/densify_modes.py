"""Every densification mode side by side on one sparse map: a PNG for docs/densify.rst.

A synthetic room is rendered at 240x320 (:func:`diffreg_ops.data.make_pairs`, scene seed
5000, never trained on) and its depth is sampled like a scanning lidar: every 4th row,
half of its pixels. The panels: the sparse input, ``densify_depth`` with the presets
``freereg``, ``ip_basic`` and ``diff2i2p``, ``densify_depth_multiscale`` without and with
extrapolation, and the rendered depth itself (the truth the sparse map was taken from).
Prints each panel's mean absolute error against the truth over the truth's valid pixels
(and the fraction left empty)::

    python tools/densify_modes.py --png docs/_static/densify_modes.png
"""

from __future__ import annotations

import argparse

import torch
from PIL import Image, ImageDraw

import diffreg_ops as dro
from diffreg_ops.data import make_pairs, make_scene
from diffreg_ops.data.preview import depth_colormap


def sparse_input(seed: int = 5000) -> tuple[torch.Tensor, torch.Tensor]:
    """(sparse, truth), each (1, 1, 240, 320)."""
    pair = make_pairs(make_scene(seed), 1, height=240, width=320)[0]
    truth = pair.depth[None].float()
    g = torch.Generator().manual_seed(seed)
    keep = torch.zeros_like(truth, dtype=torch.bool)
    keep[..., ::4, :] = torch.rand(keep[..., ::4, :].shape, generator=g) < 0.5
    return truth * keep, truth


def panels(sparse: torch.Tensor, truth: torch.Tensor) -> list[tuple[str, torch.Tensor]]:
    return [
        ("sparse input", sparse),
        ("freereg", dro.densify_depth(sparse)),
        ("ip_basic", dro.densify_depth(sparse, preset="ip_basic")),
        ("diff2i2p", dro.densify_depth(sparse, preset="diff2i2p")),
        ("multiscale", dro.densify_depth_multiscale(sparse)),
        ("multiscale, extrapolate", dro.densify_depth_multiscale(sparse, extrapolate=True)),
        ("truth", truth),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", default=None, help="write the panels here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sparse, truth = sparse_input()
    rows = panels(sparse, truth)
    valid = truth > 0
    far = float(truth.max())
    print("| panel | mean abs error (m) | empty where the truth is valid |")
    print("|---|---|---|")
    for name, d in rows:
        err = (d - truth).abs()[valid & (d > 0)].mean()
        empty = (d <= 0)[valid].double().mean()
        print(f"| {name} | {float(err):.3f} | {100 * float(empty):.1f} % |")
    if args.png:
        H, W = truth.shape[-2:]
        sheet = Image.new("RGB", (W * 4, (H + 16) * 2), "white")
        draw = ImageDraw.Draw(sheet)
        for k, (name, d) in enumerate(rows):
            x, y = (k % 4) * W, (k // 4) * (H + 16)
            sheet.paste(Image.fromarray(depth_colormap(d[0, 0].numpy(), far)), (x, y + 16))
            draw.text((x + 4, y + 2), name, fill="black")
        sheet.save(args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
