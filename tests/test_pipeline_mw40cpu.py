"""The mw40-cpu recipe: its steps, where they write, and the results table it assembles from the evaluations' JSON."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `pipelines` runs from the repository root; it is not an installed package

from pipelines.__main__ import main  # noqa: E402
from pipelines.recipes import DEFAULTS, mw40_cpu  # noqa: E402
from pipelines.results_table import build_table  # noqa: E402


def test_steps_write_under_root_and_rank_new_initial_states(tmp_path):
    settings = {**DEFAULTS["mw40-cpu"], "root": str(tmp_path / "r")}
    steps = {s.name: s.argv for s in mw40_cpu(settings)}
    assert list(steps) == ["data-mw40", "data-mw10", "train", "offline-mw40", "offline-mw10", "rank-mw40", "rank-mw10",
                           "train-lorel", "lorel-offline-mw40", "lorel-offline-mw10", "lorel-rank-mw40",
                           "lorel-rank-mw10", "table"]
    root = str(tmp_path / "r")
    for name, argv in steps.items():
        outs = [argv[i + 1] for i, a in enumerate(argv) if a in ("--out", "--root")]
        assert outs and all(o.startswith(root) for o in outs), name
    assert steps["train"][steps["train"].index("--out") + 1] == f"{root}/critic"  # best -> ROOT/critic/best
    assert "--resume" in steps["train"] and "--objective" not in steps["train"]
    assert steps["train-lorel"][steps["train-lorel"].index("--objective") + 1] == "lorel"
    for name in ("rank-mw40", "rank-mw10"):
        argv = steps[name]
        assert argv[argv.index("--seed") + 1] == "1"  # the data are generated with seed 0
        assert argv[argv.index("--critic") + 1] == f"{root}/critic/best"


def test_cli_dry_run_honours_root(tmp_path, capsys):
    assert main(["mw40-cpu", "--dry-run", "--set", f"root={tmp_path}/x", "--set", "train_steps=10"]) == 0
    out = capsys.readouterr().out
    assert f"--out {tmp_path}/x/critic " in out and "--steps 10 " in out and "run  table:" in out


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def test_results_table_arranges_the_evaluations_numbers(tmp_path):
    motion40 = {"rows": [], "mean": 0.35}
    _write(tmp_path / "rank-mw40.json", {"rows": [], "mean": 0.925, "baselines": {"motion": motion40, "chance": 1 / 6}})
    _write(tmp_path / "rank-mw10.json", {"rows": [], "mean": 0.55,
                                         "baselines": {"motion": {"rows": [], "mean": 0.5}, "chance": 1 / 6}})
    _write(tmp_path / "offline-mw40.json", {"auroc": 0.961, "retrieval_r1": 0.8,
                                            "baselines": {"motion": {"auroc": 0.62}}})
    _write(tmp_path / "offline-mw10.json", {"auroc": 0.7, "retrieval_r1": None})
    _write(tmp_path / "lorel" / "rank-mw10.json", {"rows": [], "mean": 0.3})
    text = build_table(tmp_path)
    assert "| VLC (this recipe) | 92.5 | 55.0 |" in text
    assert "| LOReL objective (this recipe) | - | 30.0 |" in text
    assert "| motion rule (last vs first frame) | 35.0 | 50.0 |" in text
    assert "| chance | 16.7 | 16.7 |" in text
    for name, value in (("VLC", "80.0"), ("RoboCLIP", "46.0"), ("LOReL", "36.0")):
        assert f"| paper: {name} (reported, pretrained CLIP, GPU) | - | {value} |" in text
    assert "| VLC (this recipe) | 0.961 | 0.700 | 80.0 | - |" in text
    assert "| motion rule | 0.620 | - | - | - |" in text
    assert "| MW40 held-out episodes AUROC >= 0.95 | 0.961 | yes |" in text
    assert "| MW40 1-of-6 at new initial states >= 90% | 92.5 | yes |" in text
    assert "aiming for the paper's 80% | 55.0 | yes |" in text
    # a recipe run with `--set lorel=0` has no LOReL steps: no LOReL rows (they read "--clip ?" and "-" before)
    shutil.rmtree(tmp_path / "lorel")
    text = build_table(tmp_path)
    assert "LOReL objective" not in text and "?" not in text
    assert "| VLC (this recipe) | 92.5 | 55.0 |" in text


def test_the_tower_row_embeds_once_trains_on_features_and_joins_the_table(tmp_path):
    settings = {**DEFAULTS["mw40-cpu"], "root": str(tmp_path / "r"), "tower": "efficientnet-lite0"}
    steps = {s.name: s.argv for s in mw40_cpu(settings)}
    assert [n for n in steps if n.startswith("tower-")] == ["tower-embed", "tower-train", "tower-offline-mw40",
                                                            "tower-offline-mw10", "tower-rank-mw40", "tower-rank-mw10"]
    assert steps["tower-train"][steps["tower-train"].index("--features") + 1] == f"{tmp_path}/r/tower/features"
    rank = steps["tower-rank-mw10"]
    assert rank[rank.index("--resolution") + 1] == "64"  # rendered at the data's resolution, resized to the tower's
    assert "tower-embed" not in {s.name for s in mw40_cpu({**settings, "tower": ""})}
    root = tmp_path / "t"
    _write(root / "tower" / "critic" / "best" / "config.json", {"critic": {"clip": "efficientnet-lite0"}, "step": 9})
    _write(root / "tower" / "rank-mw10.json", {"rows": [], "mean": 0.45})
    text = build_table(root)
    assert "| VLC, frozen efficientnet-lite0 features (this recipe) | - | 45.0 |" in text
