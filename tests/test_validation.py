"""The collapse check: how much the final score depends on the video, logged and warned about by the trainer."""

from __future__ import annotations

import json
import math

import pytest
import torch

from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.validation import COLLAPSE_THRESHOLD, collapse_warning, score_spreads


def test_spreads_hand_values():
    final = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])  # [C=2, V=3]
    curves = torch.tensor([[0.0, 1.0, 2.0, 3.0], [5.0, 5.0, 9.0, 9.0]])  # 2 successes with their captions
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]])  # the 2nd: 2 valid frames
    out = score_spreads(final, curves, mask)
    video = (math.sqrt(2 / 3) + 0.0) / 2  # population std of (1, 2, 3) and of (0, 0, 0)
    time = (math.sqrt(1.25) + 0.0) / 2  # std of (0, 1, 2, 3); (5, 5) does not move
    assert out["val_video_spread"] == pytest.approx(video)
    assert out["val_time_spread"] == pytest.approx(time)
    assert out["val_video_dependence"] == pytest.approx(video / time)
    flat = score_spreads(torch.zeros(2, 3), curves, mask)  # every video gets the same final score
    assert flat["val_video_dependence"] == 0.0


def test_warning_names_both_spreads_in_plain_words():
    collapsed = {"val_video_dependence": 0.05, "val_video_spread": 6.8e-5, "val_time_spread": 1.4e-3}
    text = collapse_warning(collapsed, 200)
    assert text.startswith("warning: step 200: the critic's scores hardly depend on the video")
    assert "6.8e-05" in text and "0.0014" in text and "0.05" in text
    assert collapse_warning({**collapsed, "val_video_dependence": COLLAPSE_THRESHOLD}, 200) is None
    assert collapse_warning({}, 200) is None


def test_trainer_logs_video_dependence_and_warns_when_scores_ignore_the_video(tmp_path, capsys):
    data = tmp_path / "toy"
    write_toy_dataset(data / "train", episodes=16, shards=2, seed=0, size=32)
    write_toy_dataset(data / "val", split="val", episodes=16, shards=2, seed=1, size=32)
    # a zero score head that never moves (lr 0): every video, every step scores exactly 0
    cfg = TrainConfig(out=str(tmp_path / "run"), shards=f"{data}/train/train-*.tar",
                      val_shards=f"{data}/val/val-*.tar", clip="tiny", image_size=32, batch_size=8, steps=2,
                      warmup=0, lr=0.0, workers=0, val_every=2, save_every=2, log_every=1, quiet=True,
                      model_overrides={"head_init_std": 0.0})
    last = train(cfg)
    assert last["val_video_dependence"] == 0.0 and last["val_video_spread"] == 0.0
    assert "the critic's scores hardly depend on the video" in capsys.readouterr().err
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["val_video_dependence"] for r in rows if "val_video_dependence" in r] == [0.0]
