"""The shared dataset machinery on synthetic episodes: sampling, sink, pipeline, manifest, validate, card."""

from __future__ import annotations

import json
import tarfile

import numpy as np
import pytest
import webdataset as wds
from conftest import ListedUnits, synthetic_episode
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core import sampling
from vlcdata.core.errors import UserError
from vlcdata.dataset.card import write_card
from vlcdata.dataset.manifest import read_manifest
from vlcdata.dataset.validate import validate_dataset
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.pipeline.job import DatasetJob, RunFailed, write_dataset
from vlcdata.pipeline.units import WorkUnit


class ToyUnits(ListedUnits):
    """Units of episodes i in [lo, hi): every third a failure, every fifth goes to val; `bad` ids are rejected."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        lo, hi = unit.payload["range"]
        for i in range(lo, hi):
            if i in unit.payload.get("bad", []):
                writer.reject(f"episode {i}", "synthetic corruption")
                continue
            writer.add(synthetic_episode(i, split="val" if i % 5 == 0 else "train", success=i % 3 != 0))


def toy_job(out, n_units=3, per=4, **kw) -> DatasetJob:
    units = [WorkUnit(u, f"toy/{u}", {"range": [u * per, (u + 1) * per], **kw.pop("payload", {})})
             for u in range(n_units)]
    return DatasetJob(out_dir=out, source=ToyUnits(units), units=units, fingerprint={"name": "toy", "n": n_units},
                      command="test", frame_info={"stored_frames": 8, "height": 32, "width": 32},
                      workers=kw.pop("workers", 0), quiet=True, post_steps=(write_card,), **kw)


# ---- sampling -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n,k", [(500, 48), (48, 48), (49, 48), (13, 12), (3, 48), (1, 5)])
def test_storage_indices_keep_first_last_and_are_sorted(n, k):
    idx = sampling.storage_indices(n, k)
    assert len(idx) == k and idx[0] == 0 and idx[-1] == n - 1
    assert np.all(np.diff(idx) >= 0)
    if n >= k:
        assert len(set(idx.tolist())) == k  # no repeats when the episode is long enough


def test_eval_indices_linspace_and_padding():
    idx, mask = sampling.eval_indices(48)
    assert idx[0] == 0 and idx[-1] == 47 and mask.all() and len(idx) == 12
    idx, mask = sampling.eval_indices(5)
    assert idx.tolist() == [0, 1, 2, 3, 4] + [4] * 7
    assert mask.tolist() == [True] * 5 + [False] * 7


def test_train_indices_one_per_interval_and_seeded():
    rng = np.random.default_rng(0)
    for _ in range(50):
        idx, mask = sampling.train_indices(48, rng=rng)
        assert mask.all()
        assert [i // 4 for i in idx] == list(range(12))  # one index inside each of 12 intervals of 4
    a = sampling.train_indices(100, rng=np.random.default_rng(3))[0]
    b = sampling.train_indices(100, rng=np.random.default_rng(3))[0]
    assert a.tolist() == b.tolist()


# ---- sink + executor ------------------------------------------------------------------------------------------

def test_dataset_round_trip_through_webdataset(tmp_path):
    out = tmp_path / "ds"
    manifest = write_dataset(toy_job(out))
    assert manifest["totals"]["episodes"] == 12
    assert manifest["totals"]["failures"] == 4  # 0, 3, 6, 9
    assert set(manifest["by_split"]) == {"train", "val"}
    assert (out / "README.md").is_file() and (out / "contact_sheet.png").is_file()
    assert read_manifest(out)["shards"] == manifest["shards"]
    # every shard is a real WebDataset: the webdataset library reads it, members share one layout
    files = sorted(str(out / s["file"]) for s in manifest["shards"])
    samples = list(wds.WebDataset(files, shardshuffle=False, empty_check=False))
    assert len(samples) == 12
    assert all(len(s) == len(samples[0]) for s in samples)
    # frames survive the round trip (JPEG: close, not equal)
    for shard in manifest["shards"]:
        for ep in iter_stored(out / shard["file"]):
            i = int(ep.key.rsplit("_", 1)[1])
            want = synthetic_episode(i, split=ep.meta["split"], success=ep.meta["success"])
            assert ep.meta["caption"] == want.caption and ep.meta["frame_steps"] == want.frame_steps
            assert np.abs(ep.frames().astype(int) - want.frames.astype(int)).max() <= 3
    assert validate_dataset(out, quiet=True) == []


@pytest.mark.numerics
def test_shards_are_byte_identical_across_runs_and_worker_counts(tmp_path):
    a = write_dataset(toy_job(tmp_path / "a"))
    b = write_dataset(toy_job(tmp_path / "b", workers=2))
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert (tmp_path / "a" / "manifest.json").read_text() == (tmp_path / "b" / "manifest.json").read_text()


def test_resume_skips_completed_units_and_reproduces_the_dataset(tmp_path):
    full = write_dataset(toy_job(tmp_path / "full"))
    out = tmp_path / "resumed"
    write_dataset(toy_job(out))
    # simulate a crash: one unit's record and shards gone, a stray temporary file, no manifest
    done = out / ".vlcdata" / "done" / "000001.json"
    for f in json.loads(done.read_text())["files"]:
        (out / f["file"]).unlink()
    done.unlink()
    (out / "manifest.json").unlink()
    (out / ".tmp-123-train-000001.tar").write_bytes(b"partial")
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*-000000.tar")}
    resumed = write_dataset(toy_job(out))
    assert [s["sha256"] for s in resumed["shards"]] == [s["sha256"] for s in full["shards"]]
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*-000000.tar")} == before  # not redone
    assert not list(out.glob(".tmp-*"))


def test_bad_items_are_listed_and_fail_the_run_past_max_bad(tmp_path):
    m = write_dataset(toy_job(tmp_path / "ok", payload={"bad": [1]}, max_bad=0.5))
    assert m["rejected"] and m["rejected"][0]["reason"] == "synthetic corruption"
    with pytest.raises(RunFailed, match="max-bad"):
        write_dataset(toy_job(tmp_path / "fail", payload={"bad": [1, 2, 5]}, max_bad=0.05))
    assert not (tmp_path / "fail" / "manifest.json").exists()


def test_out_dir_with_a_different_dataset_is_refused(tmp_path):
    out = tmp_path / "ds"
    write_dataset(toy_job(out))
    job = toy_job(out)
    job.fingerprint = {"name": "other"}
    with pytest.raises(UserError, match="different dataset"):
        write_dataset(job)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not empty"):
        write_dataset(toy_job(tmp_path / "foreign"))


# ---- validate / card / stats CLI ------------------------------------------------------------------------------

def test_validate_catches_corrupted_and_truncated_shards(tmp_path):
    out = tmp_path / "ds"
    m = write_dataset(toy_job(out))
    runner = CliRunner()
    ok = runner.invoke(app, ["validate", str(out), "--quiet"])
    assert ok.exit_code == 0, ok.output
    shard = out / m["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[2000] ^= 0xFF  # flip a byte inside the first JPEG
    shard.write_bytes(bytes(data))
    bad = runner.invoke(app, ["validate", str(out), "--quiet"])
    assert bad.exit_code == 1 and "sha256 mismatch" in bad.output
    shard2 = out / m["shards"][1]["file"]
    shard2.write_bytes(shard2.read_bytes()[:3000])
    bad = runner.invoke(app, ["validate", str(out), "--quiet"])
    assert bad.exit_code == 1 and m["shards"][1]["file"] in bad.output


def test_validate_on_a_non_dataset_is_a_one_line_error(tmp_path):
    res = CliRunner().invoke(app, ["validate", str(tmp_path)])
    assert res.exit_code == 2
    assert res.output.strip().count("\n") == 0 and "no manifest.json" in res.output
    assert "Traceback" not in res.output


def test_card_lists_tasks_splits_and_loads_as_hf_yaml(tmp_path):
    import yaml

    out = tmp_path / "ds"
    write_dataset(toy_job(out))
    (out / "README.md").unlink()
    res = CliRunner().invoke(app, ["card", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "README.md").read_text()
    header = yaml.safe_load(text.split("---")[1])
    paths = {d["split"]: d["path"] for d in header["configs"][0]["data_files"]}
    assert paths == {"train": "train-*.tar", "val": "val-*.tar"}
    assert "| reach-v3 |" in text and "contact_sheet.png" in text
    res = CliRunner().invoke(app, ["stats", str(out)])
    assert res.exit_code == 0 and "12 episodes" in res.output


def test_tar_members_have_fixed_metadata(tmp_path):
    m = write_dataset(toy_job(tmp_path / "ds", n_units=1))
    with tarfile.open(tmp_path / "ds" / m["shards"][0]["file"]) as tar:
        infos = tar.getmembers()
    assert all(i.mtime == 0 and i.uname == "" for i in infos)
    assert infos[0].name.endswith(".json") and infos[1].name.endswith(".f000.jpg")


def test_hugging_face_datasets_loads_the_shards_through_the_card(tmp_path):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs Hugging Face datasets")
    out = tmp_path / "ds"
    write_dataset(toy_job(out))
    ds = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "cache"))
    assert set(ds) == {"train", "val"}
    assert ds["train"].num_rows + ds["val"].num_rows == 12
    row = ds["train"][0]
    assert row["json"]["key"].startswith("synthetic_toy_") and row["f007.jpg"].size == (32, 32)
    assert any(r["caption"] is None for r in ds["train"]["json"])  # failures keep a null caption


# ---- pipeline layer -------------------------------------------------------------------------------------------

class CrashingUnits(ToyUnits):
    """ToyUnits whose unit 1 raises after writing an episode (a bug or a dying reader)."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        if unit.index == 1:
            writer.add(synthetic_episode(99))
            raise RuntimeError("boom")
        super().read_unit(unit, writer)


