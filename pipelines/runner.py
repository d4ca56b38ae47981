"""A minimal recipe runner: ordered shell-free steps, each skipped once its completion marker is current.

A step is (name, argv). After its command exits 0 the runner writes ROOT/.pipeline/NAME.json holding the
argv; a rerun skips a step whose marker holds the same argv (a changed setting reruns it). The commands
themselves resume interrupted work (dataset generation, training with --resume, SAC checkpoints), so a
step killed half-way continues where it stopped. Recipes are generators: a step may depend on files the
earlier steps wrote (e.g. which tasks the dense reward solves).
"""

from __future__ import annotations

import ctypes
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from vlcdata.core.fsutil import atomic_write_json


@dataclass
class Step:
    name: str
    argv: list[str]


class StepFailed(RuntimeError):
    pass


_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """preexec_fn: the child gets SIGKILL when its parent dies, so a kill -9 of a recipe (not only of its
    process group) stops its steps too, and a rerun never runs beside a step still writing."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: the children outlive a killed parent
        pass


def marker(root: Path, step: Step) -> Path:
    return root / ".pipeline" / f"{step.name.replace('/', '_')}.json"


def is_done(root: Path, step: Step) -> bool:
    path = marker(root, step)
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("argv") == step.argv
    except (OSError, ValueError):
        return False


def run(recipe: str, root: Path, steps: Iterator[Step], *, dry_run: bool = False, force: bool = False) -> int:
    """Run the steps in order; returns how many ran. Raises StepFailed on the first failing command."""
    ran = 0
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    for step in steps:
        shown = shlex.join(step.argv)
        if not force and is_done(root, step):
            print(f"[{recipe}] skip {step.name} (complete)", flush=True)
            continue
        print(f"[{recipe}] run  {step.name}: {shown}", flush=True)
        if dry_run:
            continue
        t0 = time.time()
        rc = subprocess.call(step.argv, env=env, preexec_fn=die_with_parent)
        if rc != 0:
            raise StepFailed(f"step {step.name} failed (exit {rc}): {shown}")
        atomic_write_json(marker(root, step), {"argv": step.argv, "seconds": round(time.time() - t0, 1)})
        print(f"[{recipe}] done {step.name} in {time.time() - t0:.0f}s", flush=True)
        ran += 1
    return ran


def tool(name: str) -> list[str]:
    """The project's console scripts, run by this interpreter (works without an activated venv)."""
    module = {"vlcdata": "vlcdata.cli", "vlcmodel": "vlcmodel"}[name]
    return [sys.executable, "-m", module]
