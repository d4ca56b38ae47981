"""The run directory `--out` of a training run: checkpoints, best/, metrics.jsonl.

Layout:
  checkpoints/step-NNNNNNN/  critic/ (a loadable critic), optimizer.safetensors, trainer_state.json
  best/                      the critic with the lowest validation video->text cross-entropy
  metrics.jsonl              one line per logged step and per validation
  keys-rankR.txt             (--log-keys) the training samples each rank read, in order
Nothing is pickled: tensors go to safetensors, everything else to JSON.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from vlcdata.core.fsutil import atomic_write_bytes
from vlcmodel.checkpoint import replace_dir, write_critic_files
from vlcmodel.model import VideoLanguageCritic
from vlcmodel.optim import optimizer_tensors

CKPT_DIR = "checkpoints"
STATE_FILE = "trainer_state.json"
OPT_FILE = "optimizer.safetensors"


def checkpoint_dirs(out: Path) -> list[Path]:
    """Complete checkpoints (trainer_state.json is written last), oldest first."""
    root = out / CKPT_DIR
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob("step-*") if (p / STATE_FILE).is_file())


def save_checkpoint(out: Path, critic: VideoLanguageCritic, opt: torch.optim.Optimizer, state: dict[str, Any],
                    keep: int) -> Path:
    final = out / CKPT_DIR / f"step-{state['step']:07d}"
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=final.parent))
    try:
        (tmp / "critic").mkdir()
        write_critic_files(critic, tmp / "critic", {"step": state["step"], "objective": state["config"]["objective"]})
        tensors, opt_meta = optimizer_tensors(opt)
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                tensors[f"rng.cuda.{i}"] = s
        save_file(tensors, str(tmp / OPT_FILE))
        (tmp / STATE_FILE).write_text(json.dumps({**state, "optimizer": opt_meta}, indent=1, default=float))
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in checkpoint_dirs(out)[:-max(1, keep)]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def save_best(out: Path, critic: VideoLanguageCritic, step: int, metrics: dict[str, float]) -> None:
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=out))
    try:
        write_critic_files(critic, tmp, {"step": step, "metrics": metrics})
        replace_dir(tmp, out / "best")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def append_metrics(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(row, sort_keys=True) + "\n")


def trim_metrics(path: Path, step: int) -> None:
    """On resume, drop rows logged after the checkpoint (they will be logged again)."""
    if not path.is_file():
        return
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    atomic_write_bytes(path, "".join(r + "\n" for r in rows).encode())
