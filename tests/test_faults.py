"""Fault campaign (issue 12): kill -9 at random points, a torn file at every write site, a full disk, and every
bad input of the issue; each run afterwards must give the uninterrupted run's bytes, or one clear error line.

Counts (faults injected / survived / episodes lost / duplicated) are tallied per campaign and printed at the
end of the session (tests/conftest.py). The default run keeps a fast subset: kills during `ingest lerobot`,
every write site of both formats, injected ENOSPC, a real full tmpfs (where a mount namespace is allowed),
and the bad inputs; the 20-kill campaigns of `generate metaworld`, `ingest openx` and `ingest lerobot` are slow.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import hostile
import pytest
from conftest import ListedUnits, synthetic_episode
from hostile import kill_after, wait_until_holding
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core import fsutil
from vlcdata.core.errors import UserError
from vlcdata.core.limits import Limits
from vlcdata.dataset.card import write_card
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.pipeline.job import DatasetJob, RunFailed, write_dataset
from vlcdata.pipeline.units import WorkUnit

REPO = Path(__file__).resolve().parents[1]
TALLY: dict[str, Counter] = defaultdict(Counter)  # campaign -> injected, survived, lost, duplicated


def summary_lines() -> list[str]:
    """What conftest prints at the end of the session."""
    lines = []
    total = Counter()
    for name, c in sorted(TALLY.items()):
        total.update({k: v for k, v in c.items() if k != "mid_run"})
        where = (f"  ({c['mid_run']} landed after the run opened OUT, {c['injected'] - c['mid_run']} "
                 "while it started)") if name.startswith("kill") else ""
        lines.append(f"{name:<34} injected {c['injected']:>4}  survived {c['survived']:>4}  "
                     f"episodes lost {c['lost']}  duplicated {c['duplicated']}{where}")
    if TALLY:
        lines.append(f"{'all':<34} injected {total['injected']:>4}  survived {total['survived']:>4}  "
                     f"episodes lost {total['lost']}  duplicated {total['duplicated']}")
    return lines


# ---- comparing a dataset with the uninterrupted one -----------------------------------------------------------

def digest(out: Path) -> dict[str, str]:
    """sha256 of every dataset file (not the run's state; the manifest and card without the command line)."""
    files = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if not p.is_file() or rel.startswith(".vlcdata/"):
            continue
        if rel == "manifest.json":
            m = json.loads(p.read_text())
            m.pop("command", None)
            files[rel] = json.dumps(m, sort_keys=True)
        elif rel == "README.md":  # the card quotes the command, whose --out differs
            files[rel] = "\n".join(line for line in p.read_text().splitlines() if " --out " not in line)
        else:
            files[rel] = fsutil.sha256_file(p)
    return files


def episode_keys(out: Path) -> list[str]:
    m = json.loads((out / "manifest.json").read_text())
    if m["storage"] == "lerobot":
        from vlcdata.formats.lerobot.stored import iter_stored_lerobot
        return [ep.key for ep in iter_stored_lerobot(out)]
    return [ep.key for f in m["shards"] for ep in iter_stored(out / f["file"])]


def score(campaign: str, injected: int, out: Path, clean: Path) -> None:
    """Tally one comparison: `injected` faults survived when OUT equals the clean run byte for byte."""
    keys, want = episode_keys(out), episode_keys(clean)
    lost, dup = len(set(want) - set(keys)), len(keys) - len(set(keys))
    same = digest(out) == digest(clean)
    TALLY[campaign].update(injected=injected, survived=injected if same and not lost and not dup else 0,
                           lost=lost, duplicated=dup)
    assert lost == 0 and dup == 0, (lost, dup)
    assert same, sorted(set(digest(out).items()) ^ set(digest(clean).items()))[:4]
    assert not [p for p in out.rglob("*") if fsutil.is_our_temporary(p)]


def snapshot(root: Path, skip: Path | None = None) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file under root, except under `skip`."""
    out = {}
    for p in root.rglob("*"):
        if p.is_file() and not (skip and (p == skip or skip in p.parents)):
            st = p.stat()
            out[p.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns)
    return out


# ---- toy jobs (in-process: every write site, ENOSPC) ----------------------------------------------------------

class Toy(ListedUnits):
    def read_unit(self, unit: WorkUnit, writer) -> None:
        for i in unit.payload["ids"]:
            writer.add(synthetic_episode(i, split="val" if i % 4 == 3 else "train", success=i % 3 != 0,
                                         num_frames=8, size=64))


def toy_job(out: Path, storage: str) -> DatasetJob:
    units = [WorkUnit(u, f"u{u}", {"ids": [3 * u, 3 * u + 1, 3 * u + 2]}) for u in range(3)]
    return DatasetJob(out_dir=out, source=Toy(units), units=units, fingerprint={"toy": storage}, command="test",
                      storage=storage, frame_info={"stored_frames": 8, "height": 64, "width": 64}, workers=0,
                      quiet=True, post_steps=(write_card,))


_COMMIT_USERS = ("vlcdata.core.fsutil", "vlcdata.formats.webdataset.writer", "vlcdata.formats.lerobot.video")


def patch_commits(monkeypatch, hook) -> None:
    """Route every commit_file (the one door of every write) through hook(tmp, final, real_commit)."""
    real = fsutil.commit_file
    for name in _COMMIT_USERS:
        __import__(name)
        monkeypatch.setattr(sys.modules[name], "commit_file", lambda tmp, final: hook(tmp, final, real))


@pytest.fixture(scope="module")
def clean_toys(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("clean")
    return {s: (write_dataset(toy_job(base / s, s)), base / s)[1] for s in ("webdataset", "lerobot")}


@pytest.mark.parametrize("storage", ["webdataset", "lerobot"])
def test_a_crash_at_every_write_site_leaves_a_torn_temporary_and_the_rerun_repairs_it(tmp_path, monkeypatch,
                                                                                      clean_toys, storage):
    """At each commit (every file any run writes), freeze OUT as a crash would leave it: everything written
    so far plus the file being written, torn in half. Rerun each frozen copy; each must finish identical."""
    frozen: list[tuple[str, Path]] = []

    def freeze(tmp, final, real):
        copy = tmp_path / f"crash{len(frozen):03d}"
        shutil.copytree(tmp_path / "live", copy, symlinks=True)
        torn = copy / Path(tmp).relative_to(tmp_path / "live")
        torn.write_bytes(Path(tmp).read_bytes()[: Path(tmp).stat().st_size // 2])
        frozen.append((Path(final).relative_to(tmp_path / "live").as_posix(), copy))
        real(tmp, final)

    with monkeypatch.context() as m:
        patch_commits(m, freeze)
        write_dataset(toy_job(tmp_path / "live", storage))
    sites = [site for site, _ in frozen]
    assert ".vlcdata/run.json" in sites and "manifest.json" in sites and "README.md" in sites
    assert any(s.startswith(".vlcdata/done/") for s in sites)
    assert any(s.endswith(".tar" if storage == "webdataset" else ".mp4") for s in sites)
    for site, copy in frozen:
        write_dataset(toy_job(copy, storage))
        assert not (copy / site).with_name(f".tmp-{os.getpid()}-{Path(site).name}").exists()
        score(f"torn temporary ({storage})", 1, copy, clean_toys[storage])
        shutil.rmtree(copy)


@pytest.mark.parametrize("storage", ["webdataset", "lerobot"])
def test_every_torn_final_file_is_detected_and_repaired_or_refused(tmp_path, clean_toys, storage):
    """Cut each file of a finished dataset in half (a disk that lost a write); rerun the same command."""
    clean = clean_toys[storage]
    files = [p.relative_to(clean).as_posix() for p in sorted(clean.rglob("*")) if p.is_file()]
    assert len(files) >= 10
    for rel in files:
        copy = tmp_path / "copy"
        shutil.copytree(clean, copy)
        (copy / rel).write_bytes((copy / rel).read_bytes()[: (copy / rel).stat().st_size // 2])
        if rel == ".vlcdata/run.json":  # the fingerprint itself: refuse, delete nothing
            before = snapshot(copy)
            with pytest.raises(UserError, match="damaged run fingerprint"):
                write_dataset(toy_job(copy, storage))
            assert snapshot(copy) == before
            TALLY[f"torn final file ({storage})"].update(injected=1, survived=1)
        else:
            write_dataset(toy_job(copy, storage))
            score(f"torn final file ({storage})", 1, copy, clean)
        shutil.rmtree(copy)


@pytest.mark.parametrize("storage", ["webdataset", "lerobot"])
def test_a_full_disk_at_every_write_site_is_a_clear_error_and_a_rerun_with_space_completes(tmp_path, monkeypatch,
                                                                                         clean_toys, storage):
    sites = []
    with monkeypatch.context() as m:
        patch_commits(m, lambda tmp, final, real: (sites.append(final), real(tmp, final)))
        write_dataset(toy_job(tmp_path / "count", storage))
    for n in range(len(sites)):
        out = tmp_path / f"full{n}"
        calls = []

        def full(tmp, final, real, n=n, calls=calls):
            calls.append(final)
            if len(calls) - 1 == n:
                raise OSError(errno.ENOSPC, "No space left on device", str(final))
            real(tmp, final)

        with monkeypatch.context() as m:
            patch_commits(m, full)
            with pytest.raises((RunFailed, UserError)) as err:
                write_dataset(toy_job(out, storage))
        msg = str(err.value)
        assert "\n" not in msg and ("no space left" in msg.lower()), msg
        assert "rerun" in msg or msg.startswith("--out"), msg
        assert not (out / "manifest.json").exists()
        write_dataset(toy_job(out, storage))
        score(f"ENOSPC injected ({storage})", 1, out, clean_toys[storage])


def test_a_full_disk_is_one_error_line_from_the_command_line(tmp_path, monkeypatch, lerobot_source):
    calls = []

    def full(tmp, final, real):
        calls.append(final)
        if str(final).endswith(".tar") and len([c for c in calls if str(c).endswith(".tar")]) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(final))
        real(tmp, final)

    out = tmp_path / "out"
    with monkeypatch.context() as m:
        patch_commits(m, full)
        res = CliRunner().invoke(app, lerobot_args(lerobot_source, out, workers=0))
    assert res.exit_code == 1 and res.output.count("\n") == 1, res.output
    assert res.output.startswith(f"error: no space left on the device of {out}: 1 of 6 units could not be "
                                 "written (first: episodes-000002-000004); free space and rerun to resume")
    assert CliRunner().invoke(app, lerobot_args(lerobot_source, out, workers=0)).exit_code == 0


def _can_mount_tmpfs() -> bool:
    if not shutil.which("unshare") or os.geteuid() != 0:
        return False
    res = subprocess.run(["unshare", "--mount", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                         capture_output=True)
    return res.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs a private mount namespace (root, unshare)")
def test_a_really_full_tmpfs_fails_clearly_and_resumes_after_it_grows(tmp_path, lerobot_source, clean_lerobot):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    run = " ".join(f"'{a}'" for a in [sys.executable, "-m", "vlcdata.cli", *lerobot_args(lerobot_source, mnt / "out",
                                                                                      workers=0)])
    script = (f"set -u; mount -t tmpfs -o size=96k tmpfs {mnt}; {run} 2>{tmp_path}/err1; echo rc1=$?; "
              f"mount -o remount,size=64m {mnt}; {run} 2>{tmp_path}/err2; echo rc2=$?; "
              f"cp -a {mnt}/out {tmp_path}/result")
    res = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", script], cwd=REPO,
                         capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert "rc1=1" in res.stdout and "rc2=0" in res.stdout, (res.stdout, res.stderr)
    err = (tmp_path / "err1").read_text().strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no space left on the device of"), err
    assert (tmp_path / "err2").read_text() == ""
    score("full tmpfs (real ENOSPC)", 1, tmp_path / "result", clean_lerobot)


# ---- kill -9 at random points ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lerobot_source(tmp_path_factory) -> Path:
    from test_lerobot import write_toy

    src = tmp_path_factory.mktemp("lerobot-src") / "toy"
    write_toy(src)
    return src


def lerobot_args(src: Path, out: Path, workers: int) -> list[str]:
    return ["ingest", "lerobot", "--root", str(src), "--out", str(out), "--frames", "8", "--resolution", "32",
            "--episodes-per-unit", "2", "--workers", str(workers), "--quiet"]


def _cli(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vlcdata.cli", *args], cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])})


def clean_run(args: list[str]) -> float:
    t0 = time.monotonic()
    proc = _cli(args)
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    return time.monotonic() - t0


def kill_campaign(name: str, make_args, clean: Path, seconds: float, base: Path, kills: int, *, chain: int = 5,
                  seed: int = 0) -> None:
    """`kills` SIGKILLs of the whole process group (workers too) at uniform random times over the clean run's
    duration, counted from the start (a quarter) or from the moment the run holds OUT's lock (the rest, so
    short runs are not all killed while importing), in chains: each run of a chain resumes the previous,
    killed one; after a chain, one run to the end, compared with the clean run. Nothing may be written
    outside OUT."""
    rng = random.Random(seed)
    injected = attempt = 0
    sandbox_before = snapshot(base)
    while injected < kills:
        attempt += 1
        assert attempt <= 4 * kills, "runs kept finishing before the kill"
        out = base / f"{name}-{attempt}"
        workers = 2 if attempt % 2 else 0
        in_chain = 0
        while in_chain < min(chain, kills - injected):
            proc = _cli(make_args(out, workers))
            if rng.random() < 0.75:  # most kills count from the moment the run holds OUT: they land in its work
                wait_until_holding(proc, out / ".vlcdata" / "lock")
            if not kill_after(proc, rng.uniform(0.05, 1.0) * seconds):  # finished first: no fault, end the chain
                break
            in_chain += 1
            lock = out / ".vlcdata" / "lock"  # holds the pid of the run that opened OUT
            opened = lock.is_file() and lock.read_text().strip() == str(proc.pid)
            TALLY[f"kill -9 ({name})"].update(mid_run=int(opened))
        if in_chain == 0:
            shutil.rmtree(out, ignore_errors=True)
            continue
        final = _cli(make_args(out, workers))
        _, err = final.communicate(timeout=900)
        assert final.returncode == 0, err
        injected += in_chain
        score(f"kill -9 ({name})", in_chain, out, clean)
        shutil.rmtree(out)
    after = snapshot(base)
    assert {k: v for k, v in after.items() if k not in sandbox_before} == {}, "files written outside OUT"


def test_kill_9_during_ingest_lerobot_fast_subset(tmp_path, lerobot_source, clean_lerobot):
    kill_campaign("ingest lerobot, fast", lambda out, w: lerobot_args(lerobot_source, out, w), clean_lerobot,
                  CLEAN_SECONDS["lerobot"], tmp_path, kills=4, chain=2, seed=1)


CLEAN_SECONDS: dict[str, float] = {}


@pytest.fixture(scope="module")
def clean_lerobot(tmp_path_factory, lerobot_source) -> Path:
    out = tmp_path_factory.mktemp("clean-lerobot") / "out"
    CLEAN_SECONDS["lerobot"] = clean_run(lerobot_args(lerobot_source, out, workers=0))
    return out


@pytest.mark.slow
def test_kill_9_at_20_random_points_during_ingest_lerobot(tmp_path, lerobot_source, clean_lerobot):
    kill_campaign("ingest lerobot", lambda out, w: lerobot_args(lerobot_source, out, w), clean_lerobot,
                  CLEAN_SECONDS["lerobot"], tmp_path, kills=20, seed=2)


MW_ARGS = ["generate", "metaworld", "--tasks", "reach-v3,button-press-topdown-v3", "--successes", "2",
           "--failures", "2", "--frames", "8", "--resolution", "64", "--val-fraction", "0.25", "--seed", "3",
           "--episodes-per-unit", "1", "--quiet"]


@pytest.mark.slow
def test_kill_9_at_20_random_points_during_generate_metaworld(tmp_path):
    clean = tmp_path / "clean"
    seconds = clean_run([*MW_ARGS, "--workers", "0", "--out", str(clean)])
    kill_campaign("generate metaworld", lambda out, w: [*MW_ARGS, "--workers", str(w), "--out", str(out)], clean,
                  seconds, tmp_path / "runs", kills=20, seed=3)


@pytest.mark.slow
def test_kill_9_at_20_random_points_during_ingest_openx(tmp_path):
    pytest.importorskip("tensorflow_datasets", reason="needs the openx extra")
    import openx_fixtures as fx

    data_dir = fx.build_all(tmp_path / "open_x")
    args = ["ingest", "openx", "--data-dir", str(data_dir), "--datasets", "language", "--frames", "8",
            "--resolution", "32", "--quiet"]
    clean = tmp_path / "clean"
    seconds = clean_run([*args, "--workers", "0", "--out", str(clean)])
    kill_campaign("ingest openx", lambda out, w: [*args, "--workers", str(w), "--out", str(out)], clean, seconds,
                  tmp_path / "runs", kills=20, seed=4)


# ---- every bad input of the issue: one error line, exit 1 or 2, nothing written outside OUT --------------------

def _wds(path: Path) -> Path:
    units = [WorkUnit(u, f"u{u}", {"ids": [2 * u, 2 * u + 1]}) for u in range(2)]
    job = toy_job(path, "webdataset")
    job.units, job.source = units, Toy(units)
    write_dataset(job)
    return path


def _relist(out: Path) -> None:
    m = json.loads((out / "manifest.json").read_text())
    for f in m["shards"]:
        f["sha256"], f["bytes"] = fsutil.sha256_file(out / f["file"]), (out / f["file"]).stat().st_size
    (out / "manifest.json").write_text(json.dumps(m))


def _manifest_edit(edit):
    def build(case: Path, src: Path):
        out = _wds(case / "ds")
        m = json.loads((out / "manifest.json").read_text())
        (out / "manifest.json").write_text(edit(m) if callable(edit) else edit)
        return ["validate", str(out)], out, 2
    return build


def _vlmbench_only(pickle_bytes: bytes):
    def build(case: Path, src: Path):
        from vlmbench_fixture import EpisodeSpec, VariationSpec, build_layout

        root = build_layout(case / "root", [VariationSpec("train", "t", 0, successes=[EpisodeSpec(1)])])
        (root / "train/t/variation0/episodes/episode0/low_dim_obs.pkl").write_bytes(pickle_bytes)
        out = case / "out"
        return ["ingest", "vlmbench", "--root", str(root), "--out", str(out), "--frames", "2", "--resolution", "16",
                "--workers", "0", "--quiet"], out, 1
    return build


def _shard_edit(edit):
    def build(case: Path, src: Path):
        out = _wds(case / "ds")
        shard = sorted(out.glob("train-*.tar"))[0]
        key = next(iter_stored(shard)).key
        edit(out, shard, key)
        _relist(out)
        return ["validate", str(out), "--quiet"], out, 1
    return build


def _overwrite_foreign(case: Path, src: Path):
    (case / "thesis").mkdir()
    (case / "thesis" / "main.tex").write_text("chapter 1")
    return ["generate", "metaworld", "--tasks", "reach-v3", "--successes", "1", "--failures", "0", "--frames", "2",
            "--resolution", "16", "--out", str(case / "thesis"), "--overwrite", "--quiet"], case / "thesis", 2


def _out_contains_root(case: Path, src: Path):
    shutil.copytree(src, case / "parent" / "src")
    return ["ingest", "lerobot", "--root", str(case / "parent" / "src"), "--out", str(case / "parent"),
            "--overwrite", "--quiet"], case / "parent", 2


def _out_is_root(case: Path, src: Path):
    from vlmbench_fixture import EpisodeSpec, VariationSpec, build_layout

    root = build_layout(case / "x", [VariationSpec("train", "t", 0, successes=[EpisodeSpec(1)])])
    return ["ingest", "vlmbench", "--root", str(root), "--out", str(root), "--overwrite", "--quiet"], root, 2


def _split_escape(case: Path, src: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = case / "src"
    shutil.copytree(src, root)
    path = next((root / "meta" / "episodes").rglob("*.parquet"))
    table = pq.read_table(path)
    i = table.schema.get_field_index("vlc/split")
    pq.write_table(table.set_column(i, "vlc/split", pa.array(["../../escape"] * len(table))), path)
    return ["ingest", "lerobot", "--root", str(root), "--out", str(case / "a" / "b" / "out"), "--frames", "8",
            "--resolution", "32", "--workers", "0", "--quiet"], case / "a" / "b" / "out", 1


def _corrupt_run_json(case: Path, src: Path):
    out = case / "out"
    args = lerobot_args(src, out, workers=0)
    assert CliRunner().invoke(app, args).exit_code == 0
    (out / ".vlcdata" / "run.json").write_text('{"fingerprint": {"source": ')
    return args, out, 2


def _mixed_sizes(case: Path, src: Path):
    import hostile
    import numpy as np

    from vlcdata.formats.webdataset.writer import encode_jpeg

    out = _wds(case / "ds")
    shard = sorted(out.glob("train-*.tar"))[0]
    key = next(iter_stored(shard)).key
    hostile.rewrite_tar(shard, {f"{key}.f004.jpg": encode_jpeg(np.full((16, 16, 3), 9, np.uint8))})
    _relist(out)
    return ["card", str(out)], out, 1


def _concurrent(case: Path, src: Path):
    out = case / "out"
    (out / ".vlcdata").mkdir(parents=True)
    return lerobot_args(src, out, workers=0), out, 2


HOLD_LOCK = ("import fcntl, os, time\nfd = os.open({lock!r}, os.O_RDWR | os.O_CREAT)\n"
             "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('locked', flush=True)\ntime.sleep(60)")


def _bad_input_cases():
    import hostile

    return {
        "--overwrite on a foreign directory": _overwrite_foreign,
        "--out contains --root": _out_contains_root,
        "--out is --root": _out_is_root,
        "split ../../escape from the data": _split_escape,
        "pickle bytearray(10**9)": _vlmbench_only(hostile.bytearray_bomb()),
        "pickle billion laughs": _vlmbench_only(hostile.laughs_demo()),
        "pickle 100k-deep list": _vlmbench_only(hostile.deep_list()),
        "pickle BUILD __defaults__": _vlmbench_only(hostile.build_defaults()),
        "pickle object array": _vlmbench_only(hostile.object_array()),
        "manifest is a list": _manifest_edit("[1, 2]"),
        "manifest without storage": _manifest_edit(lambda m: json.dumps({k: v for k, v in m.items()
                                                                         if k != "storage"})),
        "manifest shard without sha256": _manifest_edit(lambda m: json.dumps(
            {**m, "shards": [{k: v for k, v in f.items() if k != "sha256"} for f in m["shards"]]})),
        "manifest string version": _manifest_edit(lambda m: json.dumps({**m, "format_version": "1"})),
        "manifest nested 100k deep": _manifest_edit(hostile.deep_json()),
        "manifest number of 5000 digits": _manifest_edit(hostile.long_number_json()),
        "corrupt run.json": _corrupt_run_json,
        "frames of mixed sizes in one episode": _mixed_sizes,
        "sparse 1 GiB tar member": _shard_edit(lambda out, shard, key: hostile.sparse_member_tar(
            shard.with_name("x.tar"), f"{key}.f000.jpg").replace(shard)),
        "JPEG bomb (232 MiB decoded)": _shard_edit(lambda out, shard, key: hostile.rewrite_tar(
            shard, {f"{key}.f001.jpg": hostile.jpeg_bomb()})),
        "KEY.json is [1,2]": _shard_edit(lambda out, shard, key: hostile.rewrite_tar(
            shard, {f"{key}.json": b"[1, 2]"})),
        "stray shard beside the listed ones": _shard_edit(lambda out, shard, key: shutil.copy(
            shard, out / "train-000099.tar")),
        "second concurrent run": _concurrent,
    }


@pytest.mark.parametrize("name", list(_bad_input_cases()))
def test_every_bad_input_is_one_error_line_and_writes_nothing_outside_out(tmp_path, lerobot_source, name):
    case = tmp_path / "case"
    case.mkdir()
    args, out, code = _bad_input_cases()[name](case, lerobot_source)
    holder = None
    if name == "second concurrent run":
        holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK.format(lock=str(out / ".vlcdata" / "lock"))],
                                  stdout=subprocess.PIPE, text=True)
        assert holder.stdout.readline().strip() == "locked"
    before_outside, before_out = snapshot(case, skip=out), snapshot(out) if out.exists() else {}
    try:
        res = CliRunner().invoke(app, args)
    finally:
        if holder:
            holder.kill()
            holder.wait()
    lines = res.output.strip().splitlines()
    validate_found = args[0] == "validate" and code == 1
    ok = (res.exit_code == code and "Traceback" not in res.output
          and (res.exception is None or isinstance(res.exception, SystemExit)))
    if validate_found:  # validate's report: one `invalid:` line per problem
        ok = ok and bool(lines) and all(line.startswith("invalid: ") for line in lines)
    else:
        ok = ok and len(lines) == 1 and lines[0].startswith("error: ")
    outside_same = snapshot(case, skip=out) == before_outside
    refused_untouched = code != 2 or snapshot(out) == before_out if out.exists() else True
    TALLY["bad inputs"].update(injected=1, survived=int(ok and outside_same and refused_untouched))
    assert ok, (res.exit_code, res.output)
    assert outside_same, "something was written outside --out"
    assert refused_untouched, "a refused run changed --out"


# ---- round 2 (issue 24): each attack in a child process, its exit code, output and peak RSS checked -------------

MB = 1024  # ru_maxrss is in kB


def tree_state(root: Path) -> dict[str, str]:
    """Every entry under root: files by content, directories, symlinks by target (what "nothing of the user's
    changed or deleted" compares)."""
    state = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            state[rel] = "-> " + os.readlink(p)
        elif p.is_dir():
            state[rel] = "dir"
        elif p.is_file():
            state[rel] = fsutil.sha256_file(p)
    return state


class Attack:
    """One round-2 attack: the command, the exit codes that are right, whose files must stay as they were,
    and what good output must still be there afterwards."""

    def __init__(self, args: list[str], codes: tuple[int, ...], keep: Path, *, module: str = "vlcdata.cli",
                 stored: Any = None, rss_mb: int = 1024, report: bool = False) -> None:
        self.args, self.codes, self.keep, self.module = args, codes, keep, module
        self.stored, self.rss_mb, self.report = stored, rss_mb, report


def _stored_episodes(out: Path) -> int:
    return json.loads((out / "manifest.json").read_text())["totals"]["episodes"]


def _vlmbench_two(case: Path, bad_pickle: bytes | None = None, bad_spec: Any = None, fmt: str = "webdataset"):
    """A VLMbench layout of two success episodes, the second one hostile; the first must be stored."""
    from vlmbench_fixture import EpisodeSpec, VariationSpec, build_layout

    second = bad_spec or EpisodeSpec(2)
    root = build_layout(case / "root", [VariationSpec("train", "t", 0, successes=[EpisodeSpec(1), second])])
    if bad_pickle is not None:
        (root / "train/t/variation0/episodes/episode1/low_dim_obs.pkl").write_bytes(bad_pickle)
    out = case / "out"
    return Attack(["ingest", "vlmbench", "--root", str(root), "--out", str(out), "--frames", "2", "--resolution",
                   "16", "--workers", "0", "--format", fmt, "--max-bad", "0.9", "--quiet"], (0,), root,
                  stored=lambda: _stored_episodes(out) == 1)


def _vlmbench_symlink(case: Path):
    attack = _vlmbench_two(case)
    root = case / "root"
    pkl = root / "train/t/variation0/episodes/episode1/low_dim_obs.pkl"
    outside = case / "secret.pkl"
    shutil.copy(pkl, outside)
    pkl.unlink()
    pkl.symlink_to(outside)
    return attack


def _openx_bridge(case: Path, edit) -> tuple[Path, Path]:
    pytest.importorskip("tensorflow_datasets", reason="needs the openx extra")
    import openx_fixtures as fx

    data_dir = case / "oxe"
    fx.build(fx.BY_NAME["bridge"], data_dir)
    edit(data_dir / "bridge" / "0.1.0")
    return data_dir, case / "out"


def _openx(edit, codes: tuple[int, ...], stored_train: bool):
    def build(case: Path):
        data_dir, out = _openx_bridge(case, edit)
        return Attack(["ingest", "openx", "--data-dir", str(data_dir), "--datasets", "bridge", "--frames", "4",
                       "--resolution", "16", "--workers", "0", "--out", str(out), "--max-bad", "0.9", "--quiet"], codes,
                      data_dir,
                      stored=(lambda: _stored_episodes(out) == 3) if stored_train else None, rss_mb=1536)
    return build


def _tfrecord_bomb(version_dir: Path) -> None:
    import hostile

    next(version_dir.glob("*-test.tfrecord-*")).write_bytes(hostile.tfrecord_claiming(1 << 40))


def _many_shards(version_dir: Path) -> None:
    info = json.loads((version_dir / "dataset_info.json").read_text())
    info["splits"][1]["shardLengths"] = ["1"] * 2_000_000
    (version_dir / "dataset_info.json").write_text(json.dumps(info))


def _lerobot_copy(case: Path, src: Path, edit) -> Attack:
    root = case / "src"
    shutil.copytree(src, root)
    keep_good = edit(root)
    out = case / "out"
    return Attack([*lerobot_args(root, out, workers=0), "--max-bad", "0.9"], (0,) if keep_good else (2,), root,
                  stored=(lambda: _some_rejected_rest_stored(out)) if keep_good else None)


def _some_rejected_rest_stored(out: Path) -> bool:
    totals = json.loads((out / "manifest.json").read_text())["totals"]
    return totals["rejected"] > 0 and totals["episodes"] > 0


def _lerobot_episodes_bomb(root: Path) -> bool:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = next((root / "meta" / "episodes").rglob("*.parquet"))
    n = 10_000_000
    pq.write_table(pa.table({"episode_index": pa.array(np.zeros(n, np.int64)),
                             "length": pa.array(np.full(n, 8, np.int64))}), path, compression="zstd")
    return False


def _lerobot_deep_info(root: Path) -> bool:
    import hostile

    (root / "meta" / "info.json").write_text(hostile.deep_json())
    return False


def _lerobot_big_video(root: Path) -> bool:
    import hostile

    target = next((root / "videos").rglob("file-001.mp4"))
    hostile.video(target.with_name("big.mp4"), 4608).replace(target)  # 21 Mpx: over image_pixels, declared 32x32
    return True


def _lerobot_wrong_size_video(root: Path) -> bool:
    import hostile

    target = next((root / "videos").rglob("file-001.mp4"))
    hostile.video(target.with_name("big.mp4"), 64, frames=8).replace(target)  # within bounds, but not as declared
    return True


def _lerobot_symlink(root: Path) -> bool:
    target = next((root / "videos").rglob("file-001.mp4"))
    outside = root.parent / "elsewhere.mp4"
    shutil.copy(target, outside)
    target.unlink()
    target.symlink_to(outside)
    return True


def _user_dir_as_train_out(case: Path):
    ds = _wds(case / "ds")
    user = case / "thesis"
    (user / "best").mkdir(parents=True)
    (user / "best" / "model.safetensors").write_bytes(b"my best model")
    (user / "drafts").mkdir()
    (user / "drafts" / ".tmp-1-chapter2.tex").write_text("unsaved chapter")
    (user / ".lock").write_text("my lock file")
    return Attack(["train", "--out", str(user), "--shards", str(ds / "train-*.tar"), "--steps", "1", "-q"], (2,),
                  case, module="vlcmodel.cli")


def _validate_big_frames(case: Path):
    import hostile

    out = _wds(case / "ds")
    shard = sorted(out.glob("train-*.tar"))[0]
    key = next(iter_stored(shard)).key
    big = hostile.jpeg_bomb(4096)
    with __import__("tarfile").open(shard) as tar:
        names = [m.name for m in tar.getmembers() if m.name.startswith(f"{key}.f")]
    hostile.rewrite_tar(shard, {n: big for n in names})
    _relist(out)
    return Attack(["validate", str(out), "--quiet"], (1,), case, report=True)


def _key_json_edit(field: str, value: Any):
    def build(case: Path):
        out = _wds(case / "ds")
        shard = sorted(out.glob("train-*.tar"))[0]
        key = next(iter_stored(shard)).key
        import tarfile

        import hostile

        with tarfile.open(shard) as tar:
            meta = json.loads(tar.extractfile(f"{key}.json").read())
        meta[field] = value
        hostile.rewrite_tar(shard, {f"{key}.json": json.dumps(meta).encode()})
        _relist(out)
        return Attack(["validate", str(out), "--quiet"], (1,), case, report=True)
    return build


def _bound_nan(case: Path, src: Path):
    return Attack([*lerobot_args(src, case / "out", workers=0), "--bound", "image_pixels=nan"], (2,), case)


def _critic_dir(case: Path) -> Path:
    from vlcmodel.model.checkpoint import build_critic, save_critic

    critic = case / "critic"
    save_critic(build_critic("tiny"), critic)
    return critic


def _auto_map_critic(case: Path):
    critic = _critic_dir(case)
    tok = next(p for p in critic.rglob("tokenizer_config.json"))
    cfg = json.loads(tok.read_text())
    cfg["auto_map"] = {"AutoTokenizer": ["evil.EvilTokenizer", None]}
    tok.write_text(json.dumps(cfg))
    (tok.parent / "evil.py").write_text(f"open({str(case / 'pwned')!r}, 'w').write('ran')\n")
    ds = _wds(case / "ds")
    return Attack(["score", "--critic", str(critic), "--shards", str(ds / "val-*.tar"), "--limit", "1"], (2,), case,
                  module="vlcmodel.cli")


def _plot_over_user_file(case: Path):
    critic = _critic_dir(case)
    ds = _wds(case / "ds")
    (case / "figure.png").write_bytes(b"\x89PNG my figure")
    return Attack(["score", "--critic", str(critic), "--shards", str(ds / "train-*.tar"), "--limit", "1", "--plot",
                   str(case / "figure.png")], (2,), case, module="vlcmodel.cli")


def _embed_into_user_dir(case: Path):
    critic = _critic_dir(case)
    ds = _wds(case / "ds")
    (case / "notes").mkdir()
    (case / "notes" / "features.json").write_text('{"mine": true}')
    return Attack(["embed", "--shards", str(ds / "train-*.tar"), "--critic", str(critic), "--out", str(case / "notes"),
                   "-q"], (2,), case, module="vlcmodel.cli")


def _resume_with_symlinked_data(case: Path, src: Path):
    out = case / "out"
    args = [*lerobot_args(src, out, workers=0), "--format", "lerobot"]
    assert CliRunner().invoke(app, args).exit_code == 0
    (out / "data").rename(case / "elsewhere")
    (out / "data").symlink_to(case / "elsewhere")
    return Attack(args, (2,), case / "elsewhere")  # what the link leads to (OUT's own lock file names the pid)


def _round2_cases():
    import hostile

    return {
        "pickle dtype field at offset 2^40": lambda c, s: _vlmbench_two(c, hostile.forged_dtype_demo(kind="offset")),
        "pickle dtype object field, flags 0": lambda c, s: _vlmbench_two(c, hostile.forged_dtype_demo(kind="object")),
        "pickle of 30M references to one list": lambda c, s: _vlmbench_two(c, hostile.many_references()),
        "lone-surrogate caption": lambda c, s: _vlmbench_two(c, bad_spec=_spec(["\ud800 grasp the cube"])),
        "lone-surrogate caption, --format lerobot": lambda c, s: _vlmbench_two(
            c, bad_spec=_spec(["\ud800 grasp the cube"]), fmt="lerobot"),
        "10 MB caption": lambda c, s: _vlmbench_two(c, bad_spec=_spec(["grasp " * 2_000_000])),
        "VLMbench symlink outside --root": lambda c, s: _vlmbench_symlink(c),
        "TFRecord header claiming 2^40 bytes": lambda c, s: _openx(_tfrecord_bomb, (0,), True)(c),
        "dataset_info.json listing 2M shards": lambda c, s: _openx(_many_shards, (2,), False)(c),
        "dataset_info.json nested 100k deep": lambda c, s: _openx(
            lambda d: (d / "dataset_info.json").write_text(hostile.deep_json()), (2,), False)(c),
        "features.json number of 5000 digits": lambda c, s: _openx(
            lambda d: (d / "features.json").write_text('{"a": ' + "1" * 5000 + "}"), (2,), False)(c),
        "LeRobot episodes parquet of 10^7 rows": lambda c, s: _lerobot_copy(c, s, _lerobot_episodes_bomb),
        "LeRobot info.json nested 100k deep": lambda c, s: _lerobot_copy(c, s, _lerobot_deep_info),
        "LeRobot 4608x4608 video declared 32x32": lambda c, s: _lerobot_copy(c, s, _lerobot_big_video),
        "LeRobot 64x64 video declared 32x32": lambda c, s: _lerobot_copy(c, s, _lerobot_wrong_size_video),
        "LeRobot symlink outside --root": lambda c, s: _lerobot_copy(c, s, _lerobot_symlink),
        "train --out a user's directory": lambda c, s: _user_dir_as_train_out(c),
        "validate 4096x4096 frames": lambda c, s: _validate_big_frames(c),
        "KEY.json fps -1": lambda c, s: _key_json_edit("fps", -1.0)(c),
        "KEY.json fps 1e308": lambda c, s: _key_json_edit("fps", 1e308)(c),
        "KEY.json num_steps -5": lambda c, s: _key_json_edit("num_steps", -5)(c),
        "KEY.json lone-surrogate caption": lambda c, s: _key_json_edit("caption", "\ud800 open")(c),
        "--bound image_pixels=nan": _bound_nan,
        "tokenizer_config.json with auto_map": lambda c, s: _auto_map_critic(c),
        "score --plot onto a user's file": lambda c, s: _plot_over_user_file(c),
        "embed --out a user's directory": lambda c, s: _embed_into_user_dir(c),
        "resume into an --out whose data/ is a symlink": _resume_with_symlinked_data,
    }


def _spec(instructions: list[str]):
    from vlmbench_fixture import EpisodeSpec

    return EpisodeSpec(2, instructions=instructions)


@pytest.mark.parametrize("name", list(_round2_cases()))
def test_round2_attack_is_refused_or_bounded(tmp_path, lerobot_source, name):
    """Exit code < 128 and one of the right ones, one line without a traceback (validate: its `invalid:`
    report), the child's peak RSS under the attack's bound (1 GB; 1.5 GB where TensorFlow is loaded: it
    alone takes ~600 MB), nothing of the user's changed, and the good items stored."""
    case = tmp_path / "case"
    case.mkdir()
    attack = _round2_cases()[name](case, lerobot_source)
    before = tree_state(attack.keep)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]), "HF_HUB_OFFLINE": "1",
           "TF_CPP_MIN_LOG_LEVEL": "3"}
    code, output, rss_kb = hostile.peak_rss_run([sys.executable, "-m", attack.module, *attack.args], env, REPO)
    lines = output.strip().splitlines()
    one_line = (bool(lines) and all(line.startswith("invalid: ") for line in lines)) if attack.report else \
        (len(lines) == 1 and (code == 0 or lines[0].startswith("error: ")))
    print(f"{name}: rc {code}, peak RSS {rss_kb // MB} MB: {output.strip()[-300:]}")
    after = tree_state(attack.keep)
    kept = all(after.get(k) == v for k, v in before.items())
    try:
        stored = attack.stored is None or attack.stored()
    except (OSError, ValueError, KeyError):  # no manifest: nothing stored
        stored = False
    ok = code < 128 and code in attack.codes and "Traceback" not in output and one_line and kept and stored \
        and rss_kb < attack.rss_mb * MB and not (case / "pwned").exists()
    TALLY["round 2 attacks"].update(injected=1, survived=int(ok), lost=int(not stored))
    assert code < 128 and code in attack.codes, (code, output)
    assert "Traceback" not in output and one_line, output
    assert rss_kb < attack.rss_mb * MB, f"peak RSS {rss_kb // MB} MB over {attack.rss_mb} MB"
    assert kept, "a file of the user's changed or was deleted"
    assert stored, "the good items were not stored"
    assert not (case / "pwned").exists(), "code from the checkpoint ran"


