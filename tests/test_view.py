"""`vlcdata view`: the report of a WebDataset and a LeRobot dataset, with and without a critic, checked in a
real headless Chromium (skipped, with the reason, where no `chromium` is installed; .ci/run installs it)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.sources.toy import ToySource, write_toy_dataset
from vlcdata.view import analysis
from vlcdata.view.source import allocate, pick, strip_positions

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-logging=stderr", "--v=0"]
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install chromium)")


def run(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view") / "toy"
    write_toy_dataset(out, episodes=24, shards=2, size=48)
    return out


@pytest.fixture(scope="module")
def lerobot_toy(tmp_path_factory) -> Path:
    from vlcdata.pipeline.job import DatasetJob, frame_info, write_dataset

    out = tmp_path_factory.mktemp("view") / "lerobot"
    source = ToySource(episodes=8, shards=2, size=48)
    write_dataset(DatasetJob(out_dir=out, source=source, units=source.plan(), fingerprint={"toy-lerobot": 1},
                             command="test", storage="lerobot", frame_info=frame_info(16, 48), workers=0, quiet=True))
    return out


@pytest.fixture(scope="module")
def critic_dir(tmp_path_factory) -> Path:
    from vlcmodel.model.checkpoint import build_critic, save_critic

    out = tmp_path_factory.mktemp("view") / "critic"
    save_critic(build_critic("tiny", image_size=32), out)
    return out


@pytest.fixture(scope="module")
def critic_report(toy: Path, critic_dir: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view") / "report"
    result = run("view", toy, "--critic", critic_dir, "--out", out)
    assert result.exit_code == 0, result.output
    assert "24 of 24 episodes, 24 scored" in result.output
    return out


def browse(page: Path, tmp: Path) -> tuple[str, list[str], np.ndarray]:
    """(the DOM after scripts ran, console messages, a 1280x1800 screenshot) of a page loaded from disk."""
    base = [CHROMIUM, *FLAGS, "--window-size=1280,1800"]
    dom = subprocess.run([*base, f"--user-data-dir={tmp / 'p1'}", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    shot = tmp / "shot.png"
    pic = subprocess.run([*base, f"--user-data-dir={tmp / 'p2'}", f"--screenshot={shot}", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0 and pic.returncode == 0, dom.stderr[-2000:] + pic.stderr[-2000:]
    console = [line for line in (dom.stderr + pic.stderr).splitlines() if ":CONSOLE" in line]
    return dom.stdout, console, np.asarray(Image.open(shot).convert("RGB"))


def near(image: np.ndarray, rgb: tuple[int, int, int], tol: int = 30) -> int:
    """Pixels within `tol` of a colour in every channel (JPEG and anti-aliasing shift colours a little)."""
    return int((np.abs(image.astype(int) - np.array(rgb)).max(axis=-1) <= tol).sum())


def test_the_strip_is_the_stored_jpegs_at_the_scorers_positions(toy: Path, critic_report: Path) -> None:
    from vlcdata.core.sampling import distinct_positions, eval_indices
    from vlcdata.formats.webdataset.reader import iter_stored

    ep = next(iter_stored(sorted(toy.glob("train-*.tar"))[0]))
    distinct = distinct_positions(ep.meta, ep.num_frames)
    idx, mask = eval_indices(len(distinct), 12)
    assert strip_positions(ep.meta, ep.num_frames) == distinct[idx[mask]].tolist()
    html = (critic_report / "index.html").read_text()
    assert html.index('id="ep-0"') < html.index(ep.key) < html.index('id="ep-1"')  # card 0: the first stored
    for j, p in enumerate(strip_positions(ep.meta, ep.num_frames)):  # copied, not re-encoded
        assert (critic_report / f"frames/e00000_{j:02d}.jpg").read_bytes() == ep.encoded_frames[p]


def test_scores_are_vlcmodels_scores(toy: Path, critic_dir: Path, critic_report: Path) -> None:
    from vlcmodel.model.checkpoint import load_critic
    from vlcmodel.reward.score import iter_shard_episodes, score_stored

    report = json.loads((critic_report / "scores.json").read_text())
    ref = score_stored(load_critic(critic_dir), iter_shard_episodes(str(sorted(toy.glob("train-*.tar"))[0])), 3)
    for r in ref:
        mine = report["scores"][r["key"]]
        assert mine["caption"] == r["caption"] and mine["steps"] == r["steps"]
        # same model, frames and code path in one process; 1e-5 allows only for a different batch grouping
        np.testing.assert_allclose(mine["scores"], r["scores"], atol=1e-5)
    assert len(report["scores"]) == 24 and all(len(s["scores"]) == 12 for s in report["scores"].values())
    assert sum(r["successes"] + r["failures"] for r in report["rankings"]) == 24  # every scored episode ranked
    assert {r["caption"] for r in report["rankings"]} == {
        "Push the block to the left target", "Push the block to the right target",
        "Push the block to the top target", "Push the block to the bottom target"}  # failures scored with these


def test_rankings_and_mistakes_from_known_scores() -> None:
    scores = {"s1": {"caption": "c", "scores": [0.0, 0.5, 0.9]}, "s2": {"caption": "c", "scores": [0.0, 0.8, 0.2]},
              "f1": {"caption": "c", "scores": [0.0, 0.1, 0.4]}, "f2": {"caption": "c", "scores": [0.0, 0.0, 0.1]}}
    success = {"s1": True, "s2": True, "f1": False, "f2": False}
    (r,) = analysis.rankings(scores, success)
    assert r["keys"] == ["s1", "f1", "s2", "f2"]
    assert r["pair_accuracy"] == pytest.approx(3 / 4)  # s1>f1, s1>f2, s2>f2 right; s2<f1 wrong
    found = analysis.mistakes(scores, success)
    assert [(m["key"], m["versus"], m["beaten"]) for m in found["outscoring"]] == [("f1", "s2", 1)]
    assert found["outscoring"][0]["margin"] == pytest.approx(0.2)
    assert [(m["key"], m["at"]) for m in found["drops"]] == [("s2", 2)]
    assert found["drops"][0]["drop"] == pytest.approx(0.6)


def test_sampling_is_bounded_and_per_task_and_outcome() -> None:
    assert allocate({"a": 100, "b": 3, "c": 50}, 30) == {"a": 14, "b": 3, "c": 13}
    assert allocate({"a": 2, "b": 1}, 10) == {"a": 2, "b": 1}
    metas = [{"key": f"k{i}", "task": f"t{i % 3}", "success": i % 2 == 0} for i in range(600)]
    refs, caption_metas, seen = pick(iter((i, m) for i, m in enumerate(metas)), 12)
    assert seen == 600 and len(caption_metas) == 600 and len(refs) == 12
    strata = {(metas[i]["task"], metas[i]["success"]) for i in refs}
    assert len(strata) == 6  # 2 of each of the 3 tasks x 2 outcomes
    assert refs == sorted(refs)  # in read order
    again, _, _ = pick(iter(reversed(list(enumerate(metas)))), 12)
    assert sorted(again) == refs  # by key hash: the same sample whatever the order of the shards


def test_report_of_a_lerobot_dataset_with_and_without_its_manifest(lerobot_toy: Path, tmp_path: Path) -> None:
    result = run("view", lerobot_toy, "--out", tmp_path / "r1")
    assert result.exit_code == 0, result.output
    html = (tmp_path / "r1/index.html").read_text()
    assert html.count('class="ep"') == 8 and "storage: lerobot" in html
    jpeg = Image.open(tmp_path / "r1/frames/e00000_00.jpg")
    assert jpeg.format == "JPEG" and jpeg.size == (48, 48)
    foreign = tmp_path / "foreign"
    shutil.copytree(lerobot_toy, foreign)
    (foreign / "manifest.json").unlink()  # read as any LeRobot dataset: meta/info.json only
    result = run("view", foreign, "--out", tmp_path / "r2", "--limit", "4")
    assert result.exit_code == 0, result.output
    html = (tmp_path / "r2/index.html").read_text()
    assert html.count('class="ep"') == 4 and "not written by vlcdata" in html and "8 episodes" in html


def test_user_errors_are_one_line(toy: Path, tmp_path: Path) -> None:
    result = run("view", toy, "--out", toy / "report")
    assert result.exit_code == 2 and "inside the dataset" in result.output
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep/notes.txt").write_text("mine")
    result = run("view", toy, "--out", tmp_path / "keep")
    assert result.exit_code == 2 and "not a vlcdata report" in result.output
    assert (tmp_path / "keep/notes.txt").read_text() == "mine"
    result = run("view", tmp_path / "nothing", "--out", tmp_path / "r")
    assert result.exit_code == 2 and "no such dataset directory" in result.output
    result = run("view", toy, "--critic", tmp_path / "no-run", "--out", tmp_path / "r")
    assert result.exit_code == 2 and "no such checkpoint directory" in result.output
    assert not (toy / "report").exists()


@needs_chromium
def test_the_report_renders_in_headless_chromium(critic_report: Path, tmp_path: Path) -> None:
    dom, console, shot = browse(critic_report / "index.html", tmp_path)
    assert console == [], console
    assert "24 of 24 episodes shown" in dom  # the filter script ran
    assert dom.count('class="ep"') == 24 and dom.count('class="curve"') == 24
    for src in set(re.findall(r'<img src="([^"]+)"', dom)):
        assert (critic_report / src).is_file(), src
    assert shot.shape[:2] == (1800, 1280) and shot.std() > 20  # not blank
    assert near(shot, (40, 200, 40)) > 500  # the toy's green targets: the strips' frames drew
    assert near(shot, (0x1f, 0x5f, 0xbf), tol=20) > 200  # the curves' blue lines drew
    for other in ("ranking.html", "mistakes.html"):
        dom, console, shot = browse(critic_report / other, tmp_path / other)
        assert console == [] and shot.std() > 20, console
    assert "<h2>Failures that outscore" in dom and "Successes whose score drops" in dom


def test_report_of_a_foreign_lerobot_v2_dataset(tmp_path: Path) -> None:
    from test_lerobot_wild import INSTRUCTIONS, build_groot_like

    root = build_groot_like(tmp_path / "groot")  # GR00T's v2.0 quirks: a declared camera not on disk, "valid"
    result = run("view", root, "--out", tmp_path / "r")
    assert result.exit_code == 0, result.output
    html = (tmp_path / "r/index.html").read_text()
    assert html.count('class="ep"') == 3 and "not written by vlcdata" in html
    assert all(text in html for text in INSTRUCTIONS)  # the instruction, not the "valid" annotation
    assert len(list((tmp_path / "r/frames").glob("e00000_*.jpg"))) == 12


def _has_tfds() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("tensorflow", "tensorflow_datasets"))


@pytest.mark.skipif(not _has_tfds(), reason="needs the openx extra: pip install '.[openx]'")
def test_report_of_an_open_x_ingest(tmp_path: Path) -> None:
    import openx_fixtures

    fixture = openx_fixtures.BY_NAME["bridge"]
    openx_fixtures.build(fixture, tmp_path / "rlds")
    result = run("ingest", "openx", "--data-dir", tmp_path / "rlds", "--datasets", "bridge", "--frames", "8",
                 "--resolution", "32", "--workers", "0", "--quiet", "--out", tmp_path / "data")
    assert result.exit_code == 0, result.output
    result = run("view", tmp_path / "data", "--out", tmp_path / "r")
    assert result.exit_code == 0, result.output
    html = (tmp_path / "r/index.html").read_text()
    assert html.count('class="ep"') == 5 and "bridge" in html and "vlcdata ingest openx" in html
    assert all(openx_fixtures.caption(fixture, e) in html for e in range(5))
