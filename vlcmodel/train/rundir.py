"""The run directory `--out` of a training run: checkpoints, best/, metrics.jsonl; crash-safe.

Layout:
  checkpoints/step-NNNNNNN/  critic/ (a loadable critic), optimizer.safetensors, trainer_state.json
  best/                      the critic with the lowest validation video->text cross-entropy
  metrics.jsonl              one line per logged step and per validation
  keys-rankR.txt             (--log-keys) the training samples each rank read, in order
  .lock                      held (flock) by the one trainer writing this run (rank 0 under DDP)
  .vlcmodel-run.json         the trainer's marker: only an empty directory or one carrying it is written into
Nothing is pickled: tensors go to safetensors, everything else to JSON.

Crash safety: a checkpoint and best/ are filled in a temporary directory, fsynced (files and directories) and
swapped in whole (`vlcdata.core.fsutil.staged_dir`); an older checkpoint is removed only after the newer one is
durable, by first renaming it to a temporary name, so a kill never leaves a half-deleted checkpoint that looks
complete. `open_run` removes what crashed runs left (our temporary names only), and `trim_metrics` drops a
line torn by a kill mid-write.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import OLD_MARK, atomic_write_bytes, cleanup_tmp, fsync_dir, make_dirs, staged_dir
from vlcdata.core.lock import DirLock
from vlcdata.core.owned import claim_dir
from vlcmodel.model.checkpoint import load_critic, write_critic_files
from vlcmodel.model.critic import VideoLanguageCritic
from vlcmodel.train.optim import optimizer_tensors

CKPT_DIR = "checkpoints"
STATE_FILE = "trainer_state.json"
OPT_FILE = "optimizer.safetensors"
METRICS_FILE = "metrics.jsonl"
LOCK_FILE = ".lock"
RUN_MARKER = ".vlcmodel-run.json"


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


@contextmanager
def writing(what: Path) -> Iterator[None]:
    """A failed write (a full disk, above all) is one DataError line saying how to go on, never a traceback;
    what was written before it stays whole (every write is staged), so `--resume` continues."""
    try:
        yield
    except OSError as exc:
        hint = "free space and rerun with --resume" if exc.errno in DISK_FULL else "fix it and rerun with --resume"
        raise DataError(f"cannot write {exc.filename or what} ({exc.strerror or exc}); {hint}") from None
    except Exception as exc:  # safetensors reports a failed write (ENOSPC included) as its own SafetensorError
        if type(exc).__name__ != "SafetensorError":
            raise
        raise DataError(f"cannot write {what} ({str(exc).splitlines()[0][:200]}); free space or fix it and rerun "
                        "with --resume") from None


class RunLock(DirLock):
    """OUT/.lock, held by rank 0 for the whole run."""

    def __init__(self, out: Path) -> None:
        super().__init__(Path(out) / LOCK_FILE, out, "trainer")


def open_run(out: Path) -> RunLock:
    """Create OUT (or reopen one carrying our marker: any other non-empty directory is refused, the data
    commands' rule), lock it, and remove the temporaries crashed runs left in it (only names we make)."""
    claim_dir(out, RUN_MARKER, "vlcmodel", "training run")
    try:
        make_dirs(out)
        lock = RunLock(out)
    except PermissionError:
        raise UserError(f"--out {out} is not writable") from None
    except OSError as exc:
        raise UserError(f"--out {out}: {exc.strerror}") from None
    removed = cleanup_tmp(out)
    if removed:
        print(f"removed {removed} temporary file(s) or folder(s) left in {out} by an interrupted run", file=sys.stderr)
    return lock


def checkpoint_dirs(out: Path) -> list[Path]:
    """Complete checkpoints (only whole ones are ever swapped in), oldest first."""
    root = out / CKPT_DIR
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob("step-*") if (p / STATE_FILE).is_file())


