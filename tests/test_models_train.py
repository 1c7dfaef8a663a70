"""Training / evaluation CLI of the reference model: configs, resume, eval table, torchrun DDP."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffreg_ops.cli import main
from diffreg_ops.models.train import load_config
from diffreg_ops.models.train_prior import load_prior_config

CONFIG = """
[model]
coarse_dim = 16
fine_dim = 8
image_width = 8
num_nodes = 16
group_size = 8
knn = 8
train_patches = 8
test_patches = 8
per_patch = 2
dct_hidden = 16
train_hypotheses = 32
ransac_hypotheses = 32
gamma = {gamma}

[data]
kind = "synthetic"
scenes = 1
pairs_per_scene = 2
test_scenes = 1
test_pairs_per_scene = 2
height = 48
width = 64
num_points = 192

[train]
out_dir = "{out}"
steps = {steps}
batch_size = {batch}
optimizer = "{optimizer}"
lr = 0.003
log_every = 1
ckpt_every = 1
device = "cpu"
threads = 1
eval_batch_size = 2
"""


def _config(
    tmp: Path,
    name: str,
    *,
    steps: int = 2,
    batch: int = 2,
    gamma: float = 0.01,
    optimizer: str = "adamw",
) -> Path:
    path = tmp / f"{name}.toml"
    out = (tmp / name).as_posix()
    text = CONFIG.format(out=out, steps=steps, batch=batch, gamma=gamma, optimizer=optimizer)
    path.write_text(text)
    return path


def test_shipped_configs_load() -> None:
    folder = Path(__file__).resolve().parents[1] / "src" / "diffreg_ops" / "models" / "configs"
    names = sorted(p.name for p in folder.glob("*.toml"))
    assert "reference.toml" in names and len(names) >= 4
    hessians = set()
    prior, prior_data, prior_train = load_prior_config(folder / "prior.toml")
    assert prior.image_size == (prior_data.height, prior_data.width)
    assert prior_train.steps > 0 and prior_data.seed not in (1000, 2000, 3000)
    for p in folder.glob("*.toml"):
        if p.name == "prior.toml":
            continue
        model, data, train = load_config(p)
        hessians.add(model.hessian)
        assert train.steps > 0 and data.num_points > 0
    assert hessians == {"exact", "gauss_newton"}


def test_unknown_config_key_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nstepz = 3\n")
    assert main(["train", str(bad)]) == 2
    assert "stepz" in capsys.readouterr().err


def test_train_resumes_and_eval_prints_the_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(tmp_path, "run")
    assert main(["train", str(cfg), "--steps", "1", "--no-progress"]) == 0
    ckpt = tmp_path / "run" / "last.pt"
    assert torch.load(ckpt, weights_only=True)["step"] == 1
    # a run killed after logging steps 2 and 3 (the last one cut off) but before their
    # checkpoint: the resumed run repeats them, so the log must not keep these lines
    with open(tmp_path / "run" / "log.jsonl", "a") as log:
        log.write('{"step": 2, "loss": -1.0}\n{"step": 3, "lo')
    assert main(["train", str(cfg), "--no-progress"]) == 0  # resumes at step 1, runs to 2
    state = torch.load(ckpt, weights_only=True)
    assert state["step"] == 2 and "optimizer" in state
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2] and lines[1]["loss"] != -1.0
    assert {"loss", "coarse", "fine", "offset", "csd"} <= set(lines[0])
    capsys.readouterr()
    assert main(["eval", str(cfg), str(ckpt), "--no-progress"]) == 0
    out = capsys.readouterr().out
    for row in ("IR (%)", "FMR (%)", "RR (%)", "RRE (deg)", "RTE (m)", "2 pairs"):
        assert row in out
    assert main(["eval", str(cfg), str(ckpt), "--no-progress", "--oracle-coarse"]) == 0
    assert "2 pairs" in capsys.readouterr().out
    # the papers' definitions (2D3D-MATR's eval.py) on request
    assert main(["eval", str(cfg), str(ckpt), "--no-progress", "--protocol", "2d3dmatr"]) == 0
    out = capsys.readouterr().out
    for row in ("PIR (%)", "IR (%)", "FMR (%)", "RR (%)", "RRE (deg)", "2 pairs"):
        assert row in out


def test_a_truncated_checkpoint_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from diffreg_ops.models import ModelConfig, ReferenceModel, load_checkpoint, save_checkpoint
    from diffreg_ops.models.train import CheckpointError

    cfg = _config(tmp_path, "run")
    whole = save_checkpoint(tmp_path / "whole.pt", ReferenceModel(load_config(cfg)[0]), step=3)
    data = whole.read_bytes()
    broken = tmp_path / "broken.pt"
    broken.write_bytes(data[: len(data) // 2])
    assert issubclass(CheckpointError, ValueError)
    with pytest.raises(CheckpointError, match=r"broken\.pt: not a readable checkpoint"):
        load_checkpoint(broken)

    def one_line(command: list[str], name: str) -> str:
        assert main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and name in err and "Traceback" not in err
        return err

    err = one_line(["eval", str(cfg), str(broken), "--no-progress"], "broken.pt")
    assert err.startswith("diffreg-ops eval: ") and "not a readable checkpoint" in err
    # resume = true on a truncated last.pt: the same, before any training
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(data[:100])
    err = one_line(["train", str(cfg), "--no-progress"], "last.pt")
    assert "not a readable checkpoint" in err and not (tmp_path / "run" / "log.jsonl").exists()
    # a torch file of another kind, and a resume file of another architecture
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="other.pt: .*no model, model_config"):
        load_checkpoint(tmp_path / "other.pt")
    wider = ModelConfig.from_dict(load_config(cfg)[0].to_dict() | {"coarse_dim": 24})
    save_checkpoint(tmp_path / "run" / "last.pt", ReferenceModel(wider), step=1)
    err = one_line(["train", str(cfg), "--no-progress"], "last.pt")
    assert "do not match the config's [model]" in err


def test_eval_runs_the_checkpoint_with_the_configs_inference_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import diffreg_ops.models.evaluation as evaluation
    from diffreg_ops.models import ModelConfig, ReferenceModel, save_checkpoint
    from diffreg_ops.models.config import INFERENCE_KEYS

    cfg = _config(tmp_path, "inf")
    trained = ModelConfig.from_dict(load_config(cfg)[0].to_dict() | {"test_patches": 4})
    ckpt = save_checkpoint(tmp_path / "m.pt", ReferenceModel(trained), step=1)
    seen = []
    original = evaluation.evaluate

    def spy(model, *args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(model.config)
        return original(model, *args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate", spy)
    assert main(["eval", str(cfg), str(ckpt), "--no-progress"]) == 0
    used, written = seen[0], load_config(cfg)[0]
    assert used.test_patches == written.test_patches == 8  # the config's, not the checkpoint's 4
    assert all(getattr(used, k) == getattr(written, k) for k in INFERENCE_KEYS)
    assert used.coarse_dim == trained.coarse_dim  # the architecture stays the checkpoint's


def test_eval_refuses_held_out_images_of_another_size(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from diffreg_ops.models import ReferenceModel, save_checkpoint

    cfg = _config(tmp_path, "size")  # [data] 48x64
    folder = tmp_path / "pairs"
    argv = ["make-data", "--out", str(folder), "--scenes", "1", "--pairs-per-scene", "1"]
    assert main([*argv, "--size", "24x32", "--split", "test", "--no-progress"]) == 0
    ckpt = save_checkpoint(tmp_path / "m.pt", ReferenceModel(load_config(cfg)[0]), step=1)
    args = ["eval", str(cfg), str(ckpt), "--test-root", str(folder), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the held-out images are 24x32" in err and "make-data --size 48x64" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_torchrun_two_processes_equal_one_with_double_batch(tmp_path: Path) -> None:
    # gamma = 0: the pose / CSD term draws RANSAC hypotheses and noise per process; the
    # metric and offset terms are deterministic, so the updates must agree. SGD, because
    # Adam's first steps are sign-like and amplify rounding where a gradient is ~0.
    one = _config(tmp_path, "one", steps=2, batch=2, gamma=0.0, optimizer="sgd")
    two = _config(tmp_path, "two", steps=2, batch=1, gamma=0.0, optimizer="sgd")
    assert main(["train", str(one), "--no-progress"]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        "-m",
        "diffreg_ops.cli",
        "train",
        str(two),
        "--no-progress",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = torch.load(tmp_path / "one" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "two" / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)


def test_rgbd_training_on_the_stream_resumes_and_evaluates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (
        CONFIG.format(
            out=(tmp_path / "s").as_posix(), steps=2, batch=2, gamma=0.01, optimizer="adamw"
        )
        .replace('kind = "synthetic"', 'kind = "stream"\nworkers = 1\nshuffle_buffer = 2')
        .replace("[model]\n", '[model]\nimage_input = "rgbd"\ngeometric_embedding = "offset"\n')
    )
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    assert main(["train", str(cfg), "--steps", "1", "--no-progress"]) == 0
    assert main(["train", str(cfg), "--no-progress"]) == 0  # resumes on later scenes
    state = torch.load(tmp_path / "s" / "last.pt", weights_only=True)
    assert state["step"] == 2 and state["model_config"]["image_input"] == "rgbd"
    lines = [json.loads(x) for x in (tmp_path / "s" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2] and all(x["loss"] > 0 for x in lines)
    assert "data_sec" in lines[0]
    capsys.readouterr()
    assert main(["eval", str(cfg), str(tmp_path / "s" / "last.pt"), "--no-progress"]) == 0
    assert "2 pairs" in capsys.readouterr().out
    # another held-out folder in place of the config's
    folder = tmp_path / "held_out"
    make = ["make-data", "--out", str(folder), "--scenes", "1", "--pairs-per-scene", "3"]
    assert main([*make, "--seed", "7", "--split", "test", "--size", "48x64"]) == 0
    capsys.readouterr()
    ckpt = str(tmp_path / "s" / "last.pt")
    assert main(["eval", str(cfg), ckpt, "--no-progress", "--test-root", str(folder)]) == 0
    assert "3 pairs" in capsys.readouterr().out
