"""`vlcdata merge` and `vlcdata split`: proper datasets (validate accepts them) whose frames are the inputs'
stored JPEG bytes, refusing inputs that cannot form one dataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core.splits import key_fraction
from vlcdata.dataset.validate import validate_dataset
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.sources.toy import write_toy_dataset


def run(*args: object):
    return CliRunner().invoke(app, [str(a) for a in args])


def stored(directory: Path) -> dict[str, tuple[dict, list[bytes]]]:
    """key -> (KEY.json, JPEG bytes) of every episode of a dataset."""
    manifest = json.loads((directory / "manifest.json").read_text())
    return {ep.key: (ep.meta, ep.encoded_frames)
            for s in manifest["shards"] for ep in iter_stored(directory / s["file"])}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("combine")
    write_toy_dataset(root / "A", episodes=16, shards=2, size=48, seed=0)
    write_toy_dataset(root / "B", split="val", episodes=8, shards=1, size=48, seed=1)
    write_toy_dataset(root / "small", episodes=4, shards=1, size=32)
    write_toy_dataset(root / "short", episodes=4, shards=1, size=48, stored=8)
    return root


@pytest.fixture(scope="module")
def merged(inputs: Path) -> Path:
    result = run("merge", inputs / "A", inputs / "B", "--out", inputs / "C", "-q")
    assert result.exit_code == 0, result.output
    return inputs / "C"


def test_merge_keeps_every_episode_byte_for_byte(inputs: Path, merged: Path) -> None:
    assert validate_dataset(merged, quiet=True) == []
    want = {**stored(inputs / "A"), **stored(inputs / "B")}
    assert stored(merged) == want  # same keys, same KEY.json, same JPEG bytes: nothing re-encoded
    m = json.loads((merged / "manifest.json").read_text())
    assert m["totals"]["episodes"] == 24 and {s: c["episodes"] for s, c in m["by_split"].items()} == {"train": 16,
                                                                                                      "val": 8}
    assert m["frames"]["stored_frames"] == 16 and (m["frames"]["height"], m["frames"]["width"]) == (48, 48)
    assert (merged / "README.md").is_file() and "24 episodes" in (merged / "README.md").read_text()


def test_merge_is_deterministic_and_resumes(inputs: Path, merged: Path) -> None:
    before = (merged / "manifest.json").read_bytes()
    result = run("merge", inputs / "A", inputs / "B", "--out", merged, "-q")
    assert result.exit_code == 0, result.output
    assert (merged / "manifest.json").read_bytes() == before


def test_split_then_validate_round_trip(inputs: Path, merged: Path) -> None:
    out = inputs / "D"
    result = run("split", merged, "--val-fraction", "0.3", "--out", out, "-q")
    assert result.exit_code == 0, result.output
    assert validate_dataset(out, quiet=True) == []
    before, after = stored(merged), stored(out)
    assert set(after) == set(before)
    moved = {k for k, (meta, _) in before.items() if meta["split"] == "train" and key_fraction(k) < 0.3}
    assert 0 < len(moved) < 16  # the fraction moves some train episodes, not all
    for key, (meta, jpegs) in after.items():
        old_meta, old_jpegs = before[key]
        assert jpegs == old_jpegs
        assert meta == {**old_meta, "split": "val" if key in moved else old_meta["split"]}
    m = json.loads((out / "manifest.json").read_text())
    assert m["by_split"]["val"]["episodes"] == 8 + len(moved)
    # and back: the split dataset merges with another one into a dataset validate accepts
    write_toy_dataset(inputs / "T", split="test", episodes=4, shards=1, size=48, seed=2)
    result = run("merge", out, inputs / "T", "--out", inputs / "E", "-q")
    assert result.exit_code == 0, result.output
    assert validate_dataset(inputs / "E", quiet=True) == []
    assert set(stored(inputs / "E")) == set(after) | set(stored(inputs / "T"))


@pytest.mark.parametrize(("other", "message"), [
    ("small", "has 32x32 frames, {A} has 48x48: a dataset has one resolution"),
    ("short", "stores 8 frames per episode, {A} stores 16: a dataset has one frame count"),
    ("C", "episode toy_push_train_push-left-00000-s is in both {A} and {C}"),
])
def test_merge_refuses_what_cannot_form_one_dataset(inputs: Path, merged: Path, other: str, message: str,
                                                    tmp_path: Path) -> None:
    result = run("merge", inputs / "A", inputs / other, "--out", tmp_path / "out")
    assert result.exit_code == 2, result.output
    assert message.format(A=inputs / "A", C=inputs / "C") in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_user_errors(inputs: Path, tmp_path: Path) -> None:
    assert "two or more" in run("merge", inputs / "A", "--out", tmp_path / "o").output
    assert "above 0" in run("split", inputs / "A", "--val-fraction", "0", "--out", tmp_path / "o").output
    result = run("split", inputs / "A", "--val-fraction", "0.2", "--out", inputs / "A" / "sub")
    assert result.exit_code == 2 and "lies inside the input" in result.output
    lerobot = tmp_path / "lr"
    shutil.copytree(inputs / "A", lerobot)
    m = json.loads((lerobot / "manifest.json").read_text())
    (lerobot / "manifest.json").write_text(json.dumps({**m, "storage": "lerobot"}))
    result = run("split", lerobot, "--val-fraction", "0.2", "--out", tmp_path / "o")
    assert result.exit_code == 2 and "WebDataset shards only" in result.output