@pytest.mark.parametrize("workers", [0, 2])
def test_every_engine_reports_a_crashed_unit_keeps_the_others_and_resumes(tmp_path, workers):
    out = tmp_path / "ds"
    job = toy_job(out, workers=workers)
    job.source = CrashingUnits(job.units)
    with pytest.raises(RunFailed, match=r"^1 of 3 units failed \(rerun to resume\); first: toy/1: RuntimeError: boom$"):
        write_dataset(job)
    assert sorted(p.name for p in (out / ".vlcdata" / "done").iterdir()) == ["000000.json", "000002.json"]
    assert not list(out.glob("*-000001.tar")) and not (out / "manifest.json").exists()
    resumed = write_dataset(toy_job(out, workers=workers))
    assert [s["sha256"] for s in resumed["shards"]] == [s["sha256"] for s in write_dataset(toy_job(tmp_path / "b"))
                                                       ["shards"]]


class TaggedRejects(ToyUnits):
    def read_unit(self, unit: WorkUnit, writer) -> None:
        writer.reject(f"item {unit.index}", "unreadable", dataset="toy", shard=unit.index)
        super().read_unit(unit, writer)


def test_reject_tags_reach_the_manifest(tmp_path):
    job = toy_job(tmp_path / "ds")
    job.source = TaggedRejects(job.units)
    m = write_dataset(job)
    assert m["rejected"][1] == {"unit": "toy/1", "item": "item 1", "reason": "unreadable", "dataset": "toy",
                                "shard": 1}
    assert m["by_dataset"]["toy"]["rejected"] == 3 and m["by_dataset"]["toy"]["episodes"] == 12


