"""Experiment (slow): does the pretrained MiniLM text tower help on captions of held-out tasks?

Trains the tiny critic twice on three toy tasks, once with a random CLIP text model and once with
MiniLM (pretrained, trained at lr x 1e-3 like every pretrained backbone), and validates on the fourth,
held-out task (success-vs-failure AUROC with its never-seen caption) and on all four tasks (video->text
accuracy over the four captions). Prints the numbers; asserts only that both runs train and validate.

  pytest tests/test_train_text_tower.py -m slow -s
"""

from __future__ import annotations

import json
from contextlib import nullcontext

import pytest
import torch

from vlcdata.formats.webdataset.training import expand_shards
from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.data.streams import StreamSettings, make_loader, training_stream
from vlcmodel.model.checkpoint import load_critic
from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.validation import validate

SEEN, HELD_OUT = ["push-left", "push-right", "push-up"], ["push-down"]


@pytest.mark.slow
def test_minilm_text_tower_on_held_out_task_captions(tmp_path):
    write_toy_dataset(tmp_path / "train", episodes=48, shards=4, tasks=SEEN, seed=0)
    write_toy_dataset(tmp_path / "held", split="val", episodes=16, shards=2, tasks=HELD_OUT, seed=1)
    write_toy_dataset(tmp_path / "all", split="val", episodes=32, shards=2, seed=2)
    results = {}
    for tower in (None, "minilm"):
        common = dict(shards=f"{tmp_path}/train/train-*.tar", clip="tiny", text_tower=tower, image_size=32,
                      batch_size=12, steps=60, warmup=3, lr=2e-3, workers=0, shuffle_buffer=16, save_every=60,
                      val_every=60, log_every=10, quiet=True, augment=False, seed=0)
        held = train(TrainConfig(out=str(tmp_path / f"run-{tower}"), val_shards=f"{tmp_path}/held/val-*.tar",
                                 **common))
        critic = load_critic(tmp_path / f"run-{tower}" / "checkpoints" / "step-0000060" / "critic")
        stream = training_stream("shards", expand_shards(f"{tmp_path}/all/val-*.tar"), StreamSettings(32, train=False),
                                 16, repeat=False, split_nodes=False)
        every = validate(critic, make_loader(stream, 0), torch.device("cpu"), None, nullcontext)
        results[tower or "random-clip-text"] = {
            "held_out_auroc": held.get("val_auroc"), "all_tasks_v2t_acc": every["val_v2t_acc"],
            "all_tasks_v2t_ce": every["val_v2t_ce"], "all_tasks_auroc": every.get("val_auroc"),
            "train_loss": held["loss"]}
    print("\ntext tower experiment:", json.dumps(results, indent=1))
    assert all(r["all_tasks_v2t_ce"] is not None for r in results.values())
