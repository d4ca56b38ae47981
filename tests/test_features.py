"""Frozen-feature training: `vlcmodel embed` writes resumable, rank-sharded feature units; the feature stream
replays the pixel stream's order, positions and batches; `train --features` trains without the image tower."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.cli import app
from vlcmodel.data.batching import BatchSettings
from vlcmodel.data.embed import embed
from vlcmodel.data.features import load_unit, read_manifest
from vlcmodel.data.streams import StreamSettings, training_stream
from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic
from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8
from vlcmodel.train.loop import TrainConfig, train


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("feat")
    shards = write_toy_dataset(root / "train", episodes=24, shards=3, size=32, seed=0)
    encoder = build_critic("conv", image_size=32, embed_dim=32, seed=3)
    save_critic(encoder, root / "encoder")
    return root, [str(p) for p in shards]


def test_embed_writes_every_frames_features_with_checksums_and_resumes(toy, tmp_path):
    root, shards = toy
    out = tmp_path / "f"
    res = CliRunner().invoke(app, ["embed", "--shards", f"{root}/train/train-*.tar", "--critic",
                                   str(root / "encoder"), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    manifest = read_manifest(out)
    assert manifest["version"] == 1 and manifest["dim"] == 32 and manifest["episodes"] == 24
    assert [u["source"] for u in manifest["units"]] == shards
    encoder = load_critic(root / "encoder")
    feats, offsets, metas = load_unit(out, 0)
    episodes = list(iter_stored(Path(shards[0])))
    assert [m["key"] for m in metas] == [e.key for e in episodes]
    assert manifest["frames"] == sum(u["frames"] for u in manifest["units"]) == 24 * 16
    with torch.no_grad():  # the stored features are the tower's output on every stored frame (float16)
        frames = torch.from_numpy(resize_crop_uint8(episodes[1].frames(), 32))
        want = encoder.encode_frames(pixels_from_uint8(frames)[None])[0]
    got = torch.from_numpy(feats[offsets[1] : offsets[2]].astype(np.float32))
    assert got.shape == (16, 32)
    torch.testing.assert_close(got, want, rtol=2e-3, atol=2e-3)
    unit_file = out / manifest["units"][1]["files"][0]["file"]
    before = {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()}
    unit_file.write_bytes(b"damaged")  # a damaged unit is encoded again, the intact ones are skipped
    assert embed(f"{root}/train/train-*.tar", out, critic_dir=str(root / "encoder"), quiet=True) == manifest
    after = {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()}
    assert sorted(n for n in before if before[n] != after[n]) == ["000001.json", "000001.safetensors"]
    res = CliRunner().invoke(app, ["embed", "--shards", f"{root}/train/train-00000[01].tar", "--critic",
                                   str(root / "encoder"), "--out", str(out), "--quiet"])
    assert res.exit_code == 2 and "another run" in res.output  # a different source list is refused


def test_ranks_share_the_units_and_the_last_writes_the_manifest(toy, tmp_path):
    root, _ = toy
    out = tmp_path / "f"
    spec = f"{root}/train/train-*.tar"
    assert embed(spec, out, critic_dir=str(root / "encoder"), rank=0, world_size=2, quiet=True) is None
    assert sorted(p.name for p in (out / "units").glob("*.safetensors")) == ["000000.safetensors",
                                                                              "000002.safetensors"]
    manifest = embed(spec, out, critic_dir=str(root / "encoder"), rank=1, world_size=2, quiet=True)
    assert manifest is not None and len(manifest["units"]) == 3 and (out / "features.json").is_file()


def test_feature_batches_are_the_pixel_batches_without_the_pixels(toy, tmp_path):
    root, shards = toy
    out = tmp_path / "f"
    embed(f"{root}/train/train-*.tar", out, critic_dir=str(root / "encoder"), quiet=True)
    settings, batching = StreamSettings(image_size=32, seed=5), BatchSettings(successes=1, failures=1)
    pixel = iter(training_stream("shards", shards, settings, 4, shuffle_buffer=8, batching=batching))
    feature = iter(training_stream("features", out, settings, 4, shuffle_buffer=8, batching=batching))
    encoder = load_critic(root / "encoder")
    for _ in range(8):  # two epochs' worth
        a, b = next(pixel), next(feature)
        assert a["key"] == b["key"] and torch.equal(a["steps"], b["steps"]) and torch.equal(a["mask"], b["mask"])
        assert b["frames"] is None and b["augment"] is None and b["features"].shape == (4, 12, 32)
        with torch.no_grad():  # workers ship the frames unaugmented: the tower on them gives the stored features
            want = encoder.encode_frames(pixels_from_uint8(a["frames"]))
        torch.testing.assert_close(b["features"], want, rtol=2e-3, atol=2e-3)


def test_train_on_features_keeps_the_frozen_tower_and_learns_the_rest(toy, tmp_path):
    root, _ = toy
    out = tmp_path / "f"
    embed(f"{root}/train/train-*.tar", out, critic_dir=str(root / "encoder"), quiet=True)
    run = tmp_path / "run"
    cfg = TrainConfig(out=str(run), features=str(out), batch_size=8, steps=6, warmup=2, lr=1e-3, workers=0,
                      shuffle_buffer=8, save_every=3, val_every=1000, log_every=1, quiet=True, seed=0)
    last = train(cfg)
    assert np.isfinite(last["loss"]) and last["step"] == 6
    encoder = load_file(str(root / "encoder" / "model.safetensors"))
    trained = load_file(str(run / "best" / "model.safetensors"))
    fresh = build_critic("conv", image_size=32, embed_dim=32, seed=0).state_dict()
    for k in encoder:
        if k.startswith("vision."):
            assert torch.equal(trained[k], encoder[k]), k  # frozen
    assert not torch.equal(trained["head.weight"], fresh["head.weight"])  # the temporal side learned
    critic = load_critic(run / "best")  # and the saved critic scores pixels with the tower the features came from
    assert critic.config.embed_dim == 32 and critic.image_size == 32


def test_a_manifest_naming_a_file_outside_the_directory_is_refused(toy, tmp_path):
    import json

    root, _ = toy
    out = tmp_path / "f"
    embed(f"{root}/train/train-*.tar", out, critic_dir=str(root / "encoder"), quiet=True)
    (tmp_path / "secret").write_bytes(b"not ours")
    manifest = json.loads((out / "features.json").read_text())
    manifest["units"][0]["files"][0]["file"] = "../secret"
    (out / "features.json").write_text(json.dumps(manifest))
    res = CliRunner().invoke(app, ["train", "--features", str(out), "--out", str(tmp_path / "run"), "--steps", "1",
                                   "--quiet"])
    assert res.exit_code == 1 and res.output.startswith(f"error: {out}: features.json names a unit file outside it"), \
        res.output
    assert "Traceback" not in res.output and not (tmp_path / "run" / "checkpoints").exists()
