"""--precision and --device on `vlcmodel score` and `vlcmodel eval`: bf16 runs the critic under autocast, the
scores stay fp32 and close to the fp32 ones, and the evaluation's JSON records what ran."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.cli import app
from vlcmodel.model.checkpoint import build_critic, save_critic


@pytest.fixture(scope="module")
def critic_and_shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("prec")
    write_toy_dataset(root / "val", split="val", episodes=8, shards=1, seed=1)
    save_critic(build_critic("tiny", image_size=32, seed=0), root / "critic")
    return root / "critic", f"{root}/val/val-*.tar"


def _scores(critic, shards, *extra):
    res = CliRunner().invoke(app, ["score", "--critic", str(critic), "--shards", shards, "--limit", "2", "--json",
                                   "--device", "cpu", *extra])
    assert res.exit_code == 0, res.output
    return np.array([json.loads(line)["scores"] for line in res.output.strip().splitlines()])


def test_score_in_bf16_is_close_to_fp32_and_not_the_same_computation(critic_and_shards):
    critic, shards = critic_and_shards
    fp32, bf16 = _scores(critic, shards, "--precision", "fp32"), _scores(critic, shards, "--precision", "bf16")
    assert fp32.shape == bf16.shape == (2, 12)
    assert np.abs(fp32 - bf16).max() < 0.05
    assert not np.array_equal(fp32, bf16)  # the encoders did run in bf16
    np.testing.assert_array_equal(fp32, _scores(critic, shards))  # auto on the CPU is fp32
    res = CliRunner().invoke(app, ["score", "--critic", str(critic), "--shards", shards, "--precision", "fp16"])
    assert res.exit_code == 2 and "unknown --precision" in res.output
    if not torch.cuda.is_available():
        res = CliRunner().invoke(app, ["score", "--critic", str(critic), "--shards", shards, "--device", "cuda"])
        assert res.exit_code == 2 and "no CUDA device" in res.output


def test_eval_offline_records_its_device_and_precision(critic_and_shards, tmp_path):
    critic, shards = critic_and_shards
    out = tmp_path / "offline.json"
    res = CliRunner().invoke(app, ["eval", "offline", "--critic", str(critic), "--shards", shards, "--device", "cpu",
                                   "--precision", "bf16", "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["device"] == "cpu" and doc["precision"] == "bf16"