def test_card_declares_every_metadata_field(make_episode):
    """Every Episode field; the optional action/state rows even where a sample has none (absent fields read as
    null); `extra` only from the types the writer saw."""
    from vlcdata.formats.webdataset import metadata_features

    meta = make_episode(0).metadata()
    assert "action" not in meta and "state" not in meta  # sources without them write what they always wrote
    names = [f["name"] for f in metadata_features()]
    assert names == [k for k in meta if k != "extra"][:13] + ["action", "state", "num_frames", "height", "width"]
    by_name = {f["name"]: f for f in metadata_features({"struct": {"seed": "int64", "tags": {"list": "string"}}})}
    assert by_name["caption"] == {"name": "caption", "dtype": "string"}  # `str | None`
    assert by_name["frame_steps"] == {"name": "frame_steps", "sequence": "int64"}
    assert by_name["action"] == {"name": "action", "sequence": {"sequence": "float64"}}
    assert by_name["extra"] == {"name": "extra", "struct": [{"name": "seed", "dtype": "int64"},
                                                             {"name": "tags", "sequence": "string"}]}
    assert by_name["fps"]["dtype"] == "float64" and by_name["success"]["dtype"] == "bool"


def test_extra_types_merge_to_the_narrowest_common_type():
    from vlcdata.formats.webdataset.schema import MIXED, feature, json_type, merge_types

    a = json_type({"seed": 3, "noise": 0, "step": None, "tags": [], "sub": {"x": 1}})
    b = json_type({"seed": 4, "noise": 0.5, "step": 7, "tags": ["t"], "sub": {"y": "s"}, "new": True})
    t = merge_types(a, b)
    assert t == {"struct": {"new": "bool", "noise": "float64", "seed": "int64", "step": "int64",
                            "sub": {"struct": {"x": "int64", "y": "string"}}, "tags": {"list": "string"}}}
    assert merge_types(json_type("a"), json_type(1)) == MIXED and feature("x", MIXED) is None
    declared = feature("x", merge_types(t, json_type({"seed": "a"})))["struct"]
    assert [f["name"] for f in declared] == ["new", "noise", "step", "sub", "tags"]  # mixed-type seed: undeclared


def test_a_manifest_naming_an_unknown_storage_is_a_one_line_error(tmp_path):
    out = tmp_path / "ds"
    write_dataset(toy_job(out))
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**m, "storage": "parquet-v9"}))
    res = CliRunner().invoke(app, ["validate", str(out)])
    assert res.exit_code == 2 and res.output.strip() == ("error: unknown storage format 'parquet-v9'; this vlcdata "
                                                         "knows webdataset, lerobot")


def test_sources_and_formats_do_not_import_the_job_engines_or_manifest():
    """Layering: sources read and formats write through `pipeline.units` only; how a job runs (engines, the job,
    the manifest, the card) is not theirs to know, so a new engine or post-step never touches them."""
    import subprocess
    import sys

    code = ("import sys\nimport vlcdata.sources.metaworld, vlcdata.sources.openx, vlcdata.sources.vlmbench\n"
            "import vlcdata.sources.lerobot, vlcdata.sources.toy, vlcdata.formats.webdataset.writer\n"
            "import vlcdata.formats.lerobot.writer, vlcdata.formats.webdataset.validate\n"
            "import vlcdata.formats.lerobot.validate\n"
            "print(sorted(m for m in sys.modules if m.startswith(('vlcdata.pipeline', 'vlcdata.dataset', "
            "'vlcdata.commands'))))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "['vlcdata.pipeline', 'vlcdata.pipeline.units']"
