"""Issue 12, what a run may touch: OUT's fingerprint, --overwrite, inputs, the lock, safe names, durable writes."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ListedUnits, synthetic_episode
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core import fsutil
from vlcdata.core.episode import MAX_KEY, Episode, InvalidEpisode, make_key
from vlcdata.core.errors import UserError
from vlcdata.pipeline.job import DatasetJob, RunFailed, write_dataset
from vlcdata.pipeline.outdir import OutLock, prepare_out_dir
from vlcdata.pipeline.units import WorkUnit

REPO = Path(__file__).resolve().parents[1]


class Units(ListedUnits):
    """Episodes i in payload["ids"]; payload["split"] overrides the split of every episode (data-derived)."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        for i in unit.payload["ids"]:
            ep = synthetic_episode(i)
            if "split" in unit.payload:
                ep.split = unit.payload["split"]  # as a hostile source would hand it over, after construction
            writer.add(ep)


def job(out: Path, *, units: list[WorkUnit] | None = None, **kw) -> DatasetJob:
    units = units or [WorkUnit(u, f"u{u}", {"ids": [2 * u, 2 * u + 1]}) for u in range(2)]
    return DatasetJob(out_dir=out, source=Units(units), units=units, fingerprint=kw.pop("fingerprint", {"t": 1}),
                      command="test", frame_info={"stored_frames": 8, "height": 32, "width": 32}, workers=0,
                      quiet=True, **kw)


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ---- --overwrite deletes only what is ours --------------------------------------------------------------------

def test_overwrite_refuses_a_directory_without_our_fingerprint(tmp_path):
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "main.tex").write_text("\\documentclass{article}")
    with pytest.raises(UserError, match=r"^refusing --overwrite: --out .* holds no vlcdata run fingerprint"):
        write_dataset(job(thesis, overwrite=True))
    assert tree(thesis) == {"main.tex": b"\\documentclass{article}"}
    # a damaged fingerprint is not ours either: refused, nothing deleted
    (thesis / ".vlcdata").mkdir()
    (thesis / ".vlcdata" / "run.json").write_text('{"fingerprint": ')
    with pytest.raises(UserError, match="damaged run fingerprint"):
        write_dataset(job(thesis, overwrite=True))
    (thesis / ".vlcdata" / "run.json").write_text("[1, 2]")
    with pytest.raises(UserError, match="not a vlcdata run fingerprint"):
        write_dataset(job(thesis, overwrite=True))
    assert (thesis / "main.tex").is_file()


def test_overwrite_replaces_our_own_dataset_and_keeps_symlink_targets(tmp_path):
    out = tmp_path / "ds"
    write_dataset(job(out))
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("mine")
    (out / "link").symlink_to(outside, target_is_directory=True)
    m = write_dataset(job(out, fingerprint={"t": 2}, overwrite=True))
    assert m["totals"]["episodes"] == 4 and not (out / "link").exists()
    assert (outside / "keep.txt").read_text() == "mine"  # the symlink was removed, never followed
    assert json.loads((out / ".vlcdata" / "run.json").read_text()) == {"tool": "vlcdata", "fingerprint": {"t": 2}}


@pytest.mark.parametrize("where", ["equal", "inside", "contains"])
def test_out_must_lie_apart_from_every_input(tmp_path, where):
    src = tmp_path / "parent" / "src"
    src.mkdir(parents=True)
    (src / "data.bin").write_bytes(b"source")
    out = {"equal": src, "inside": src / "out", "contains": tmp_path / "parent"}[where]
    word = {"equal": "is the input", "inside": "lies inside the input", "contains": "contains the input"}[where]
    with pytest.raises(UserError, match=f"{word} --root"):
        write_dataset(job(out, inputs=(("--root", src),), overwrite=True))
    assert tree(tmp_path / "parent") == {"src/data.bin": b"source"}
    write_dataset(job(tmp_path / "elsewhere", inputs=(("--root", src), ("--data-dir", "gs://bucket/x"))))


