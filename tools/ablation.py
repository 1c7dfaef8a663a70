"""The ablation table: each variant's RR with its interval, and its paired difference to the first.

Each argument is ``NAME=CONFIG:CHECKPOINT`` or ``NAME=CONFIG:CHECKPOINT@ROOT``; every variant
is evaluated on the same held-out pairs (``--test-root``, or its own ``ROOT``: the same pairs
in another rendering, e.g. at another resolution) as ``diffreg-ops eval`` runs it, with
``--no-verify`` (the learnt path) unless ``--verify``. It prints an rst table: RR with its
bootstrap 95 % interval over pairs, IR, FMR, RRE, RTE, and RR minus the first variant's
with a *paired* bootstrap interval (the same pairs drawn for both,
``RegistrationEvaluator.registration_recall_difference``): an effect lies outside the
noise when that interval excludes 0::

    C=src/diffreg_ops/models/configs
    python tools/ablation.py --test-root data/synthetic/test500 \\
        reference=$C/reference.toml:reference_2500.pt \\
        no_csd=$C/no_csd.toml:training/no_csd/model.pt ...
"""

from __future__ import annotations

import argparse
import hashlib
import pickle
from pathlib import Path

from diffreg_ops.metrics import RegistrationEvaluator
from diffreg_ops.models import evaluate_config


def _evaluate(
    config: str, checkpoint: str, root: str, verify: bool, cache: Path | None
) -> RegistrationEvaluator:
    """``evaluate_config`` of one variant, read from / written to ``cache`` when given."""
    file = None
    if cache is not None:
        key = "|".join([str(Path(p).resolve()) for p in (config, checkpoint, root)] + [str(verify)])
        digest = hashlib.sha1(key.encode()).hexdigest()[:12]
        file = cache / f"{Path(checkpoint).parent.name}-{digest}.pkl"
        newest = max(Path(config).stat().st_mtime, Path(checkpoint).stat().st_mtime)
        if file.exists() and file.stat().st_mtime > newest:
            with open(file, "rb") as f:
                ev: RegistrationEvaluator = pickle.load(f)
            return ev
    ev = evaluate_config(
        config, checkpoint, progress=False, verify=None if verify else False, test_root=root
    )
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        with open(file, "wb") as f:
            pickle.dump(ev, f)
    return ev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+", help="NAME=CONFIG:CHECKPOINT[@ROOT], the baseline first")
    ap.add_argument("--test-root", required=True, help="the held-out folder")
    ap.add_argument("--verify", action="store_true", help="keep the configs' 3-D verification")
    ap.add_argument("--cache", type=Path, help="a folder that keeps each variant's evaluation")
    args = ap.parse_args()
    rows, base = [], None
    for spec in args.variants:
        name, _, paths = spec.partition("=")
        paths, _, root = paths.partition("@")
        config, _, checkpoint = paths.partition(":")
        ev = _evaluate(config, checkpoint, root or args.test_root, args.verify, args.cache)
        s = ev.summary()
        lo, hi = ev.registration_recall_interval()
        if base is None:
            base, delta = ev, "(baseline)"
        else:
            d, dlo, dhi = ev.registration_recall_difference(base)
            delta = f"{100 * d:+.1f} ({100 * dlo:+.1f} to {100 * dhi:+.1f})"
        rows.append(
            [
                name,
                f"{100 * s.registration_recall:.1f} ({100 * lo:.1f}-{100 * hi:.1f})",
                delta,
                f"{100 * s.inlier_ratio:.1f}",
                f"{100 * s.feature_matching_recall:.1f}",
                f"{s.rre:.2f}",
                f"{s.rte:.3f}",
            ]
        )
        print(name, rows[-1][1:], flush=True)
    head = ["variant", "RR % (95 % interval)", "RR - baseline (paired)", "IR %", "FMR %"]
    head += ["RRE deg", "RTE m"]
    width = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    rule = "  ".join("=" * w for w in width)
    fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, width, strict=True)).rstrip()
    print("\n" + "\n".join([rule, fmt(head), rule, *map(fmt, rows), rule]))


if __name__ == "__main__":
    main()