class CrashingToy(Toy):
    """Unit 1 kills its own worker with SIGSEGV (what a forged dtype or a TFRecord header did to numpy and
    TensorFlow); unit 2 asks for 64 GiB, over the worker's address-space cap."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        import signal

        if unit.index == 1:
            os.kill(os.getpid(), signal.SIGSEGV)
        if unit.index == 2:
            bytearray(64 << 30)
        super().read_unit(unit, writer)


@pytest.mark.parametrize("storage", ["webdataset", "lerobot"])
def test_a_unit_that_kills_its_worker_costs_that_unit_not_the_run(tmp_path, storage):
    units = [WorkUnit(u, f"u{u}", {"ids": [3 * u, 3 * u + 1, 3 * u + 2]}) for u in range(4)]
    job = toy_job(tmp_path / "out", storage)
    job.units, job.source, job.workers = units, CrashingToy(units), 2
    job.limits = Limits(worker_memory=8 << 30)
    write_dataset(job)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    rejected = {r["item"]: r["reason"] for r in m["rejected"]}
    assert set(rejected) == {"u1 (whole unit)", "u2 (rest of the unit)"}, rejected
    assert "worker process died" in rejected["u1 (whole unit)"]
    assert rejected["u2 (rest of the unit)"] == "out of memory (limit worker_memory)"
    assert sorted(episode_keys(tmp_path / "out")) == sorted(  # units 0 and 3 whole
        synthetic_episode(i, split="val" if i % 4 == 3 else "train", num_frames=8, size=64).key
        for u in (0, 3) for i in (3 * u, 3 * u + 1, 3 * u + 2))
    TALLY["round 2 attacks"].update(injected=2, survived=2)

class HangingToy(Toy):
    """Unit 1 never returns: its worker stops itself (SIGSTOP), as a C decoder stuck in a loop would, where the
    per-item timer (a Python signal handler) never gets to run."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        import signal

        if unit.index == 1:
            os.kill(os.getpid(), signal.SIGSTOP)
        super().read_unit(unit, writer)


def test_a_unit_that_hangs_its_worker_costs_that_unit_not_the_run(tmp_path):
    units = [WorkUnit(u, f"u{u}", {"ids": [3 * u, 3 * u + 1, 3 * u + 2]}) for u in range(3)]
    job = toy_job(tmp_path / "out", "webdataset")
    job.units, job.source, job.workers = units, HangingToy(units), 2
    job.limits = Limits(unit_seconds=3.0)
    t0 = time.monotonic()
    write_dataset(job)
    assert time.monotonic() - t0 < 300  # three hung pools of 3 s each, plus their start-ups: not forever
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    rejected = {r["item"]: r["reason"] for r in m["rejected"]}
    assert set(rejected) == {"u1 (whole unit)"} and "no result within unit_seconds" in rejected["u1 (whole unit)"]
    assert sorted(episode_keys(tmp_path / "out")) == sorted(
        synthetic_episode(i, split="val" if i % 4 == 3 else "train", num_frames=8, size=64).key
        for u in (0, 2) for i in (3 * u, 3 * u + 1, 3 * u + 2))
    TALLY["round 2 attacks"].update(injected=1, survived=1)