def test_cli_refuses_out_overlapping_the_source_and_overwrite_of_foreign_dirs(tmp_path):
    runner = CliRunner()
    root = tmp_path / "vlm"
    (root / "train").mkdir(parents=True)
    (root / "train" / "keep.txt").write_text("source")
    res = runner.invoke(app, ["ingest", "vlmbench", "--root", str(root), "--out", str(root), "--overwrite"])
    assert res.exit_code == 2 and res.output.startswith("error: --out") and "is the input --root" in res.output
    assert res.output.count("\n") == 1 and (root / "train" / "keep.txt").read_text() == "source"
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "main.tex").write_text("x")
    res = runner.invoke(app, ["generate", "metaworld", "--tasks", "reach-v3", "--successes", "1", "--failures", "0",
                              "--frames", "2", "--resolution", "16", "--out", str(thesis), "--overwrite", "--quiet"])
    assert res.exit_code == 2 and "refusing --overwrite" in res.output and (thesis / "main.tex").read_text() == "x"


def test_a_run_that_stores_no_episode_fails(tmp_path):
    class NoneStored(ListedUnits):
        def read_unit(self, unit, writer):
            writer.reject("item 0", "unreadable")

    units = [WorkUnit(0, "u0", {})]
    j = job(tmp_path / "ds", units=units, max_bad=1.0)
    j.source = NoneStored(units)
    with pytest.raises(RunFailed, match=r"^no episode was stored \(1 items rejected; first: item 0: unreadable\); "
                                        r"rejected items are kept as rejected by a rerun: --overwrite retries them$"):
        write_dataset(j)
    assert not (tmp_path / "ds" / "manifest.json").exists()


# ---- names from data ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("split", ["../../escape", "/tmp/abs", "a/b", "..", "", "x" * 65, "sp ace"])
def test_unsafe_splits_are_rejected_and_nothing_is_written_outside_out(tmp_path, split):
    sandbox = tmp_path / "sandbox"
    out = sandbox / "a" / "b" / "out"
    units = [WorkUnit(0, "bad", {"ids": [0], "split": split}), WorkUnit(1, "good", {"ids": [1, 2]})]
    m = write_dataset(job(out, units=units))
    assert m["totals"]["episodes"] == 2 and len(m["rejected"]) == 1
    assert "is not a safe name" in m["rejected"][0]["reason"]
    assert {p.relative_to(sandbox).parts[:3] for p in sandbox.rglob("*") if p.is_file()} == {("a", "b", "out")}
    assert not Path("/tmp/abs-000000.tar").exists()


def test_episode_names_are_checked_and_long_keys_stay_stable():
    with pytest.raises(InvalidEpisode, match="split '../x' is not a safe name"):
        Episode(key="k", source="s", dataset="d", split="../x", caption="c", success=True, task="t",
                frames=np.zeros((1, 2, 2, 3), np.uint8), frame_steps=[0], num_steps=1, fps=1.0, embodiment="e",
                camera="c")
    with pytest.raises(ValueError, match="key 'a.b' is not a safe name"):  # InvalidEpisode is a ValueError too
        dataclasses.replace(synthetic_episode(0), key="a.b")
    long = make_key("openx", "d" * 120, "train", 7)
    assert len(long) == MAX_KEY and long == make_key("openx", "d" * 120, "train", 7)
    assert long != make_key("openx", "d" * 121, "train", 7)
    assert make_key("vlmbench", "pick", "train", "variation0-episode1") == "vlmbench_pick_train_variation0-episode1"


def test_checked_path_keeps_names_inside_their_directory(tmp_path):
    root = tmp_path / "out"
    root.mkdir()
    (root / "sub").mkdir()
    assert fsutil.checked_path(root, "sub/train-000000.tar") == root / "sub" / "train-000000.tar"
    for bad in ("../x", "/etc/passwd", "a/../../x", ".", ""):
        with pytest.raises(fsutil.UnsafePath):
            fsutil.checked_path(root, bad)
    (root / "escape").symlink_to(tmp_path, target_is_directory=True)
    with pytest.raises(fsutil.UnsafePath, match="leads outside"):
        fsutil.checked_path(root, "escape/x.tar")


# ---- one run at a time ----------------------------------------------------------------------------------------

