"""Weighted mixtures (`vlcmodel.data.mixture`): proportions follow the weights, not the sizes; batches stay from one
dataset and grouped; a resumed stream gives the same batches; the YAML and short forms parse."""

from __future__ import annotations

import itertools
import json
from collections import Counter
from pathlib import Path

import pytest
import torch

from vlcdata.core.errors import UserError
from vlcdata.sources.toy import ToySource, write_toy_dataset
from vlcmodel.data.batching import BatchSettings
from vlcmodel.data.mixture import MixtureCounts, MixtureStream, parse_mixture, smooth_round_robin
from vlcmodel.data.streams import StreamSettings


@pytest.fixture(scope="module")
def parts(tmp_path_factory) -> Path:
    from vlcdata.pipeline.job import DatasetJob, frame_info, write_dataset

    root = tmp_path_factory.mktemp("mixture")
    write_toy_dataset(root / "big", episodes=48, shards=4, size=32, seed=0)
    write_toy_dataset(root / "small", episodes=8, shards=2, size=32, seed=1, tasks=["push-left", "push-up"])
    source = ToySource(episodes=8, shards=2, size=32, seed=2)
    write_dataset(DatasetJob(out_dir=root / "lr", source=source, units=source.plan(), fingerprint={"lr": 1},
                             command="test", storage="lerobot", frame_info=frame_info(16, 32), workers=0, quiet=True))
    (root / "mix.yaml").write_text(f"""datasets:
  - name: big
    shards: {root}/big/train-*.tar
    weight: 0.6
  - name: small
    shards: {root}/small/train-*.tar
    weight: 0.3
    captions: {{"Push the block to the left target": "slide the block left"}}
  - name: lr
    lerobot: {root}/lr
    weight: 0.1
    tasks: [push-right]
""")
    return root


def stream(parts: Path, start: int = 0) -> MixtureStream:
    return MixtureStream(parse_mixture(str(parts / "mix.yaml")), StreamSettings(image_size=32, seed=3), 8,
                         shuffle_buffer=16, start_batches=start, batching=BatchSettings())


def test_smooth_round_robin_holds_the_weights_at_every_prefix() -> None:
    picks = list(itertools.islice(smooth_round_robin([0.6, 0.3, 0.1]), 1000))
    for n in range(1, 1001):
        c = Counter(picks[:n])
        assert all(abs(c[i] - n * w) <= 1 for i, w in enumerate([0.6, 0.3, 0.1]))


def test_ten_thousand_samples_follow_the_weights_not_the_sizes(parts: Path) -> None:
    mix = stream(parts)
    taken, tasks = Counter(), Counter()
    captions = set()
    for i, items in itertools.islice(mix.planned(), 1250):  # 1250 batches of 8: 10k samples, nothing decoded
        name = mix.entries[i].name
        taken[name] += len(items)
        for meta, *_ in items:
            tasks[name, meta["task"]] += 1
            captions.add((name, meta.get("caption")))
        if name == "big":  # grouped as for one dataset: 2 groups of 2 successes + 2 failures, each one task
            assert len({meta["task"] for meta, *_ in items}) <= 2
    total = sum(taken.values())
    assert total == 10_000
    for name, w in {"big": 0.6, "small": 0.3, "lr": 0.1}.items():  # sizes are 48, 8, 8 episodes
        assert abs(taken[name] / total - w) <= 0.02, taken
    assert {t for (n, t) in tasks if n == "lr"} == {"push-right"}  # the task filter
    assert ("small", "slide the block left") in captions and ("small", "Push the block to the left target") \
        not in captions  # the caption rewrite
    assert ("big", "Push the block to the left target") in captions  # only that entry's


def test_resume_gives_the_same_batches(parts: Path) -> None:
    first = list(itertools.islice(iter(stream(parts)), 9))
    resumed = list(itertools.islice(iter(stream(parts, start=4)), 5))
    assert [b["dataset"] for b in first][:3] == ["big", "small", "big"]
    for a, b in zip(first[4:], resumed, strict=True):
        assert a["dataset"] == b["dataset"] and a["key"] == b["key"] and a["caption"] == b["caption"]
        assert torch.equal(a["frames"], b["frames"]) and torch.equal(a["augment"], b["augment"])
    counts = MixtureCounts(stream(parts).entries)
    for b in first:
        counts.add(b)
    state = counts.state()
    assert sum(state["samples"].values()) == sum(len(b["key"]) for b in first)
    assert state["weights"] == pytest.approx({"big": 0.6, "small": 0.3, "lr": 0.1})


def test_short_form_and_errors(parts: Path) -> None:
    entries = parse_mixture(f"{parts}/big/train-*.tar@2,lerobot:{parts}/lr@1")
    assert [(e.kind, e.weight) for e in entries] == [("shards", 2.0), ("lerobot", 1.0)]
    assert [e.name for e in entries] == ["big", "lr"]  # a shard pattern is named after its directory
    with pytest.raises(UserError, match="not SPEC@WEIGHT"):
        parse_mixture("data/x.tar")
    with pytest.raises(UserError, match="weight must be a number above 0"):
        parse_mixture("data/x.tar@0")
    bad = parts / "bad.yaml"
    bad.write_text("datasets:\n  - shards: a.tar\n    lerobot: b\n")
    with pytest.raises(UserError, match="exactly one of"):
        parse_mixture(str(bad))
    bad.write_text("datasets:\n  - shards: x/a.tar\n  - shards: x/b-*.tar\n")
    with pytest.raises(UserError, match="two entries are named"):
        parse_mixture(str(bad))


def test_a_mixture_run_trains_resumes_exactly_and_records_its_proportions(parts: Path, tmp_path: Path) -> None:
    from safetensors.torch import load_file

    from vlcmodel.train.loop import TrainConfig, train
    from vlcmodel.train.rundir import checkpoint_dirs

    def cfg(out: Path, **kw) -> TrainConfig:  # equal weights: big, small, lr, big (smooth round-robin)
        mix = f"{parts}/big/train-*.tar@1,{parts}/small/train-*.tar@1,lerobot:{parts}/lr@1"
        return TrainConfig(out=str(out), mixture=mix, clip="tiny", image_size=32, batch_size=8, steps=4, warmup=2,
                           lr=1e-3, workers=0, shuffle_buffer=16, save_every=2, val_every=1000, log_every=1,
                           quiet=True, seed=0, **kw)

    train(cfg(tmp_path / "full"))
    train(cfg(tmp_path / "cut", stop_at=2))
    train(cfg(tmp_path / "cut", resume=True))
    a = load_file(str(checkpoint_dirs(tmp_path / "full")[-1] / "critic" / "model.safetensors"))
    b = load_file(str(checkpoint_dirs(tmp_path / "cut")[-1] / "critic" / "model.safetensors"))
    for k in a:  # the same batches in the same order: equal up to float summation order on one machine
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    states = [json.loads((checkpoint_dirs(tmp_path / r)[-1] / "trainer_state.json").read_text())
              for r in ("full", "cut")]
    assert states[0]["mixture"] == states[1]["mixture"]
    assert states[1]["mixture"]["samples"] == {"big": 16, "small": 8, "lr": 8}
    assert [e["name"] for e in states[1]["mixture"]["datasets"]] == ["big", "small", "lr"]
    config = json.loads((checkpoint_dirs(tmp_path / "cut")[-1] / "critic" / "config.json").read_text())
    assert config["mixture"]["samples"] == {"big": 16, "small": 8, "lr": 8}