def save_checkpoint(out: Path, critic: VideoLanguageCritic, opt: torch.optim.Optimizer, state: dict[str, Any],
                    keep: int, rng: dict[str, torch.Tensor] | None = None) -> Path:
    """`rng`: every rank's generator states (`rng.rankR.torch`, `rng.rankR.cuda`), saved with the optimizer."""
    final = out / CKPT_DIR / f"step-{state['step']:07d}"
    with writing(final), staged_dir(final) as tmp:
        (tmp / "critic").mkdir()
        write_critic_files(critic, tmp / "critic", {"step": state["step"], "objective": state["config"]["objective"],
                                                    **({"mixture": state["mixture"]} if "mixture" in state else {})})
        tensors, opt_meta = optimizer_tensors(opt)
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                tensors[f"rng.cuda.{i}"] = s
        tensors.update(rng or {})
        save_file(tensors, str(tmp / OPT_FILE))
        (tmp / STATE_FILE).write_text(json.dumps({**state, "optimizer": opt_meta}, indent=1, default=float))
    for old in checkpoint_dirs(out)[:-max(1, keep)]:  # only now that the new one is durable
        doomed = old.with_name(f"{OLD_MARK}{os.getpid()}-{old.name}")
        with writing(old):
            os.replace(old, doomed)  # atomic: the checkpoint is gone whole before its files are
            fsync_dir(old.parent)
        shutil.rmtree(doomed, ignore_errors=True)
    return final


def load_checkpoint(ckpt: Path, older: Path | None) -> tuple[dict[str, Any], VideoLanguageCritic, dict[str, Any]]:
    """(trainer state, critic, optimizer + RNG tensors) of a checkpoint; one UserError line naming the damaged
    file (and how to fall back to `older`) when any part cannot be read."""
    hint = (f"; delete {ckpt} to resume from {older.name}" if older is not None else
            "; start a new run in a new --out")
    try:
        state = safejson.load_file(ckpt / STATE_FILE)
        if not isinstance(state, dict) or not isinstance(state.get("step"), int):
            raise DataError(f"{ckpt / STATE_FILE}: not a trainer state")
    except DataError as exc:
        raise UserError(f"damaged checkpoint: {exc}{hint}") from None
    try:
        critic = load_critic(ckpt / "critic")
    except UserError as exc:
        raise UserError(f"damaged checkpoint: {exc}{hint}") from None
    try:
        tensors = load_file(str(ckpt / OPT_FILE)) if state["step"] else {}
    except Exception as exc:  # safetensors' own error types for a torn file
        raise UserError(f"damaged checkpoint: {ckpt / OPT_FILE} ({str(exc).splitlines()[0]}){hint}") from None
    return state, critic.train(), tensors


def save_best(out: Path, critic: VideoLanguageCritic, step: int, metrics: dict[str, float]) -> None:
    """Replace best/ in one atomic step (never a moment without a whole best/)."""
    with writing(out / "best"), staged_dir(out / "best") as tmp:
        write_critic_files(critic, tmp, {"step": step, "metrics": metrics})


def append_metrics(path: Path, row: dict[str, Any]) -> None:
    with writing(path), open(path, "a") as fh:
        fh.write(json.dumps(row, sort_keys=True) + "\n")  # one write: a kill tears at most this line


def trim_metrics(path: Path, step: int) -> None:
    """On resume, drop rows logged after the checkpoint (they will be logged again), and a last line torn by a
    kill mid-write (said on stderr). Any other unreadable line is an error: only a crash tears the last line."""
    if not path.is_file():
        return
    lines = path.read_text(errors="replace").split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not isinstance(row, dict):
            if all(not rest.strip() for rest in lines[i + 1:]):
                print(f"{path}: dropped a torn last line (an interrupted write): {line[:60]!r}", file=sys.stderr)
                break
            raise UserError(f"{path}: line {i + 1} is not a JSON object; fix or remove that line to resume")
        if row.get("step", 0) <= step:
            rows.append(line)
    with writing(path):
        atomic_write_bytes(path, "".join(r + "\n" for r in rows).encode())
