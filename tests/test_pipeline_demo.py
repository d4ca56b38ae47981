"""Pipelines: the runner skips complete steps and reruns changed ones; the demo recipe end to end (slow)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `pipelines` runs from the repository root; it is not an installed package

from pipelines.__main__ import main  # noqa: E402
from pipelines.runner import Step, StepFailed, run  # noqa: E402


def _touch_step(name: str, path: Path, text: str) -> Step:
    code = (f"import pathlib; p = pathlib.Path({str(path)!r}); "
            f"p.write_text(p.read_text() + {text!r} if p.exists() else {text!r})")
    return Step(name, [sys.executable, "-c", code])


def test_runner_skips_complete_steps_and_reruns_changed(tmp_path):
    log = tmp_path / "log.txt"
    steps = [_touch_step("a", log, "a"), _touch_step("b", log, "b")]
    assert run("t", tmp_path, iter(steps)) == 2
    assert run("t", tmp_path, iter(steps)) == 0  # both complete: nothing reruns
    assert log.read_text() == "ab"
    changed = [steps[0], _touch_step("b", log, "B")]
    assert run("t", tmp_path, iter(changed)) == 1  # only the changed step
    assert log.read_text() == "abB"
    assert json.loads((tmp_path / ".pipeline" / "b.json").read_text())["argv"] == changed[1].argv


def test_runner_stops_at_a_failing_step_without_marking_it(tmp_path):
    log = tmp_path / "log.txt"
    steps = [Step("bad", [sys.executable, "-c", "raise SystemExit(3)"]), _touch_step("after", log, "x")]
    with pytest.raises(StepFailed, match="bad failed"):
        run("t", tmp_path, iter(steps))
    assert not (tmp_path / ".pipeline" / "bad.json").exists() and not log.exists()


def test_cli_lists_steps_and_rejects_unknown_settings(tmp_path, capsys):
    assert main(["demo", "--dry-run", "--set", f"root={tmp_path}"]) == 0
    out = capsys.readouterr().out
    for step in ("data", "train", "offline", "rank", "curves", "sac"):
        assert f"run  {step}:" in out
    assert main(["demo", "--set", "nope=1"]) == 2


@pytest.mark.slow
def test_demo_recipe_end_to_end(tmp_path):
    root = tmp_path / "demo"
    cmd = [sys.executable, "-m", "pipelines", "demo", "--set", f"root={root}"]
    subprocess.run(cmd, cwd=REPO, check=True, timeout=1800)
    offline = json.loads((root / "offline.json").read_text())
    assert offline["episodes"] > 0 and 0.0 <= offline["auroc"] <= 1.0
    rank = json.loads((root / "rank.json").read_text())
    assert len(rank["rows"]) == 3
    assert (root / "curves.png").stat().st_size > 1000
    summary = json.loads((root / "sac" / "summary.json").read_text())
    assert summary["curves"]["vlc"]["steps"][-1] == 1500
    again = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True, timeout=600)
    assert again.stdout.count("(complete)") == 8  # a rerun skips every step (data, validate, summary, train, 4 evals)
