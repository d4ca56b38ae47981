"""Fault campaign for `vlcmodel train` (issue 12): kill -9 at random points, a torn file at every trainer write
site, a full disk, bad samples, damaged checkpoints; every resumed run must end with the uninterrupted run's
weights bit for bit (checkpoint, optimizer state, best/), and every refusal is one `error:` line.

Counts (faults injected / survived / steps lost) are printed at the end of the session (tests/conftest.py),
like the data campaign's. The default run keeps a fast subset (2 kills, the main write sites, two full-disk
sites); the 20-kill campaign and the other sites are slow.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import subprocess
import sys
import tarfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import torch
from conftest import write_toy_train_val
from hostile import kill_after, wait_until_holding
from safetensors.torch import load_file
from typer.testing import CliRunner

from vlcdata.core import fsutil
from vlcdata.core.errors import DataError
from vlcmodel.cli import app
from vlcmodel.train import rundir
from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.rundir import checkpoint_dirs

REPO = Path(__file__).resolve().parents[1]
TALLY: dict[str, Counter] = defaultdict(Counter)  # campaign -> injected, survived, lost (steps), redone (steps)
STEPS, SAVE_EVERY, VAL_EVERY = 9, 3, 3


def summary_lines() -> list[str]:
    """What conftest prints at the end of the session."""
    lines, total = [], Counter()
    for name, c in sorted(TALLY.items()):
        total.update(c)
        lines.append(f"{name:<34} injected {c['injected']:>4}  survived {c['survived']:>4}  steps lost {c['lost']}  "
                     f"(steps redone after the fault: {c['redone']})")
    if TALLY:
        lines.append(f"{'all (train)':<34} injected {total['injected']:>4}  survived {total['survived']:>4}  "
                     f"steps lost {total['lost']}")
    return lines


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_train_val(tmp_path_factory.mktemp("toy"), train=(24, 2), val=(8, 1), stored=8, size=32)


def settings(toy: Path, out: Path) -> dict:
    return dict(out=str(out), shards=f"{toy}/train/train-*.tar", val_shards=f"{toy}/val/val-*.tar", clip="tiny",
                image_size=32, batch_size=4, steps=STEPS, warmup=2, lr=1e-3, workers=0, shuffle_buffer=8,
                save_every=SAVE_EVERY, val_every=VAL_EVERY, log_every=1, keep=2, quiet=True, seed=0)


def cli_args(toy: Path, out: Path, **kw) -> list[str]:
    args = ["train"]
    for k, v in {**settings(toy, out), **kw}.items():
        if k == "quiet":
            args.append("-q")
        elif v is not None:
            args += [f"--{k.replace('_', '-')}", str(v)]
    return args


def weights(out: Path) -> dict[str, torch.Tensor]:
    """Everything a run's result is made of: the last checkpoint's critic and optimizer tensors, and best/."""
    ckpt = checkpoint_dirs(out)[-1]
    tensors = {f"critic/{k}": v for k, v in load_file(str(ckpt / "critic" / "model.safetensors")).items()}
    tensors.update({f"opt/{k}": v for k, v in load_file(str(ckpt / "optimizer.safetensors")).items()})
    tensors.update({f"best/{k}": v for k, v in load_file(str(out / "best" / "model.safetensors")).items()})
    return tensors


def losses(out: Path) -> list[tuple[int, float]]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in rows if "loss" in r]


@pytest.fixture(scope="module")
def clean(toy, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "run"
    train(TrainConfig(**settings(toy, out)))
    return out


def check_same(campaign: str, injected: int, out: Path, clean: Path, redone: int = 0) -> None:
    """Tally one comparison: survived when the resumed run's result equals the clean run's bit for bit."""
    a, b = weights(out), weights(clean)
    same = a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    state = json.loads((checkpoint_dirs(out)[-1] / "trainer_state.json").read_text())
    lost = STEPS - state["step"]
    rows_ok = losses(out) == losses(clean)  # every step logged once, with the same loss
    TALLY[campaign].update(injected=injected, survived=injected if same and rows_ok and not lost else 0, lost=lost,
                           redone=redone)
    assert lost == 0 and rows_ok, (lost, losses(out))
    assert same, [k for k in a if not torch.equal(a[k], b.get(k, torch.empty(0)))][:4]
    assert not [p for p in out.rglob("*") if fsutil.is_our_temporary(p)]


# ---- settings once; --resume compares them ----------------------------------------------------------------------

def test_the_cli_builds_the_same_config_as_the_dataclass_defaults(monkeypatch, tmp_path):
    seen = []
    monkeypatch.setattr("vlcmodel.train.loop.train", lambda cfg: seen.append(cfg) or {})
    res = CliRunner().invoke(app, ["train", "--out", str(tmp_path), "--shards", "x.tar", "-q"])
    assert res.exit_code == 0, res.output
    assert seen == [TrainConfig(out=str(tmp_path), shards="x.tar", quiet=True)]
    res = CliRunner().invoke(app, ["train", "--help"])
    for flag in ("--max-bad", "--batch-size", "--no-augment", "--quiet", "-q", "--resume"):
        assert flag in res.output


def test_resume_refuses_a_changed_setting_in_one_line_and_accepts_steps(toy, tmp_path):
    out = tmp_path / "run"
    train(TrainConfig(**settings(toy, out), stop_at=3))
    res = CliRunner().invoke(app, [*cli_args(toy, out, lr=2e-3, batch_size=2), "--resume"])
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert res.output.startswith(f"error: --resume: {out} was trained with other settings (--batch-size 4 -> 2; "
                                 "--lr 0.001 -> 0.002)"), res.output
    res = CliRunner().invoke(app, [*cli_args(toy, out, steps=4, log_every=2, keep=3), "--resume"])
    assert res.exit_code == 0, res.output
    assert [p.name for p in checkpoint_dirs(out)] == ["step-0000003", "step-0000004"]


def test_a_setting_added_later_resumes_runs_saved_before_it(toy, tmp_path):
    out = tmp_path / "run"
    train(TrainConfig(**settings(toy, out), stop_at=3))
    state_file = checkpoint_dirs(out)[-1] / "trainer_state.json"
    state = json.loads(state_file.read_text())
    del state["config"]["max_bad"]  # as written before --max-bad existed
    state_file.write_text(json.dumps(state))
    train(TrainConfig(**settings(toy, out), resume=True))
    assert json.loads((checkpoint_dirs(out)[-1] / "trainer_state.json").read_text())["step"] == STEPS


# ---- torn files ---------------------------------------------------------------------------------------------------

FAST_SITES = ("checkpoints/step-0000006/trainer_state.json", "best/model.safetensors", "metrics.jsonl", "old")


def test_a_crash_at_the_main_trainer_write_sites_resumes_bit_identical(toy, tmp_path, monkeypatch, clean):
    """The fast subset of the next test: a torn trainer_state.json, best/ weights, metrics line; an old checkpoint
    half-deleted."""
    write_site_campaign(toy, tmp_path, monkeypatch, clean, FAST_SITES)


@pytest.mark.slow
def test_a_crash_at_every_trainer_write_site_resumes_bit_identical(toy, tmp_path, monkeypatch, clean):
    write_site_campaign(toy, tmp_path, monkeypatch, clean, None)


def write_site_campaign(toy: Path, tmp_path: Path, monkeypatch, clean: Path, only: tuple[str, ...] | None) -> None:
    """Freeze the run directory as a kill would leave it at every write: each file of a staged checkpoint and of
    a staged best/ torn in half, a metrics line torn, an old checkpoint renamed away but not yet deleted. Resume
    each frozen copy; each must end with the clean run's bytes."""
    live = tmp_path / "live"
    frozen: list[tuple[str, Path]] = []

    def freeze(tag: str) -> Path:
        copy = tmp_path / f"crash{len(frozen):03d}"
        shutil.copytree(live, copy, symlinks=True)
        frozen.append((tag, copy))
        return copy

    real_replace = fsutil.replace_dir

    def staged(new: Path, target: Path) -> None:
        site = Path(target).relative_to(live).as_posix()
        if site == "best" or site == f"checkpoints/step-{2 * SAVE_EVERY:07d}":  # every file of these stagings
            for f in sorted(p for p in Path(new).rglob("*") if p.is_file()):
                copy = freeze(f"{site}/{f.relative_to(new).as_posix()}")
                torn = copy / Path(new).relative_to(live) / f.relative_to(new)
                torn.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        real_replace(new, target)

    real_rmtree = shutil.rmtree

    class Shutil:
        @staticmethod
        def rmtree(path, ignore_errors=False):
            if Path(path).name.startswith(fsutil.OLD_MARK) and not any(t == "old" for t, _ in frozen):
                freeze("old")
            real_rmtree(path, ignore_errors=ignore_errors)

    real_append = rundir.append_metrics

    def append(path: Path, row: dict) -> None:
        real_append(path, row)
        if row.get("step") == 4 and "loss" in row:
            copy = freeze("metrics.jsonl")
            with open(copy / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps({"step": 5, "loss": 1.0})[:9])

    with monkeypatch.context() as m:
        m.setattr(fsutil, "replace_dir", staged)
        m.setattr(rundir, "shutil", Shutil)
        m.setattr("vlcmodel.train.loop.append_metrics", append)
        train(TrainConfig(**settings(toy, live)))
    tags = [t for t, _ in frozen]
    assert {"checkpoints/step-0000006/optimizer.safetensors", "checkpoints/step-0000006/trainer_state.json",
            "checkpoints/step-0000006/critic/model.safetensors", "checkpoints/step-0000006/critic/config.json",
            "best/model.safetensors", "best/config.json", "metrics.jsonl", "old"} <= set(tags), tags
    for tag, copy in frozen:
        if only is None or tag in only:
            train(TrainConfig(**settings(toy, copy), resume=True))
            check_same("torn file at a write site", 1, copy, clean)
        real_rmtree(copy)


