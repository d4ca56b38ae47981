"""The mw40-cpu recipe: its steps, where they write, and the results table it assembles from the evaluations' JSON."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `pipelines` runs from the repository root; it is not an installed package

from pipelines.__main__ import main  # noqa: E402
from pipelines.recipes import DEFAULTS, mw40_cpu, mw40_cpu_rl  # noqa: E402
from pipelines.results_table import build_table  # noqa: E402


def test_steps_write_under_root_and_rank_new_initial_states(tmp_path):
    settings = {**DEFAULTS["mw40-cpu"], "root": str(tmp_path / "r")}
    steps = {s.name: s.argv for s in mw40_cpu(settings)}
    assert list(steps) == ["data-mw40", "data-mw10", "embed", "train", "offline-mw40", "offline-mw10", "rank-mw40",
                           "rank-mw10", "conv-train", "conv-offline-mw40", "conv-offline-mw10", "conv-rank-mw40",
                           "conv-rank-mw10", "table"]
    root = str(tmp_path / "r")
    for name, argv in steps.items():
        outs = [argv[i + 1] for i, a in enumerate(argv) if a in ("--out", "--root")]
        assert outs and all(o.startswith(root) for o in outs), name
    # the default critic: the packaged tower encodes the training frames once, at its own input size
    embed, train = steps["embed"], steps["train"]
    assert embed[embed.index("--clip") + 1] == "efficientnet-lite0" and embed[embed.index("--image-size") + 1] == "224"
    assert train[train.index("--features") + 1] == embed[embed.index("--out") + 1] == f"{root}/features"
    assert train[train.index("--out") + 1] == f"{root}/critic"  # best -> ROOT/critic/best
    assert "--freeze-text" in train and "--resume" in train
    assert (train[train.index("--ranking") + 1], train[train.index("--alpha") + 1]) == ("absolute", "33.0")
    # the conv comparison row: pixels, trained from scratch, in ROOT/conv
    conv = steps["conv-train"]
    assert conv[conv.index("--clip") + 1] == "conv" and conv[conv.index("--out") + 1] == f"{root}/conv/critic"
    for prefix, critic in (("", f"{root}/critic/best"), ("conv-", f"{root}/conv/critic/best")):
        for split in ("mw40", "mw10"):
            argv = steps[f"{prefix}rank-{split}"]
            assert argv[argv.index("--seed") + 1] == "1"  # the data are generated with seed 0
            assert argv[argv.index("--critic") + 1] == critic
    rank = steps["rank-mw10"]
    assert rank[rank.index("--resolution") + 1] == "64"  # rendered at the data's resolution, resized to the tower's


def test_without_a_tower_the_conv_critic_is_the_default_and_lorel_a_second_row(tmp_path):
    settings = {**DEFAULTS["mw40-cpu"], "root": str(tmp_path / "r"), "tower": "", "lorel": 1}
    steps = {s.name: s.argv for s in mw40_cpu(settings)}
    assert list(steps) == ["data-mw40", "data-mw10", "train", "offline-mw40", "offline-mw10", "rank-mw40", "rank-mw10",
                           "train-lorel", "lorel-offline-mw40", "lorel-offline-mw10", "lorel-rank-mw40",
                           "lorel-rank-mw10", "table"]
    assert steps["train"][steps["train"].index("--clip") + 1] == "conv"
    assert steps["train"][steps["train"].index("--out") + 1] == f"{tmp_path}/r/critic"
    assert steps["train-lorel"][steps["train-lorel"].index("--objective") + 1] == "lorel"
    assert "--objective" not in steps["train"]


def test_cli_dry_run_honours_root(tmp_path, capsys):
    assert main(["mw40-cpu", "--dry-run", "--set", f"root={tmp_path}/x", "--set", "train_steps=10"]) == 0
    out = capsys.readouterr().out
    assert f"--out {tmp_path}/x/conv/critic " in out and "--steps 10 " in out and "run  table:" in out


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def test_results_table_arranges_the_evaluations_numbers(tmp_path):
    motion40 = {"rows": [], "mean": 0.35}
    _write(tmp_path / "rank-mw40.json", {"rows": [], "mean": 0.925, "baselines": {"motion": motion40, "chance": 1 / 6}})
    _write(tmp_path / "rank-mw10.json", {"rows": [], "mean": 0.65,
                                         "baselines": {"motion": {"rows": [], "mean": 0.5}, "chance": 1 / 6}})
    _write(tmp_path / "offline-mw40.json", {"auroc": 0.961, "retrieval_r1": 0.8,
                                            "baselines": {"motion": {"auroc": 0.62}}})
    _write(tmp_path / "offline-mw10.json", {"auroc": 0.7, "retrieval_r1": None,
                                            "baselines": {"motion": {"auroc": 0.705}}})
    _write(tmp_path / "critic" / "best" / "config.json", {"critic": {"clip": "efficientnet-lite0", "fusion": "early",
                                                                     "text_tower": "minilm"}, "step": 400})
    _write(tmp_path / "critic" / "checkpoints" / "step-0000400" / "trainer_state.json",
           {"config": {"features": "f", "freeze_text": True, "ranking": "absolute", "alpha": 33.0}})
    _write(tmp_path / "conv" / "rank-mw10.json", {"rows": [], "mean": 0.3})
    text = build_table(tmp_path)
    assert ("| VLC | `--clip efficientnet-lite0`, tower frozen (trained on its stored features), text tower `minilm` "
            "frozen, early fusion, absolute ranking, alpha 33.0, best at step 400 |") in text
    assert "| VLC (this recipe's critic) | 92.5 | 65.0 |" in text
    assert "| VLC, conv from scratch | - | 30.0 |" in text
    assert "| motion rule (last vs first frame) | 35.0 | 50.0 |" in text
    assert "| chance | 16.7 | 16.7 |" in text
    for name, value in (("VLC", "80.0"), ("RoboCLIP", "46.0"), ("LOReL", "36.0")):
        assert f"| paper: {name} (reported, pretrained CLIP, GPU) | - | {value} |" in text
    assert "| VLC (this recipe's critic) | 0.961 | 0.700 | 80.0 | - |" in text
    assert "| motion rule | 0.620 | 0.705 | - | - |" in text
    assert "| MW40 held-out episodes AUROC >= 0.95 | 0.961 | yes |" in text
    assert "| MW40 1-of-6 at new initial states >= 95% | 92.5 | no |" in text
    assert "| MW10 1-of-6 >= 60%, aiming for the paper's 80% | 65.0 | yes |" in text
    assert "| MW10 1-of-6 above the motion rule (50.0) | 65.0 | yes |" in text
    assert "| MW10 test AUROC above the motion rule (0.705) | 0.700 | no |" in text
    # a recipe run with `--set conv=0` has no conv steps: no conv rows (they read "--clip ?" and "-" before)
    shutil.rmtree(tmp_path / "conv")
    text = build_table(tmp_path)
    assert "conv from scratch" not in text and "?" not in text
    assert "| VLC (this recipe's critic) | 92.5 | 65.0 |" in text


def test_the_rl_recipe_trains_and_uses_the_conv_critic_with_the_mw40_cpu_steps(tmp_path):
    """mw40-cpu-rl without --set critic: the conv critic docs/rl.md measured, by the very steps (names and argv)
    of the mw40-cpu recipe, so one ROOT serves both recipes and neither retrains the other's critic."""
    root = str(tmp_path / "r")
    cpu = {s.name: s.argv for s in mw40_cpu({**DEFAULTS["mw40-cpu"], "root": root})}
    rl = list(mw40_cpu_rl({**DEFAULTS["mw40-cpu-rl"], "root": root}))
    assert [s.name for s in rl] == ["data-mw40", "data-mw10", "conv-train", "rl-sac", "rl-report"]
    assert all(s.argv == cpu[s.name] for s in rl[:3])
    runs = json.loads(rl[3].argv[rl[3].argv.index("--commands") + 1])
    vlc = [argv for argv in runs if argv[argv.index("--reward") + 1] == "vlc"]
    assert vlc and all(argv[argv.index("--critic") + 1] == f"{root}/conv/critic/best" for argv in vlc)