def test_a_second_concurrent_run_is_refused_and_a_dead_runs_lock_is_taken_over(tmp_path):
    out = tmp_path / "ds"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys, time\n"
         f"os.makedirs({str(out / '.vlcdata')!r}, exist_ok=True)\n"
         f"fd = os.open({str(out / '.vlcdata' / 'lock')!r}, os.O_RDWR | os.O_CREAT)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\nos.write(fd, str(os.getpid()).encode())\nprint('locked', flush=True)\n"
         "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(UserError, match=rf"being written by another vlcdata run \(pid {holder.pid}\)"):
            write_dataset(job(out))
    finally:
        holder.kill()
        holder.wait()
    assert (out / ".vlcdata" / "lock").read_text() == str(holder.pid)  # stale: its process is dead
    assert write_dataset(job(out))["totals"]["episodes"] == 4
    lock = prepare_out_dir(out, {"t": 1})
    try:
        fd = os.open(out / ".vlcdata" / "lock", os.O_RDWR)
        with pytest.raises(BlockingIOError):
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held for the whole run
        os.close(fd)
    finally:
        lock.release()
    with OutLock(out):
        pass


# ---- crash safety ---------------------------------------------------------------------------------------------

def test_resume_checks_checksums_not_only_sizes(tmp_path):
    out = tmp_path / "ds"
    clean = write_dataset(job(out))
    shard = out / clean["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[1500] ^= 0x01  # same size, different bytes
    shard.write_bytes(bytes(data))
    (out / "manifest.json").unlink()
    assert write_dataset(job(out))["shards"] == clean["shards"]
    assert fsutil.sha256_file(shard) == clean["shards"][0]["sha256"]


def test_damaged_done_records_are_redone_not_tracebacks(tmp_path):
    out = tmp_path / "ds"
    clean = write_dataset(job(out))
    for damage in ('{"index": 0', "[1, 2]", '{"index": 0, "uid": "u0", "payload": {"ids": [0, 1]}, "files": 3}',
                   "[" * 100_000 + "]" * 100_000, '{"index": 0, "n": ' + "9" * 5000 + "}"):
        (out / ".vlcdata" / "done" / "000000.json").write_text(damage)
        assert write_dataset(job(out))["shards"] == clean["shards"]


def test_stale_temporaries_are_removed_only_when_they_are_ours(tmp_path):
    out = tmp_path / "ds"
    write_dataset(job(out))
    outside = tmp_path / "victim.txt"
    outside.write_text("keep")
    ours_files = [out / ".tmp-4242-train-000001.tar", out / ".vlcdata" / "done" / ".tmp-17-000001.json"]
    ours_dirs = [out / ".tmp-ab12cd_4", out / ".old-99-best"]  # staged_dir (mkdtemp) and replace_dir leftovers
    for p in ours_files:
        p.write_bytes(b"partial")
    for p in ours_dirs:
        p.mkdir()
        (p / "x").write_bytes(b"partial")
    ours = ours_files + ours_dirs
    theirs = [out / ".tmp-notes.txt", out / "tmp-1-x.tar.bak"]
    for p in theirs:
        p.write_text("user")
    (out / ".tmp-5-link").symlink_to(outside)
    assert fsutil.cleanup_tmp(out) == 4
    assert not any(p.exists() for p in ours) and all(p.read_text() == "user" for p in theirs)
    assert (out / ".tmp-5-link").is_symlink() and outside.read_text() == "keep"


def test_commits_fsync_the_file_and_its_directory(tmp_path, monkeypatch):
    import stat

    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)), real(fd)))
    fsutil.atomic_write_bytes(tmp_path / "new" / "a.bin", b"x")
    assert synced == [True, False, True]  # the new directory's parent, the file, then the renamed-into directory


@pytest.mark.parametrize("exchange", [True, False])
def test_replace_dir_swaps_whole_directories(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(fsutil, "_exchange", lambda a, b: False)
    target = tmp_path / "best"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with fsutil.staged_dir(target) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best"]  # no .tmp-/.old- left behind


def test_a_killed_lock_holder_never_blocks_a_rerun(tmp_path):
    """SIGKILL a real run while it holds the lock; the next run starts at once and completes."""
    out = tmp_path / "ds"
    code = ("import sys, time\nsys.path.insert(0, 'tests')\nfrom test_trust_outdir import job\n"
            "from vlcdata.pipeline.outdir import prepare_out_dir\n"
            f"lock = prepare_out_dir({str(out)!r}, {{'t': 1}})\nprint('holding', flush=True)\ntime.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.stdout.readline().strip() == "holding"
    proc.kill()
    proc.wait()
    t0 = time.monotonic()
    assert write_dataset(job(out))["totals"]["episodes"] == 4 and time.monotonic() - t0 < 30