SLOW = pytest.mark.slow


@pytest.mark.parametrize("rel", ["critic/model.safetensors", pytest.param("critic/config.json", marks=SLOW),
                                 pytest.param("critic/tokenizer.json", marks=SLOW),
                                 pytest.param("optimizer.safetensors", marks=SLOW), "trainer_state.json"])
def test_a_torn_final_checkpoint_file_is_one_error_line_and_the_older_checkpoint_resumes(toy, tmp_path, clean, rel):
    """A committed file cut in half (a disk that lost a write): refused in one line naming it and the way on;
    following that advice resumes from the older checkpoint to the clean run's result."""
    out = tmp_path / "run"
    train(TrainConfig(**settings(toy, out), stop_at=2 * SAVE_EVERY))
    newest = checkpoint_dirs(out)[-1]
    (newest / rel).write_bytes((newest / rel).read_bytes()[: (newest / rel).stat().st_size // 2])
    res = CliRunner().invoke(app, [*cli_args(toy, out), "--resume"])
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert res.output.startswith("error: damaged checkpoint: ") and rel.split("/")[-1] in res.output, res.output
    assert res.output.rstrip().endswith(f"; delete {newest} to resume from step-{SAVE_EVERY:07d}"), res.output
    shutil.rmtree(newest)
    train(TrainConfig(**settings(toy, out), resume=True))
    check_same("torn final checkpoint file", 1, out, clean, redone=SAVE_EVERY)


def test_a_torn_last_metrics_line_is_dropped_with_a_note(toy, tmp_path, clean, capfd):
    out = tmp_path / "run"
    train(TrainConfig(**settings(toy, out), stop_at=SAVE_EVERY))
    with open(out / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 4, "lo')
    capfd.readouterr()
    train(TrainConfig(**settings(toy, out), resume=True))
    assert "dropped a torn last line" in capfd.readouterr().err
    check_same("torn metrics.jsonl line", 1, out, clean)


# ---- a full disk --------------------------------------------------------------------------------------------------

SITES = {  # where a write fails: (module attribute patched, the path its calls write, which such call fails)
    "optimizer.safetensors": ("vlcmodel.train.rundir.save_file", "/checkpoints/", 2),
    "critic weights (checkpoint)": ("vlcmodel.model.checkpoint.save_model", "/checkpoints/", 2),
    "critic weights (best/)": ("vlcmodel.model.checkpoint.save_model", "/run/.tmp-", 1),
    "metrics.jsonl": ("vlcmodel.train.rundir.open", "metrics.jsonl", 5),
}


@pytest.mark.parametrize("site", [s if s in ("optimizer.safetensors", "metrics.jsonl") else
                                  pytest.param(s, marks=SLOW) for s in SITES])
def test_a_full_disk_is_one_error_line_and_a_rerun_with_space_completes(toy, tmp_path, monkeypatch, clean, site):
    target, where, nth = SITES[site]
    module, name = target.rsplit(".", 1)
    real = getattr(sys.modules[module], name, open)
    calls = []

    def full(*args, **kwargs):
        path = str(args[0] if name == "open" else args[1])
        calls.extend([path] if where in path else [])
        if where in path and len(calls) == nth:
            raise OSError(errno.ENOSPC, "No space left on device", path)
        return real(*args, **kwargs)

    out = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(sys.modules[module], name, full, raising=False)
        res = CliRunner().invoke(app, cli_args(toy, out))
    # the training's own warnings may come before it; the failure itself is one line, and the last
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert res.exit_code == 1 and len(errors) == 1 and "Traceback" not in res.output, res.output
    assert res.output.rstrip().splitlines()[-1] == errors[0], res.output
    assert errors[0].startswith("error: cannot write ") and errors[0].endswith(
        "(No space left on device); free space and rerun with --resume"), res.output
    res = CliRunner().invoke(app, [*cli_args(toy, out), "--resume"])
    assert res.exit_code == 0, res.output
    check_same("ENOSPC injected", 1, out, clean)


# ---- bad samples --------------------------------------------------------------------------------------------------

def _spoil(src: Path, dst: Path) -> list[str]:
    """A copy of a shard with three bad samples: an undecodable JPEG, a broken KEY.json, frames of mixed sizes."""
    import io

    from PIL import Image

    small = io.BytesIO()
    Image.new("RGB", (16, 16), (9, 9, 9)).save(small, format="JPEG")
    spoiled, seen = [], {}
    with tarfile.open(src) as tin, tarfile.open(dst, "w") as tout:
        for info in tin:
            data = tin.extractfile(info).read()
            key, ext = info.name.split(".", 1)
            order = seen.setdefault(key, len(seen))
            if order == 1 and ext == "f003.jpg":
                data = data[: len(data) // 3]
            elif order == 2 and ext == "json":
                data = data[:-7]
            elif order == 3 and ext.startswith("f") and int(ext[1:4]) % 2:
                data = small.getvalue()
            if order in (1, 2, 3) and key not in spoiled:
                spoiled.append(key)
            info.size = len(data)
            tout.addfile(info, io.BytesIO(data))
    return spoiled


@pytest.fixture(scope="module")
def spoiled_toy(toy, tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("spoiled")
    (root / "train").mkdir()
    shards = sorted((toy / "train").glob("train-*.tar"))
    keys = _spoil(shards[0], root / "train" / shards[0].name)
    for s in shards[1:]:
        shutil.copy(s, root / "train" / s.name)
    shutil.copytree(toy / "val", root / "val")
    return root, keys


def test_bad_samples_are_skipped_counted_and_resume_exactly(spoiled_toy, tmp_path):
    data, keys = spoiled_toy
    full, cut = tmp_path / "full", tmp_path / "cut"
    train(TrainConfig(**settings(data, full), max_bad=0.5, log_keys=True))
    train(TrainConfig(**settings(data, cut), max_bad=0.5, stop_at=SAVE_EVERY))
    train(TrainConfig(**settings(data, cut), max_bad=0.5, resume=True))
    a, b = weights(full), weights(cut)
    assert all(torch.equal(a[k], b[k]) for k in a)
    states = [json.loads((checkpoint_dirs(o)[-1] / "trainer_state.json").read_text())["bad_samples"]
              for o in (full, cut)]
    assert states[0] == states[1]
    trained = (full / "keys-rank0.txt").read_text().split()
    assert states[0]["read"] == len(trained) + states[0]["bad"] and states[0]["bad"] >= 3, states[0]
    assert keys[1] not in trained  # the broken KEY.json never reaches a batch
    reasons = {"undecodable JPEG", "invalid JSON", "frames of mixed sizes"}
    assert any(r in states[0]["first"] for r in reasons) and "train-000000.tar" in states[0]["first"]
    assert any(k in states[0]["first"] for k in keys)


def test_too_many_bad_samples_stop_the_run_with_one_line_naming_the_first(spoiled_toy, tmp_path):
    data, keys = spoiled_toy
    res = CliRunner().invoke(app, cli_args(data, tmp_path / "run", max_bad=0.0))
    assert res.exit_code == 1, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "samples were bad (> --max-bad 0); the first: " in errors[0], res.output
    assert "train-000000.tar" in errors[0] and any(k in errors[0] for k in keys)


def test_bad_samples_read_by_a_worker_process_are_counted_too(spoiled_toy, tmp_path):
    data, _ = spoiled_toy
    with pytest.raises(DataError, match=r"^\d+ of \d+ samples were bad") as err:
        train(TrainConfig(**{**settings(data, tmp_path / "run"), "workers": 1}, max_bad=0.0))
    assert "\n" not in str(err.value)


# ---- kill -9 ------------------------------------------------------------------------------------------------------

def _cli(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "vlcmodel", *args], cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)


def _last_logged(out: Path) -> int:
    try:
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.endswith("}")]
    except (OSError, ValueError):
        return 0
    return max([r["step"] for r in rows if "loss" in r], default=0)


def kill_campaign(name: str, toy: Path, base: Path, kills: int, *, chain: int, seed: int) -> None:
    """`kills` SIGKILLs of `vlcmodel train` (its whole process group) at uniform random times over a clean run's
    training time, counted from the moment the run holds OUT's lock, in chains: each run of a chain resumes the
    previous, killed one; after a chain, one run to the end, compared with the clean run bit for bit."""
    rng = random.Random(seed)
    t0 = time.monotonic()
    proc = _cli(cli_args(toy, base / "timing"))
    wait_until_holding(proc, base / "timing" / rundir.LOCK_FILE)
    locked = time.monotonic()
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    seconds = time.monotonic() - locked
    clean = base / "timing"  # the same command, uninterrupted (threads as in every killed run)
    print(f"{name}: a clean run takes {time.monotonic() - t0:.1f}s, {seconds:.1f}s of it holding the lock")
    injected = attempt = 0
    while injected < kills:
        attempt += 1
        assert attempt <= 4 * kills, "runs kept finishing before the kill"
        out = base / f"run-{attempt}"
        in_chain = redone = 0
        while in_chain < min(chain, kills - injected):
            before = max((int(p.name[5:]) for p in checkpoint_dirs(out)), default=0)
            proc = _cli([*cli_args(toy, out), "--resume"])
            wait_until_holding(proc, out / rundir.LOCK_FILE)
            if not kill_after(proc, rng.uniform(0.0, 1.0) * seconds, poll=0.005):  # finished first: end the chain
                break
            in_chain += 1
            kept = max((int(p.name[5:]) for p in checkpoint_dirs(out)), default=0)
            redone += max(0, _last_logged(out) - kept)
            assert kept >= before
        if in_chain == 0:
            shutil.rmtree(out, ignore_errors=True)
            continue
        final = _cli([*cli_args(toy, out), "--resume"])
        _, err = final.communicate(timeout=600)
        assert final.returncode == 0, err
        injected += in_chain
        check_same(f"kill -9 ({name})", in_chain, out, clean, redone=redone)
        shutil.rmtree(out)


def test_kill_9_during_train_fast_subset(toy, tmp_path):
    kill_campaign("train, fast", toy, tmp_path, kills=2, chain=2, seed=1)


@pytest.mark.slow
def test_kill_9_at_20_random_points_during_train(toy, tmp_path):
    kill_campaign("train", toy, tmp_path, kills=20, chain=5, seed=2)
