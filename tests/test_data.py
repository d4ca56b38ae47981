"""Streaming loader: distinct-frame masks, selective decoding, per-video augmentation, splits, resume."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch

import vlcdata.formats.webdataset.training as data
from vlcdata.core import sampling
from vlcdata.core.errors import DataError
from vlcdata.pipeline.job import DatasetJob, write_dataset
from vlcdata.pipeline.units import WorkUnit
from vlcdata.sources.toy import toy_episode, write_toy_dataset
from vlcmodel.data.augment import device_inputs
from vlcmodel.data.streams import StreamSettings, make_loader, training_stream
from vlcmodel.model.preprocess import pixels_from_uint8


class StaticEpisodes:
    """One toy episode per unit whose frames are all identical: shows whether augmentation differs per frame."""

    name = "static"

    def plan(self) -> list[WorkUnit]:
        return [WorkUnit(i, str(i)) for i in range(2)]

    def read_unit(self, unit: WorkUnit, writer) -> None:
        ep = toy_episode(unit.index, "push-left", True, "train", num_steps=30, stored=16, size=48)
        ep.frames[:] = ep.frames[-1]
        writer.add(ep)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    return [str(p) for p in write_toy_dataset(root / "train", episodes=16, shards=4, num_steps=40, stored=16)]


def test_expand_shards_globs_and_brace_lists(shards):
    root = shards[0].rsplit("/", 1)[0]
    assert data.expand_shards(f"{root}/train-*.tar") == shards
    assert data.expand_shards(f"{root}/train-{{000000..000003}}.tar") == shards
    assert data.expand_shards(f"{root}/train-000000.tar::{root}/train-000003.tar") == [shards[0], shards[3]]


def test_short_episodes_are_masked_by_distinct_stored_frames(tmp_path):
    # 7 original steps stored as 16 frames (steps repeat): only 7 distinct frames, so 5 padded positions
    paths = write_toy_dataset(tmp_path / "short", episodes=2, shards=1, num_steps=7, stored=16, failures=False)
    batch = next(iter(training_stream("shards", [str(p) for p in paths], StreamSettings(image_size=32), 2)))
    assert batch["frames"].shape == (2, 12, 32, 32, 3) and batch["frames"].dtype == torch.uint8
    assert batch["mask"].sum(1).tolist() == [7, 7]
    assert batch["steps"][0].tolist() == [0, 1, 2, 3, 4, 5, 6, 6, 6, 6, 6, 6]
    val = next(iter(training_stream("shards", [str(p) for p in paths], StreamSettings(image_size=32, train=False), 2,
                                repeat=False)))
    assert val["steps"][0].tolist() == [0, 1, 2, 3, 4, 5, 6, 6, 6, 6, 6, 6]


def test_only_selected_jpegs_are_decoded(shards, monkeypatch):
    calls = []
    real = data.decode_jpeg_for
    monkeypatch.setattr(data, "decode_jpeg_for", lambda b, size: calls.append(1) or real(b, size))
    batch = next(iter(training_stream("shards", shards, StreamSettings(image_size=32), 4)))
    assert batch["mask"].all()  # 16 distinct stored frames -> 12 picked
    assert len(calls) == 4 * 12  # of 4 x 16 stored JPEGs


def test_train_sampling_is_random_per_epoch_but_deterministic_per_seed(shards):
    s = StreamSettings(image_size=32, seed=3)
    a = [next(iter(training_stream("shards", shards, s, 4, shuffle_buffer=8))) for _ in range(2)]
    assert a[0]["key"] == a[1]["key"] and torch.equal(a[0]["frames"], a[1]["frames"])
    other = next(iter(training_stream("shards", shards, StreamSettings(image_size=32, seed=4), 4, shuffle_buffer=8)))
    assert other["key"] != a[0]["key"] or not torch.equal(other["steps"], a[0]["steps"])
    steps = a[0]["steps"][0]
    assert (steps[1:] > steps[:-1]).all()  # one frame per interval, in order


def test_augmentation_shares_parameters_across_frames_of_a_video(tmp_path):
    source = StaticEpisodes()
    write_dataset(DatasetJob(out_dir=tmp_path / "static", source=source, units=source.plan(),
                             fingerprint={"static": 1}, command="test", workers=0, quiet=True))
    paths = sorted(str(p) for p in (tmp_path / "static").glob("train-*.tar"))
    batch = next(iter(training_stream("shards", paths, StreamSettings(image_size=32), 2)))
    assert batch["augment"].shape == (2, 8)  # workers only decode: the parameters travel with the batch
    px = device_inputs(batch, torch.device("cpu"))  # what the trainer feeds the critic, augmented on its device
    assert px.shape == (2, 12, 3, 32, 32)
    for v in range(2):  # identical stored frames stay identical after augmentation
        assert torch.equal(px[v], px[v, :1].expand_as(px[v]))
    plain_batch = next(iter(training_stream("shards", paths, StreamSettings(image_size=32, augment=False), 2)))
    assert plain_batch["augment"] is None and torch.equal(plain_batch["frames"], batch["frames"])
    plain = device_inputs(plain_batch, torch.device("cpu"))
    assert torch.allclose(plain, pixels_from_uint8(batch["frames"]), atol=1e-6)
    assert not torch.equal(px, plain)  # ... but they are augmented


def test_ranks_read_disjoint_shards(shards, monkeypatch):
    seen = []
    for rank in range(2):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        stream = training_stream("shards", shards, StreamSettings(image_size=32, augment=False), 4, repeat=False)
        seen.append({k for b in stream for k in b["key"]})
    assert seen[0] and seen[1] and not seen[0] & seen[1]
    assert len(seen[0] | seen[1]) == 16


def test_shuffle_buffer_gives_webdataset_shuffle_orders():
    """Our buffer keeps the sample order runs had when the trainer read through webdataset (its public
    `shuffle` stage is the oracle), so the switch to the project's tar reader changed no training run."""
    import webdataset as wds

    for size, initial, seed, n in [(16, 16, 3, 100), (256, 64, 7, 1000), (8, 2, 0, 5), (4, 4, 1, 0)]:
        theirs = list(wds.shuffle(size, initial, seed=seed)(iter(range(n))))
        assert list(sampling.shuffle_buffer(range(n), size, initial, seed)) == theirs


