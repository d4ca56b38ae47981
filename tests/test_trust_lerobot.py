"""Issue 12 for LeRobot data: names from a dataset never lead outside --out; validate is strict there too."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_lerobot import NUM_FRAMES, SIZE, write_toy
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.dataset.manifest import read_manifest
from vlcdata.dataset.validate import validate_dataset


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot-trust") / "toy"
    write_toy(out)
    return out


def _set_column(path: Path, column: str, values: list) -> None:
    table = pq.read_table(path)
    table = table.set_column(table.schema.get_field_index(column), column, pa.array(values, table[column].type))
    pq.write_table(table, path)


def files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("split", ["../../escape", "/abs/escape"])
def test_a_split_from_our_own_lerobot_output_cannot_escape_out(toy, tmp_path, split):
    sandbox = tmp_path / "sandbox"
    src = sandbox / "src"
    shutil.copytree(toy, src)
    episodes = next((src / "meta" / "episodes").rglob("*.parquet"))
    splits = pq.read_table(episodes).column("vlc/split").to_pylist()
    _set_column(episodes, "vlc/split", [split] * 4 + splits[4:])
    before = files_under(sandbox)
    out = sandbox / "a" / "b" / "out"
    res = CliRunner().invoke(app, ["ingest", "lerobot", "--root", str(src), "--out", str(out), "--frames",
                                   str(NUM_FRAMES), "--resolution", str(SIZE), "--workers", "0", "--max-bad", "0.5",
                                   "--quiet"])
    assert res.exit_code == 0, res.output
    m = read_manifest(out)
    assert m["totals"]["episodes"] == 8 and len(m["rejected"]) == 4
    assert all(f"split '{split}' is not a safe name" in r["reason"] for r in m["rejected"])
    assert {f for f in files_under(sandbox) - before if not f.startswith("a/b/out/")} == set()
    assert validate_dataset(out, quiet=True) == []


def test_validate_flags_an_unsafe_split_in_the_episodes_table(toy, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(toy, copy)
    episodes = next((copy / "meta" / "episodes").rglob("*.parquet"))
    splits = pq.read_table(episodes).column("vlc/split").to_pylist()
    _set_column(episodes, "vlc/split", ["../x"] + splits[1:])
    problems = validate_dataset(copy, quiet=True)
    assert "episode 0: split '../x' is not a safe name" in problems


def test_validate_flags_files_the_lerobot_dataset_does_not_account_for(toy, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(toy, copy)
    video = next((copy / "videos").rglob("file-000.mp4"))
    shutil.copy(video, video.with_name("file-099.mp4"))
    data = next((copy / "data").rglob("file-000.parquet"))
    shutil.copy(data, data.with_name("file-001.parquet"))
    (copy / "notes.txt").write_text("x")
    problems = validate_dataset(copy, quiet=True)
    rel = lambda p: p.relative_to(copy).as_posix()  # noqa: E731
    assert problems == [
        f"{rel(data.with_name('file-001.parquet'))}: a file the manifest does not list (readers that glob the "
        "directory would take it)",
        "notes.txt: a file the manifest does not list (readers that glob the directory would take it)",
        f"{rel(video.with_name('file-099.mp4'))}: a file the manifest does not list (readers that glob the "
        "directory would take it)",
    ]
