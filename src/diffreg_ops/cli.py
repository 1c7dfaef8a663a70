"""Command-line entry point: ``diffreg-ops <command>``."""

from __future__ import annotations

import argparse
import runpy
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(
        batch=args.batch,
        num_points=args.points,
        seed=args.seed,
        out=None if args.out == "" else args.out,
    )
    return 0


def _bench(args: argparse.Namespace) -> int:
    bench_dir = Path(args.dir)
    scripts = sorted(bench_dir.glob("bm_*.py"))
    if not scripts:
        print(
            f"diffreg-ops bench: no benchmarks/bm_*.py under {bench_dir.resolve()}; "
            "run it from a source checkout or pass --dir",
            file=sys.stderr,
        )
        return 2
    if args.names:
        scripts = [s for s in scripts if any(n in s.stem for n in args.names)]
    extra = ["--quick"] if args.quick else []
    sys.path.insert(0, str(bench_dir))
    for script in scripts:
        json_args = ["--json", str(Path(args.json) / f"{script.stem}.json")] if args.json else []
        saved = sys.argv
        sys.argv = [str(script), *extra, *json_args]
        try:
            runpy.run_path(str(script), run_name="__main__")
        finally:
            sys.argv = saved
    return 0


def _size(text: str) -> tuple[int, int]:
    """Parse ``HxW`` (rows x columns), e.g. ``120x160``."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected HxW such as 120x160, got {text!r}")
    h, w = (int(p) for p in parts)
    if h < 2 or w < 2:
        raise argparse.ArgumentTypeError(f"expected HxW of at least 2x2, got {text!r}")
    return h, w


def _make_data(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .data import SensorNoise, SyntheticPairs, iter_pairs, raycast_backend, write_matr_dataset

    height, width = args.size
    options = {
        "height": height,
        "width": width,
        "cloud_frames": args.cloud_frames,
        "max_gap": args.max_gap,
        "min_overlap": args.min_overlap,
        "voxel_size": args.voxel_size,
        "noise": SensorNoise(
            depth_std=args.depth_noise,
            drop_rate=args.drop_rate,
            image_std=args.image_noise,
            hole_blobs=args.hole_blobs,
            blob_size=args.blob_size,
            edge_holes=args.edge_holes,
            edge_jump=args.edge_jump,
            shadow_baseline=args.shadow_baseline,
        ),
        "cloud_frame": args.cloud_frame,
        "backend": args.backend,
    }
    try:
        backend = raycast_backend(args.backend)
        # the same scenes and seeds as SyntheticPairs(scenes, pairs_per_scene, seed, ...)
        dataset = SyntheticPairs(args.scenes, args.pairs_per_scene, args.seed, **options)
    except (ValueError, ImportError) as exc:
        print(f"diffreg-ops make-data: {exc}", file=sys.stderr)
        return 2
    total = args.scenes * args.pairs_per_scene
    bar = tqdm(total=total, unit="pair", desc="make-data", disable=args.no_progress)

    def samples():  # type: ignore[no-untyped-def]
        for s in range(args.scenes):
            bar.set_postfix_str(f"scene {s + 1}/{args.scenes}")
            for sample in iter_pairs(
                dataset.scene(s), args.pairs_per_scene, seed=args.seed, **options
            ):
                yield sample
                bar.update(1)

    try:
        meta = write_matr_dataset(args.out, samples(), split=args.split)
    except (FileExistsError, ValueError, RuntimeError) as exc:
        bar.close()
        print(f"diffreg-ops make-data: {exc}", file=sys.stderr)
        return 2
    bar.close()
    print(
        f"wrote {total} pairs of {args.scenes} scene(s), {height}x{width}, ray casting with "
        f"{backend}, to {Path(args.out)} (metadata: {meta})"
    )
    return 0


def _show_sample(args: argparse.Namespace) -> int:
    from .data import DataFormatError, MatrDataset, save_preview

    path = Path(args.path)
    try:
        if path.is_file():  # a metadata file: root/metadata/<split>.pkl|json
            root, split = path.parent.parent, str(path)
        else:
            root = path
            split = args.split
            if split is None:
                names = sorted(
                    {p.name.rsplit(".", 1)[0] for p in (root / "metadata").glob("*.pkl")}
                    | {p.stem for p in (root / "metadata").glob("*.json")}
                )
                if len(names) != 1:
                    found = ", ".join(names) if names else "none"
                    print(
                        f"diffreg-ops show-sample: {root / 'metadata'} holds the splits: "
                        f"{found}; pass --split",
                        file=sys.stderr,
                    )
                    return 2
                split = names[0]
        scale: float | str = args.image_scale
        if scale != "auto":
            scale = float(scale)
        dataset = MatrDataset(root, split, image_scale=scale)
        sample = dataset[args.index]
        out = save_preview(sample, args.out or f"sample-{args.index}.png")
    except (FileNotFoundError, DataFormatError, ValueError, IndexError) as exc:
        print(f"diffreg-ops show-sample: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {out}: image | depth | cloud ({sample.points.shape[0]} points) projected "
        f"with the GT pose; {sample.scene} {sample.name}, overlap {sample.overlap:.3f}"
    )
    return 0


def _run_training(args: argparse.Namespace, command: str, load: Any, run: Any, label: str) -> int:
    """``train`` and ``train-prior``: load the config, apply --steps / --out-dir, run."""
    try:
        first, data_cfg, train_cfg = load(args.config)
        if args.steps is not None:
            train_cfg.steps = args.steps
        if args.out_dir is not None:
            train_cfg.out_dir = args.out_dir
        path = run(first, data_cfg, train_cfg, progress=not args.no_progress)
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"diffreg-ops {command}: {exc}", file=sys.stderr)
        return 2
    print(f"{label}: {path}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from .models.train import load_config, train

    return _run_training(args, "train", load_config, train, "checkpoint")


def _train_prior(args: argparse.Namespace) -> int:
    from .models.train_prior import load_prior_config, train_prior

    return _run_training(args, "train-prior", load_prior_config, train_prior, "prior")


def _eval(args: argparse.Namespace) -> int:
    from .models.evaluation import evaluate_command

    try:
        return evaluate_command(
            args.config,
            args.checkpoint,
            use_dct=False if args.no_dct else None,
            verify=False if args.no_verify else None,
            progress=not args.no_progress,
            oracle_coarse=args.oracle_coarse,
            prior_sigma=args.prior_sigma,
            protocol=args.protocol,
            test_root=args.test_root,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"diffreg-ops eval: {exc}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffreg-ops", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run a synthetic registration end to end")
    demo.add_argument("--batch", type=int, default=2, help="synthetic pairs (default 2)")
    demo.add_argument(
        "--points", type=int, default=None, help="points per cloud (default: the shipped config's)"
    )
    demo.add_argument("--seed", type=int, default=0, help="scene seed (held out from training)")
    demo.add_argument("--out", default="diffreg-demo.png", help="PNG figure to write ('' for none)")
    demo.set_defaults(func=_demo)

    bench = sub.add_parser("bench", help="run the microbenchmarks in benchmarks/")
    bench.add_argument(
        "names", nargs="*", help="run only benchmarks whose name contains one of these"
    )
    bench.add_argument(
        "--dir", default="benchmarks", help="folder holding bm_*.py (default: ./benchmarks)"
    )
    bench.add_argument("--quick", action="store_true", help="a small case grid")
    bench.add_argument("--json", default=None, help="folder to write one JSON file per benchmark")
    bench.set_defaults(func=_bench)

    make = sub.add_parser(
        "make-data",
        help="write a synthetic dataset in the 2D3D-MATR layout",
        description="Render synthetic indoor scenes and write image / point cloud pairs in "
        "the 2D3D-MATR layout (metadata/<split>.pkl, data/<scene>/...), which "
        "diffreg_ops.data.MatrDataset reads.",
    )
    make.add_argument("--out", required=True, help="dataset folder to write")
    make.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    make.add_argument("--pairs-per-scene", type=int, default=4, help="pairs per scene (default 4)")
    make.add_argument(
        "--size", type=_size, default=(120, 160), help="image size HxW (default 120x160)"
    )
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--split", default="train", help="split name (default train)")
    make.add_argument("--min-overlap", type=float, default=0.5)
    make.add_argument("--cloud-frames", type=int, default=5, help="depth frames per cloud")
    make.add_argument("--max-gap", type=int, default=12, help="frames between cloud and image")
    make.add_argument("--voxel-size", type=float, default=0.025, help="metres (default 0.025)")
    # the sensor model (diffreg_ops.data.SensorNoise), all off by default; the clean depth
    # is stored beside the sensor's (depth_gt_<k>.png) whenever the depth is changed
    make.add_argument(
        "--depth-noise",
        type=float,
        default=0.0,
        help="depth noise std at 1 m in metres, growing as z^2 (Kinect v1: 0.0015-0.0025; "
        "default 0)",
    )
    make.add_argument(
        "--drop-rate", type=float, default=0.0, help="fraction of isolated lost pixels (default 0)"
    )
    make.add_argument(
        "--image-noise", type=float, default=0.0, help="image noise std in [0, 1] (default 0)"
    )
    make.add_argument(
        "--hole-blobs",
        type=float,
        default=0.0,
        help="expected fraction of pixels lost in blob-shaped holes (default 0)",
    )
    make.add_argument(
        "--blob-size",
        type=float,
        default=0.03,
        help="the blobs' scale as a fraction of the image width (default 0.03)",
    )
    make.add_argument(
        "--edge-holes",
        type=int,
        default=0,
        help="pixels lost on each side of a depth edge (default 0)",
    )
    make.add_argument(
        "--edge-jump",
        type=float,
        default=0.05,
        help="relative depth jump between neighbours that makes an edge (default 0.05)",
    )
    make.add_argument(
        "--shadow-baseline",
        type=float,
        default=0.0,
        help="metres from the camera to a projector on its right; pixels in its shadow are "
        "lost (Kinect v1: 0.075; default 0)",
    )
    make.add_argument("--cloud-frame", choices=("camera", "world"), default="camera")
    make.add_argument("--backend", choices=("auto", "embree", "triangle"), default="auto")
    make.add_argument("--no-progress", action="store_true", help="no progress bar")
    make.set_defaults(func=_make_data)

    show = sub.add_parser(
        "show-sample",
        help="write a PNG of one sample: image, depth, cloud projected with the GT pose",
    )
    show.add_argument("path", help="dataset folder, or a metadata .pkl/.json file")
    show.add_argument("--index", type=int, default=0, help="sample index (default 0)")
    show.add_argument("--split", default=None, help="split (default: the only one)")
    show.add_argument("--out", default=None, help="PNG to write (default sample-<index>.png)")
    show.add_argument("--image-scale", default="auto", help="'auto' (7-Scenes 585/525) or a number")
    show.set_defaults(func=_show_sample)

    tr = sub.add_parser(
        "train",
        help="train the reference model from a TOML config (torchrun for several processes)",
    )
    tr.add_argument("config", help="TOML file with [model], [data], [train] tables")
    tr.add_argument("--steps", type=int, default=None, help="override [train] steps")
    tr.add_argument("--out-dir", default=None, help="override [train] out_dir")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    tp = sub.add_parser(
        "train-prior",
        help="train the depth-conditioned diffusion prior of CSD from a TOML config",
    )
    tp.add_argument("config", help="TOML file with [prior], [data], [train] tables")
    tp.add_argument("--steps", type=int, default=None, help="override [train] steps")
    tp.add_argument("--out-dir", default=None, help="override [train] out_dir")
    tp.add_argument("--no-progress", action="store_true", help="no progress bar")
    tp.set_defaults(func=_train_prior)

    ev = sub.add_parser(
        "eval", help="evaluate a checkpoint on the config's held-out pairs (the paper's table)"
    )
    ev.add_argument("config", help="TOML file (its [data] table names the held-out pairs)")
    ev.add_argument("checkpoint", help="a .pt checkpoint of diffreg-ops train")
    ev.add_argument("--no-dct", action="store_true", help="skip the DCT offsets (ablation)")
    ev.add_argument(
        "--no-verify",
        action="store_true",
        help="skip the geometric verification of the coarse matches (ablation)",
    )
    ev.add_argument(
        "--oracle-coarse",
        action="store_true",
        help="ground-truth patch pairs instead of the predicted ones (diagnostic)",
    )
    ev.add_argument(
        "--prior-sigma",
        type=float,
        default=None,
        help="identity-pose prior on the coarse scores (0: off; default: the config's)",
    )
    ev.add_argument(
        "--protocol",
        choices=("diffreg", "2d3dmatr"),
        default="diffreg",
        help="metric definitions: ours (default) or 2D3D-MATR's eval.py (the papers' tables)",
    )
    ev.add_argument(
        "--test-root",
        default=None,
        help="a held-out folder (2D3D-MATR layout) in place of the config's test_root",
    )
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.set_defaults(func=_eval)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