def test_pipe_urls_stream_through_the_same_reader(shards):
    settings = StreamSettings(image_size=32, train=False)
    local = [b["key"] for b in training_stream("shards", shards, settings, 4, repeat=False)]
    piped = [b["key"] for b in training_stream("shards", [f"pipe:cat {s}" for s in shards], settings, 4, repeat=False)]
    assert piped == local and sum(len(k) for k in local) == 16


def test_spawned_workers_resume_exactly_where_a_run_stopped(shards):
    settings = StreamSettings(image_size=32)
    it = iter(make_loader(training_stream("shards", shards, settings, 2), 2))
    first = [next(it)["key"] for _ in range(7)]
    resumed = iter(make_loader(training_stream("shards", shards, settings, 2, start_batches=3), 2))
    assert [next(resumed)["key"] for _ in range(4)] == first[3:]


class FourEpisodes:
    name = "four"

    def plan(self) -> list[WorkUnit]:
        return [WorkUnit(0, "0")]

    def read_unit(self, unit: WorkUnit, writer) -> None:
        from conftest import synthetic_episode

        for i in range(4):
            writer.add(synthetic_episode(unit.index * 4 + i, success=i % 2 == 0, num_frames=8))


def test_lerobot_stream_reads_episodes_through_the_reader(tmp_path):
    source = FourEpisodes()
    write_dataset(DatasetJob(out_dir=tmp_path / "lr", source=source, units=source.plan(), fingerprint={"lr": 1},
                             command="test", storage="lerobot", workers=0, quiet=True))
    stream = training_stream("lerobot", str(tmp_path / "lr"), StreamSettings(image_size=32), 2, repeat=False)
    batches = list(stream)
    assert sum(len(b["key"]) for b in batches) == 4
    assert batches[0]["frames"].shape == (2, 12, 32, 32, 3)
    assert all(int(m.sum()) == 8 for b in batches for m in b["mask"])
    assert batches[0]["frames"].dtype == torch.uint8


def _jpeg(width: int, height: int) -> bytes:
    import io

    from PIL import Image

    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([(xx * 255 // width), (yy * 255 // height), np.full_like(xx, 90)], -1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


@pytest.mark.parametrize("decoder", ["simplejpeg", "pil"])
def test_large_jpegs_decode_at_reduced_dct_scale_never_below_the_training_size(monkeypatch, decoder):
    from vlcdata.formats.webdataset import training as data

    if decoder == "pil":
        monkeypatch.setattr(data, "simplejpeg", None)
    else:
        assert data.simplejpeg is not None  # a project dependency: the fast path is what runs
    decode_jpeg_for = data.decode_jpeg_for
    assert decode_jpeg_for(_jpeg(640, 480), 224).shape == (240, 320, 3)  # 1/2: short side 240 >= 224
    assert decode_jpeg_for(_jpeg(640, 480), 64).shape == (60 * 2, 80 * 2, 3)  # 1/4: 120 >= 64 (1/8 gives 60)
    assert decode_jpeg_for(_jpeg(600, 600), 224).shape == (300, 300, 3)  # 1/2, never libjpeg's 3/8 (225)
    assert decode_jpeg_for(_jpeg(400, 300), 224).shape == (300, 400, 3)  # under 2x: full size
    for bad in (b"not a jpeg", _jpeg(64, 48)[:300]):  # garbage, and a truncated file
        with pytest.raises(DataError, match="undecodable JPEG"):
            decode_jpeg_for(bad, 32)


def test_the_fast_and_the_pil_jpeg_decoders_give_the_same_pixels(monkeypatch):
    from vlcdata.formats.webdataset import training as data

    cases = [(_jpeg(w, h), size) for (w, h), size in [((224, 224), 224), ((640, 480), 224), ((640, 480), 64),
                                                      ((601, 449), 224), ((96, 72), 32)]]
    fast = [data.decode_jpeg_for(b, size) for b, size in cases]
    monkeypatch.setattr(data, "simplejpeg", None)
    for (b, size), got in zip(cases, fast, strict=True):
        assert np.array_equal(got, data.decode_jpeg_for(b, size))


def test_the_tar_scanner_gives_the_readers_samples_and_falls_back_on_unusual_tars(shards, tmp_path):
    import tarfile

    from vlcdata.formats.webdataset.reader import iter_tar_samples
    from vlcdata.formats.webdataset.tarscan import iter_local_samples

    for shard in shards:
        assert list(iter_local_samples(shard)) == list(iter_tar_samples(shard))
    long = tmp_path / "pax.tar"  # a long member name needs a pax header: the scanner hands over to tarfile
    with tarfile.open(long, "w", format=tarfile.PAX_FORMAT) as tar:
        for name, payload in (("k" * 120 + ".json", b"{}"), ("k" * 120 + ".f000.jpg", b"x")):
            info = tarfile.TarInfo(name)
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))
    assert list(iter_local_samples(long)) == [("k" * 120, {"json": b"{}", "f000.jpg": b"x"})]
    broken = tmp_path / "broken.tar"
    broken.write_bytes(Path(shards[0]).read_bytes()[:2000])  # inside the first JPEG
    with pytest.raises(DataError):
        list(iter_local_samples(broken))
