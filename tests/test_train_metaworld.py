"""End to end (slow): on a small real Meta-World set from `vlcdata generate metaworld`, the critic set-up of
issue 10 collapses (its scores stop depending on the video) and the current defaults do not.

  pytest tests/test_train_metaworld.py -m slow -s
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.validation import COLLAPSE_THRESHOLD

ROOT = Path(__file__).resolve().parents[1]
TASKS = "reach-v3,button-press-v3,drawer-open-v3,door-lock-v3,window-open-v3,plate-slide-v3"


@pytest.fixture(scope="module")
def metaworld(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mw") / "data"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [str(Path(sys.executable).with_name("vlcdata")), "generate", "metaworld", "--tasks", TASKS,
           "--successes", "8", "--failures", "6", "--noise", "0.7", "--resolution", "64", "--val-fraction", "0.25",
           "--workers", "2", "--quiet", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def _train(data: Path, out: Path, **kw) -> dict:
    cfg = dict(out=str(out), shards=f"{data}/train-*.tar", val_shards=f"{data}/val-*.tar", text_tower="minilm",
               image_size=64, batch_size=16, steps=200, lr=1e-3, workers=0, threads=1, save_every=200,
               val_every=200, log_every=10, quiet=True, seed=0)
    cfg.update(kw)
    return train(TrainConfig(**cfg))


@pytest.mark.slow
def test_old_setup_collapses_and_the_defaults_learn_success(metaworld, tmp_path, capsys):
    # issue 10's run: tiny ViT, zero-initialised score head, alpha 33 from step 0, random batches
    old = _train(metaworld, tmp_path / "old", clip="tiny", batch_sampler="random",
                 model_overrides={"head_init_std": 0.0})
    err = capsys.readouterr().err
    new = _train(metaworld, tmp_path / "new", clip="conv")
    print("\nold:", {k: round(v, 4) for k, v in old.items() if k.startswith("val_")})
    print("new:", {k: round(v, 4) for k, v in new.items() if k.startswith("val_")})
    # the old critic scores frame positions: the same curve for every video, and the trainer says so
    assert old["val_video_dependence"] < COLLAPSE_THRESHOLD
    assert "hardly depend on the video" in err
    assert old["val_v2t_acc"] <= 2 / old["val_captions"]  # chance
    # the defaults: final scores differ across videos at least as much as along one, and success is ranked
    assert new["val_video_dependence"] > 0.5
    # 24 validation videos after 200 steps: 0.79 measured with the landed device-side augmentation (0.785 with the
    # channels-last conv tower), against 0.47 for the old set-up; the bar is there to catch a collapse, not noise
    assert new["val_auroc"] > 0.75
    assert new["val_v2t_acc"] > 0.5
