"""Trainer: real (tiny) training lowers the loss and separates successes from failures; resume; DDP; score CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import write_toy_train_val
from safetensors.torch import load_file
from typer.testing import CliRunner

from vlcdata.sources.toy import toy_episode
from vlcmodel.cli import app
from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.rundir import checkpoint_dirs

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_train_val(tmp_path_factory.mktemp("toy"), train=(48, 4), val=(24, 2))


def _cfg(toy: Path, out: Path, **kw) -> TrainConfig:
    base = dict(out=str(out), shards=f"{toy}/train/train-*.tar", clip="tiny", image_size=32, batch_size=8,
                steps=6, warmup=2, lr=1e-3, workers=0, shuffle_buffer=16, save_every=3, val_every=1000,
                log_every=1, quiet=True, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_training_lowers_the_loss_and_ranks_successes_above_failures(toy, tmp_path):
    out = tmp_path / "run"
    last = train(_cfg(toy, out, steps=48, batch_size=12, warmup=3, lr=2e-3, val_shards=f"{toy}/val/val-*.tar",
                      val_every=48, save_every=48, augment=False))
    losses = [r["loss"] for r in _rows(out) if "loss" in r]
    assert len(losses) == 48
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    assert last["val_auroc"] > 0.75  # held-out episodes: successes score above failures (chance = 0.5)
    assert (out / "best" / "model.safetensors").is_file()
    # the scorer reads the best critic: per-step scores and a PNG plot
    res = CliRunner().invoke(app, ["score", "--critic", str(out / "best"), "--shards", f"{toy}/val/val-*.tar",
                                   "--limit", "2", "--plot", str(tmp_path / "scores.png")])
    assert res.exit_code == 0, res.output
    assert res.output.count("score ") == 2 and (tmp_path / "scores.png").read_bytes()[:4] == b"\x89PNG"
    episode = toy_episode(0, "push-left", True, "val", num_steps=20, stored=20)
    video = _write_mp4(tmp_path / "episode.mp4", episode.frames)
    res = CliRunner().invoke(app, ["score", "--critic", str(out / "best"), "--video", str(video), "--caption",
                                   "Push the block to the left target", "--json"])
    assert res.exit_code == 0, res.output
    row = json.loads(res.output.strip().splitlines()[-1])
    assert len(row["scores"]) == 12 and row["steps"][0] == 0 and row["steps"][-1] == 19


def _write_mp4(path: Path, frames: np.ndarray) -> Path:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.mark.numerics
def test_resume_after_interruption_matches_an_uninterrupted_run(toy, tmp_path):
    train(_cfg(toy, tmp_path / "full"))
    train(_cfg(toy, tmp_path / "cut", stop_at=3))  # "interrupted" right after the step-3 checkpoint
    assert [p.name for p in checkpoint_dirs(tmp_path / "cut")] == ["step-0000003"]
    with pytest.raises(Exception, match="--resume"):
        train(_cfg(toy, tmp_path / "cut"))
    train(_cfg(toy, tmp_path / "cut", resume=True))
    a = load_file(str(checkpoint_dirs(tmp_path / "full")[-1] / "critic" / "model.safetensors"))
    b = load_file(str(checkpoint_dirs(tmp_path / "cut")[-1] / "critic" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:  # the same computations in the same order on the same machine: resume is exact
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    steps = [r["step"] for r in _rows(tmp_path / "cut") if "loss" in r]
    assert steps == [1, 2, 3, 4, 5, 6]  # metrics continue, no duplicates
    state = json.loads((checkpoint_dirs(tmp_path / "cut")[-1] / "trainer_state.json").read_text())
    assert state["step"] == 6 and state["data"]["batches_per_rank"] == 6


def test_two_process_ddp_on_cpu_reads_disjoint_data_and_keeps_replicas_equal(toy, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517",
           "-m", "vlcmodel", "train", "--shards", f"{toy}/train/train-*.tar", "--out", str(out), "--clip", "tiny",
           "--image-size", "32", "--batch-size", "4", "--steps", "3", "--warmup", "1", "--workers", "0",
           "--save-every", "3", "--log-every", "1", "--log-keys", "--quiet"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    keys = [(out / f"keys-rank{r}.txt").read_text().split() for r in range(2)]
    assert len(keys[0]) == len(keys[1]) == 12
    assert not set(keys[0]) & set(keys[1])  # disjoint shards per rank
    rows = _rows(out)
    assert [r["replica_max_abs_diff"] for r in rows if "replica_max_abs_diff" in r] == [0.0]
    assert checkpoint_dirs(out)[-1].name == "step-0000003"


def test_cli_errors_are_one_line(tmp_path):
    res = CliRunner().invoke(app, ["train", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert "error: give exactly one of --shards, --lerobot, --features and --mixture" in res.output
    res = CliRunner().invoke(app, ["train", "--out", str(tmp_path / "x"), "--shards", str(tmp_path / "none-*.tar")])
    assert res.exit_code == 2 and "no shard matched" in res.output
    res = CliRunner().invoke(app, ["score", "--critic", str(tmp_path), "--video", "v.mp4"])
    assert res.exit_code == 2 and "--caption" in res.output


def test_lorel_objective_trains_and_ablation_alpha_zero_has_no_ranking_term(toy, tmp_path):
    last = train(_cfg(toy, tmp_path / "lorel", objective="lorel", steps=2, save_every=2))
    assert np.isfinite(last["loss"]) and last["loss"] > 0
    state = json.loads((checkpoint_dirs(tmp_path / "lorel")[-1] / "critic" / "config.json").read_text())
    assert state["objective"] == "lorel"
    ablation = train(_cfg(toy, tmp_path / "a0", alpha=0.0, steps=2, save_every=2))
    assert ablation["rank"] == 0.0 and ablation["loss"] == pytest.approx(ablation["ce"])
