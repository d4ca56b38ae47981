"""`vlcdata ingest openx` on small RLDS datasets built here with tensorflow_datasets (see openx_fixtures)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import openx_fixtures as fx  # tests/ is on sys.path (rootdir conftest); TF is imported lazily there
import pytest
import yaml
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core.sampling import storage_indices
from vlcdata.core.splits import hash_split
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.sources import openx as src


def _installed(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


# Decided without importing TensorFlow, so collecting the suite stays cheap (TF loads only when these run).
pytestmark = pytest.mark.skipif(not (_installed("tensorflow") and _installed("tensorflow_datasets")),
                                reason="needs the openx extra: pip install '.[openx]'")

REPO = Path(__file__).resolve().parents[1]
FRAMES, RES = 8, 32
COMMON = ["--frames", str(FRAMES), "--resolution", str(RES), "--quiet"]


def run(*args: str):
    return CliRunner().invoke(app, ["ingest", "openx", *args])


def stored(out: Path) -> dict[str, list]:
    """dataset -> [StoredEpisode, ...] in shard order."""
    by: dict[str, list] = {}
    for tar in sorted(out.glob("*.tar")):
        for ep in iter_stored(tar):
            by.setdefault(ep.meta["dataset"], []).append(ep)
    return by


def shard_hashes(out: Path) -> dict[str, str]:
    return {s["file"]: s["sha256"] for s in json.loads((out / "manifest.json").read_text())["shards"]}


@pytest.fixture(scope="module")
def oxe_dir(tmp_path_factory) -> Path:
    return fx.build_all(tmp_path_factory.mktemp("open_x"))


@pytest.fixture(scope="module")
def ingested(oxe_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ingest") / "openx"
    res = run("--data-dir", str(oxe_dir), "--datasets", "language", "--out", str(out), "--workers", "0", *COMMON)
    assert res.exit_code == 0, res.output
    return out


def test_catalog_lists_every_required_dataset_with_sources():
    cat = src.load_catalog()
    for name, camera, path, enc in [
        ("fractal20220817_data", "image", "steps/observation/natural_language_instruction", "string"),
        ("bridge", "image", "steps/observation/natural_language_instruction", "string"),
        ("taco_play", "rgb_static", "steps/observation/natural_language_instruction", "string"),
        ("language_table", "rgb", "steps/observation/instruction", "char_codes"),
        ("austin_buds_dataset_converted_externally_to_rlds", "image", "steps/language_instruction", "string"),
    ]:
        s = cat[name]
        assert (s.image_key, s.instruction_path, s.instruction_encoding) == (camera, path, enc)
        assert s.embodiment and s.fps > 0 and s.citation
    assert not cat["kuka"].language_subset and cat["language_table"].language_subset
    header = (REPO / "manifests" / "openx.yaml").read_text()
    assert "oxe_dataset_configs.py" in header and "lerobot" in header  # says where the facts came from


def test_ingest_captions_counts_and_skips(ingested):
    m = json.loads((ingested / "manifest.json").read_text())
    expected = {f.name: sum(len(v) for v in f.splits.values()) - len(f.empty_instruction) for f in fx.FIXTURES}
    assert {k: v["episodes"] for k, v in m["by_dataset"].items()} == expected
    assert {k: v["frames"] for k, v in m["by_dataset"].items()} == {k: FRAMES * n for k, n in expected.items()}
    assert m["totals"]["successes"] == m["totals"]["episodes"] == sum(expected.values())
    reasons = sorted((r["item"].split("/")[0], r["reason"]) for r in m["rejected"])
    assert reasons == [("fractal20220817_data", "no instruction"), ("language_table", "no instruction")]
    assert {k: v.get("rejected", 0) for k, v in m["by_dataset"].items()} == \
        {k: len(fx.BY_NAME[k].empty_instruction) for k in expected}
    assert set(m["sources"]) == set(expected)
    assert all(v["citation"] for k, v in m["sources"].items() if k != "bridge_dataset")  # catalogued
    assert m["sources"]["bridge_dataset"]["keys_from"] == "inferred"
    assert m["config"]["split_rule"] == "source"
    assert {s: c["episodes"] for s, c in m["by_split"].items()} == {"train": 20, "test": 2, "val": 2}
    card = (ingested / "README.md").read_text()
    assert "open_x_embodiment_rt_x_2023" in card and "embodiment: Franka" in card
    assert "### fractal20220817_data\n\n- stored: 5 episodes, 40 frames; skipped: 1" in card


def test_frames_come_from_the_primary_camera_in_step_order(ingested):
    by = stored(ingested)
    for f in fx.FIXTURES:
        eps = by[f.name]
        numbers = []
        for ep in eps:
            meta = ep.meta
            n = int(meta["caption"].split("task ")[1].split(":")[0])
            numbers.append((meta["extra"]["rlds_split"], meta["extra"]["file"], n))
            assert meta["caption"] == fx.caption(f, n)  # first non-empty instruction, decoded (char codes too)
            length = f.splits[meta["extra"]["rlds_split"]][fx.episode_numbers(f)[meta["extra"]["rlds_split"]].index(n)]
            assert meta["num_steps"] == length
            assert meta["frame_steps"] == storage_indices(length, FRAMES).tolist()
            assert meta["camera"] == f.camera and meta["success"] is True
            assert meta["split"] == meta["extra"]["rlds_split"]  # the source's split, kept
            assert meta["action"] == [fx.action_row(f, n, t) for t in meta["frame_steps"]]
            want_state = [fx.state_row(f, n, t) for t in meta["frame_steps"]]
            assert meta.get("state") == (None if want_state[0] is None else want_state)
            frames = ep.frames()
            assert frames.shape == (FRAMES, RES, RES, 3)
            for img, step in zip(frames, meta["frame_steps"], strict=True):
                want = np.array(fx.primary_colour(f, n, step), dtype=float)
                assert np.abs(img.reshape(-1, 3).mean(0) - want).max() < 8, (f.name, n, step)
        assert numbers == sorted(numbers)  # file order, then record order
    keys = [e.meta["key"] for eps in by.values() for e in eps]
    assert len(set(keys)) == len(keys) and all(len(k) + len(".f000.jpg") <= 100 for k in keys)


def test_reading_matches_tfds_as_dataset(oxe_dir):
    """Our per-file record parse yields tfds's own episodes, in tfds's order, with its pixels."""
    import tensorflow_datasets as tfds

    name = "fractal20220817_data"
    builder = tfds.builder_from_directory(str(oxe_dir / name / "0.1.0"))
    theirs = []
    for ex in builder.as_dataset(split="train", shuffle_files=False):
        steps = list(ex["steps"])
        theirs.append(([s["observation"]["natural_language_instruction"].numpy() for s in steps],
                       np.stack([s["observation"]["image"].numpy() for s in steps])))
    spec = src.load_catalog()[name]
    ours = []
    for plan in src.plan_files(spec, src.FoundDataset(name, "0.1.0", str(oxe_dir / name / "0.1.0"))):
        p = {"image_key": spec.image_key, "instruction_path": spec.instruction_path}
        parse = src.parse_spec(builder, p)
        for raw in src.import_tf()[0].data.TFRecordDataset(plan.path):
            ex = src.import_tf()[0].io.parse_single_example(raw, parse)
            ours.append((ex[spec.instruction_path].numpy(), ex[spec.image_path].numpy()))
    assert len(ours) == len(theirs)
    for (our_text, our_img), (their_text, their_img) in zip(ours, theirs, strict=True):
        assert list(our_text) == list(their_text)
        decoded = np.stack([src.decode_frame(b, 40, "pad", False) for b in our_img])
        assert decoded.shape[0] == their_img.shape[0]
        assert np.abs(decoded[:, 4:-4].astype(int).mean((1, 2)) - their_img.astype(int).mean((1, 2))).max() < 3


def test_list_shows_datasets_files_and_episodes(oxe_dir):
    res = run("--data-dir", str(oxe_dir), "--list", "--datasets", "bridge,taco_play")
    assert res.exit_code == 0, res.output
    assert ("bridge 0.1.0: 2 file(s), 5 episode(s) [test=2, train=3]; camera image, instruction "
            "steps/observation/natural_language_instruction (catalog), action terminate_episode+world_vector, "
            "state state - read") in res.output
    assert ("fractal20220817_data 0.1.0: 2 file(s), 6 episode(s) [train=6]; camera image, instruction "
            "steps/observation/natural_language_instruction (catalog)") in res.output
    assert next(x for x in res.output.splitlines() if "fractal" in x).endswith(" - language subset")
    assert ("bridge_dataset 1.0.0: 3 file(s), 5 episode(s) [train=3, val=2]; camera image_0, instruction "
            "steps/language_instruction (inferred), action action, state state - not in catalog") in res.output
    assert "would read 2 dataset(s), 3 file(s), 8 episode(s)" in res.output


def test_user_errors_are_one_line(oxe_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    bad_cat = yaml.safe_load((REPO / "manifests" / "openx.yaml").read_text())
    bad_cat["datasets"]["taco_play"]["image_key"] = "rgb_front"
    (tmp_path / "cat.yaml").write_text(yaml.safe_dump(bad_cat))
    out = str(tmp_path / "o")
    cases = [
        (["--data-dir", str(oxe_dir), "--datasets", "fractal,bridge", "--out", out],
         "dataset(s) not in the data dir: fractal (it holds: austin_buds"),
        (["--data-dir", str(tmp_path / "empty"), "--out", out], "holds no TFDS datasets"),
        (["--data-dir", str(tmp_path / "nope"), "--out", out], "is not a directory"),
        (["--data-dir", str(oxe_dir), "--datasets", "kuka", "--out", out], "not in the data dir: kuka"),
        (["--data-dir", str(oxe_dir), "--datasets", "taco_play", "--out", out, "--catalog", str(tmp_path / "cat.yaml")],
         "taco_play: camera feature steps/observation/rgb_front (manifests/openx.yaml) is not in its features"),
        (["--data-dir", str(oxe_dir), "--datasets", "bridge_dataset", "--out", out, "--camera", "image_9"],
         "bridge_dataset: camera feature steps/observation/image_9 (inferred or given) is not in its features"),
        (["--data-dir", str(oxe_dir), "--datasets", "bridge_dataset", "--out", out, "--camera", "state"],
         "bridge_dataset: steps/observation/state is not an RGB image feature (Tensor); cameras: image_0, "
         "image_1, image_2, image_3"),
        (["--data-dir", str(oxe_dir), "--datasets", "bridge_dataset", "--out", out,
          "--instruction-key", "language_embedding"],
         "bridge_dataset: --instruction-key steps/language_embedding is not a string (or char-code) feature"),
        (["--data-dir", str(oxe_dir), "--datasets", "bridge_dataset", "--out", out, "--instruction-key", "nope"],
         "bridge_dataset: --instruction-key nope is not a per-step feature; it has: steps/language_instruction"),
        (["--data-dir", str(oxe_dir), "--out", out, "--aspect", "stretch"], "unknown --aspect"),
    ]
    for args, message in cases:
        res = run(*args)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, (args, res.output)


def test_dataset_info_cannot_name_files_outside_its_builder(oxe_dir, tmp_path):
    """dataset_info.json is data: a filepathTemplate climbing out of the builder dir is refused, nothing read."""
    import json
    import shutil

    data = tmp_path / "data"
    shutil.copytree(oxe_dir / "bridge_dataset", data / "bridge_dataset")
    info_path = next((data / "bridge_dataset").glob("*/dataset_info.json"))
    info = json.loads(info_path.read_text())
    for split in info["splits"]:
        split["filepathTemplate"] = "../../../elsewhere/{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    info_path.write_text(json.dumps(info))
    res = run("--data-dir", str(data), "--datasets", "bridge_dataset", "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    assert res.output.startswith("error: bridge_dataset: dataset_info.json names file ") and \
        "outside its builder directory" in res.output and res.output.count("\n") == 1, res.output
    assert not (tmp_path / "o").exists()


def test_missing_extra_gives_install_hint(tmp_path):
    code = ("import sys; sys.modules['tensorflow'] = None; sys.modules['tensorflow_datasets'] = None\n"
            "from vlcdata.cli import main\n"
            f"sys.argv = ['vlcdata', 'ingest', 'openx', '--data-dir', '{tmp_path}', '--out', '{tmp_path}/o']\n"
            "main()")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.strip() == f"error: {src.EXTRA_HINT}", res.stderr


def _corrupt_copy(oxe_dir: Path, dest: Path) -> Path:
    """fractal copy: file 0 gets an undecodable image in episode 1; file 1 is cut inside its 2nd record."""
    import tensorflow as tf

    shutil.copytree(oxe_dir / "fractal20220817_data", dest / "fractal20220817_data")
    vdir = dest / "fractal20220817_data" / "0.1.0"
    f0, f1 = sorted(vdir.glob("*.tfrecord-*"))
    records = [r.numpy() for r in tf.data.TFRecordDataset(str(f0))]
    ex = tf.train.Example.FromString(records[1])
    ex.features.feature["steps/observation/image"].bytes_list.value[0] = b"\xff\xd8 not a jpeg"
    records[1] = ex.SerializeToString()
    with tf.io.TFRecordWriter(str(f0)) as w:
        for r in records:
            w.write(r)
    sizes = [len(r.numpy()) + 16 for r in tf.data.TFRecordDataset(str(f1))]  # 16 bytes framing per record
    with open(f1, "r+b") as fh:
        fh.truncate(sizes[0] + sizes[1] // 2)
    return dest


def test_bad_data_is_skipped_and_listed_then_max_bad_fails(oxe_dir, tmp_path):
    data = _corrupt_copy(oxe_dir, tmp_path / "data")
    out = tmp_path / "out"
    res = run("--data-dir", str(data), "--datasets", "fractal20220817_data", "--out", str(out), "--workers", "0",
              "--max-bad", "0.9", *COMMON)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "manifest.json").read_text())
    reasons = {r["item"].split("/", 1)[1]: r["reason"] for r in m["rejected"]}
    assert reasons["fractal20220817_data-train.tfrecord-00000-of-00002#1"].startswith("step 0: undecodable image")
    assert reasons["fractal20220817_data-train.tfrecord-00001-of-00002#1+"].startswith("corrupt record")
    # file 0: episodes 0, 2 good; file 1: episode 3 (first record) has no instruction
    assert m["by_dataset"]["fractal20220817_data"]["episodes"] == 2 and len(m["rejected"]) == 3
    res = run("--data-dir", str(data), "--datasets", "fractal20220817_data", "--out", str(tmp_path / "strict"),
              "--workers", "0", "--max-bad", "0.2", *COMMON)
    assert res.exit_code == 1 and "3 of 5 items were bad" in res.output, res.output
    assert not (tmp_path / "strict" / "manifest.json").exists()


def test_aspect_pad_bgr_and_val_fraction(oxe_dir, tmp_path):
    cat = yaml.safe_load((REPO / "manifests" / "openx.yaml").read_text())
    cat["datasets"]["taco_play"]["channel_order"] = "bgr"
    (tmp_path / "cat.yaml").write_text(yaml.safe_dump(cat))
    out = tmp_path / "pad"
    res = run("--data-dir", str(oxe_dir), "--datasets", "taco_play", "--out", str(out), "--workers", "0",
              "--aspect", "pad", "--catalog", str(tmp_path / "cat.yaml"), "--val-fraction", "0.5", *COMMON)
    assert res.exit_code == 0, res.output
    eps = stored(out)["taco_play"]
    f = fx.BY_NAME["taco_play"]
    for ep in eps:
        n = int(ep.meta["caption"].split("task ")[1].split(":")[0])
        img = ep.frames([0])[0].astype(int)
        assert img[:3].max() < 10 and img[-3:].max() < 10  # 30x40 padded to square: black bars top and bottom
        r, g, b = fx.primary_colour(f, n, 0)
        assert np.abs(img[RES // 2, RES // 2] - [b, g, r]).max() < 8  # stored BGR -> swapped
    splits = {ep.meta["key"]: ep.meta["split"] for ep in eps}
    assert splits == {k: hash_split(k, 0.5) for k in splits} and set(splits.values()) <= {"train", "val"}
    rule = json.loads((out / "manifest.json").read_text())["config"]["split_rule"]
    assert rule == "source, then hash: 0.5 of train moved to val by key hash"


def test_an_uncatalogued_builder_is_read_from_its_features(oxe_dir, tmp_path):
    """Octo's bridge_dataset as it comes (not in manifests/openx.yaml): alone in a data dir, `--list` shows it
    and the default `--datasets language` reads it: camera image_0 (not image_1..3), the instruction beside
    the language_embedding, its train/val split kept."""
    data = tmp_path / "octo"
    data.mkdir()
    (data / "bridge_dataset").symlink_to(oxe_dir / "bridge_dataset")
    f = fx.BY_NAME["bridge_dataset"]
    res = run("--data-dir", str(data), "--list")
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[1] == (
        "  bridge_dataset 1.0.0: 3 file(s), 5 episode(s) [train=3, val=2]; camera image_0, instruction "
        "steps/language_instruction (inferred), action action, state state - read")
    out = tmp_path / "out"
    res = run("--data-dir", str(data), "--out", str(out), "--workers", "0", *COMMON)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "manifest.json").read_text())
    assert m["sources"]["bridge_dataset"]["camera"] == "image_0"
    assert m["sources"]["bridge_dataset"]["instruction"] == "steps/language_instruction"
    assert m["sources"]["bridge_dataset"]["embodiment"] == "unknown"
    assert {s: c["episodes"] for s, c in m["by_split"].items()} == {"train": 3, "val": 2}
    assert sorted(p.name for p in out.glob("*.tar")) == ["train-000000.tar", "train-000001.tar", "val-000002.tar"]
    numbers = fx.episode_numbers(f)
    for ep in stored(out)["bridge_dataset"]:
        n = int(ep.meta["caption"].split("task ")[1].split(":")[0])
        assert ep.meta["split"] == ("val" if n in numbers["val"] else "train") and ep.meta["camera"] == "image_0"
        for img, step in zip(ep.frames(), ep.meta["frame_steps"], strict=True):
            assert np.abs(img.reshape(-1, 3).mean(0) - fx.primary_colour(f, n, step)).max() < 8
    # the card of a dataset with val split loads through Hugging Face datasets with that split
    card = (out / "README.md").read_text()
    assert "- split: val\n    path: val-*.tar" in card

    other = tmp_path / "other"
    res = run("--data-dir", str(data), "--datasets", "bridge_dataset", "--camera", "image_2",
              "--instruction-key", "steps/language_instruction", "--val-fraction", "0.5", "--out", str(other),
              "--workers", "0", *COMMON)
    assert res.exit_code == 0, res.output
    eps = stored(other)["bridge_dataset"]
    assert all(np.abs(ep.frames([0])[0].reshape(-1, 3).mean(0) - [255, 0, 0]).max() < 8 for ep in eps)
    splits = {ep.meta["key"]: (ep.meta["extra"]["rlds_split"], ep.meta["split"]) for ep in eps}
    assert all(split == hash_split(k, 0.5, rlds) for k, (rlds, split) in splits.items())
    assert all(split == "val" for rlds, split in splits.values() if rlds == "val")  # source val stays val
    m = json.loads((other / "manifest.json").read_text())
    assert m["config"]["keys"] == {"bridge_dataset": {"camera": "image_2", "instruction": "steps/language_instruction"}}
    assert "--camera image_2 --instruction-key steps/language_instruction" in m["command"]


def test_a_builder_without_instruction_says_why(oxe_dir, tmp_path):
    """A builder whose only language feature is an embedding: --list names the reason, ingest is one line."""
    import tensorflow_datasets as tfds

    data = tmp_path / "data"
    b = tfds.dataset_builders.store_as_tfds_dataset(
        name="emb_only", version="1.0.0", data_dir=str(data), disable_shuffling=True,
        features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict({"wrist_image": tfds.features.Image(shape=(8, 8, 3))}),
            "language_embedding": tfds.features.Tensor(shape=(4,), dtype=np.float32)})}),
        split_datasets={"train": [(0, {"steps": [{"observation": {"wrist_image": np.zeros((8, 8, 3), np.uint8)},
                                                  "language_embedding": np.zeros(4, np.float32)}]})]})
    assert Path(b.data_dir).is_dir()
    res = run("--data-dir", str(data), "--list", "--datasets", "emb_only")
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[1] == (
        "  emb_only 1.0.0: 1 file(s), 1 episode(s) [train=1] - cannot read: no instruction feature (a string "
        "feature under steps/ named *instruction* or *language*; --instruction-key names one)")
    assert res.output.splitlines()[2] == "would read 0 dataset(s), 0 file(s), 0 episode(s)"
    res = run("--data-dir", str(data), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "holds no language-annotated dataset (found: emb_only;" in res.output
    res = run("--data-dir", str(data), "--datasets", "emb_only", "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "emb_only: no instruction feature" in res.output, res.output


def test_killed_run_resumes_without_redoing_work(oxe_dir, ingested, tmp_path):
    """SIGKILL in the middle of unit 3; the rerun (process pool) only does the missing units, and the result
    is byte-identical to the uninterrupted run."""
    out = tmp_path / "openx"
    args = ["ingest", "openx", "--data-dir", str(oxe_dir), "--datasets", "language", "--out", str(out),
            *COMMON]
    code = ("import sys, openx_fixtures\nfrom vlcdata.sources import openx\n"
            "openx._ORIGINAL_READ = openx.OpenXSource.read_unit\n"
            "openx.OpenXSource.read_unit = openx_fixtures.killing_read_unit\n"
            f"from vlcdata.cli import app\napp({[*args, '--workers', '0']!r})")
    env = {**os.environ, "VLC_TEST_KILL_AT": "3", "PYTHONPATH": str(REPO / "tests")}
    killed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert killed.returncode == -9, killed.stderr
    done = sorted(p.name for p in (out / ".vlcdata" / "done").glob("*.json"))
    assert done == ["000000.json", "000001.json", "000002.json"] and not (out / "manifest.json").exists()
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.tar")}
    time.sleep(0.05)
    res = CliRunner().invoke(app, [*args, "--workers", "2"])
    assert res.exit_code == 0, res.output
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("*.tar")}
    kept = [n for n in before if int(n.split("-")[1].split(".")[0]) < 3]  # the shards of units 0..2
    assert len(kept) == 3 and all(after[n] == before[n] for n in kept)
    assert shard_hashes(out) == shard_hashes(ingested)
    assert not [p for p in out.rglob("*") if p.name.startswith(".tmp-")]


def test_ray_engine_on_local_ray(oxe_dir, ingested, tmp_path):
    ray = pytest.importorskip("ray", reason="needs the ray extra: pip install '.[ray]'")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        res = run("--data-dir", str(oxe_dir), "--datasets", "language", "--out", str(out), "--engine", "ray",
                  *COMMON)
        assert res.exit_code == 0, res.output
    finally:
        ray.shutdown()
    assert shard_hashes(out) == shard_hashes(ingested)
    assert json.loads((out / "manifest.json").read_text())["totals"]["episodes"] == 24


def test_help_has_examples():
    res = run("--help")
    assert res.exit_code == 0 and "Examples" in res.output and "--engine" in res.output


def test_lerobot_format_passes_through(oxe_dir, tmp_path):
    out = tmp_path / "lr"
    res = run("--data-dir", str(oxe_dir), "--datasets", "taco_play", "--out", str(out), "--workers", "0",
              "--format", "lerobot", *COMMON)
    assert res.exit_code == 0, res.output
    assert json.loads((out / "manifest.json").read_text())["storage"] == "lerobot"
    res = CliRunner().invoke(app, ["validate", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes

    eps, f = LeRobotEpisodes(out), fx.BY_NAME["taco_play"]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["action"]["shape"] == [6] and info["features"]["observation.state"]["shape"] == [15]
    for i in range(len(eps)):
        meta = eps.meta(i)
        n = int(meta["caption"].split("task ")[1].split(":")[0])
        got = eps.vectors(i, range(FRAMES))  # the action taken at each stored step, the state observed there
        assert got["action"].tolist() == [fx.action_row(f, n, t) for t in meta["frame_steps"]]
        assert got["state"].tolist() == [fx.state_row(f, n, t) for t in meta["frame_steps"]]


def test_missing_tfrecord_files_are_named_at_once(oxe_dir, tmp_path):
    """A builder whose dataset_info.json lists TFRecord files that are not there (a partial download):
    `--list` says it cannot be read and names them; ingest refuses before reading anything."""
    data = tmp_path / "data"
    shutil.copytree(oxe_dir / "bridge", data / "bridge")
    shards = sorted((data / "bridge").glob("*/*.tfrecord*"))
    assert len(shards) == 2
    for s in shards:
        s.unlink()
    builder_dir = shards[0].parent
    res = run("--data-dir", str(data), "--list", "--datasets", "bridge")
    assert res.exit_code == 0, res.output
    line = res.output.splitlines()[1]
    assert line.startswith("  bridge 0.1.0: 2 file(s), 5 episode(s) [test=2, train=3] - cannot read: 2 of 2 "
                           "TFRecord file(s) listed in dataset_info.json are missing ("), line
    assert line.endswith(f"); download them into {builder_dir}, or leave bridge out of --datasets"), line
    assert all(s.name in line for s in shards) and res.output.splitlines()[2].startswith("would read 0 dataset(s)")
    t0 = time.perf_counter()
    res = run("--data-dir", str(data), "--datasets", "bridge", "--out", str(tmp_path / "o"), "--workers", "0")
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert res.output.startswith("error: bridge: 2 of 2 TFRecord file(s) listed in dataset_info.json are missing (")
    assert all(s.name in res.output for s in shards) and time.perf_counter() - t0 < 10
    assert not (tmp_path / "o").exists()


def test_tfrecord_files_that_are_git_lfs_pointers_are_named(oxe_dir, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(oxe_dir / "bridge", data / "bridge")
    shards = sorted((data / "bridge").glob("*/*.tfrecord*"))
    for s in shards:
        s.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:" + "0" * 64 + "\nsize 4242\n")
    res = run("--data-dir", str(data), "--datasets", "bridge", "--out", str(tmp_path / "o"), "--workers", "0")
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert res.output.startswith("error: bridge: 2 of 2 TFRecord file(s) are Git LFS pointers, not the files (first: ")
    assert res.output.rstrip().endswith(f"run `git lfs pull` in {shards[0].parent}"), res.output


def test_the_recipe_mixture_takes_each_dataset_by_its_magic_soup_weight(ingested, tmp_path):
    """`python -m pipelines.openx_mixture` on a real ingest: one entry per stored dataset over the same shards,
    filtered to that dataset, weighted by Octo's weights x its episodes (manifests/openx_mixture.yaml)."""
    import itertools
    import sys
    from collections import Counter

    import yaml

    sys.path.insert(0, str(REPO))
    from pipelines.openx_mixture import main as mixture_main
    from vlcmodel.data.batching import BatchSettings
    from vlcmodel.data.mixture import MixtureStream, parse_mixture
    from vlcmodel.data.streams import StreamSettings

    out = tmp_path / "mixture.yaml"
    assert mixture_main(["--data", str(ingested), "--out", str(out)]) == 0
    doc = yaml.safe_load(out.read_text())
    manifest = json.loads((ingested / "manifest.json").read_text())
    soup = yaml.safe_load((REPO / "manifests" / "openx_mixture.yaml").read_text())
    raw = {n: soup["weights"].get(n, soup["default_weight"]) * c["episodes"] for n, c in manifest["by_dataset"].items()}
    want = {n: w / sum(raw.values()) for n, w in raw.items()}
    assert {e["name"]: e["weight"] for e in doc["datasets"]} == pytest.approx(want, rel=1e-9)
    assert all(e["datasets"] == [e["name"]] and e["shards"] == str(ingested / "train-*.tar") for e in doc["datasets"])
    mix = MixtureStream(parse_mixture(str(out)), StreamSettings(image_size=32, seed=0), 4, shuffle_buffer=4,
                        batching=BatchSettings())
    taken = Counter()
    for i, items in itertools.islice(mix.planned(), 400):  # nothing decoded: which episodes, by which entry
        name = mix.entries[i].name
        assert {meta["dataset"] for meta, *_ in items} == {name}  # the dataset filter
        taken[name] += 1
    for name, w in want.items():  # smooth round-robin: within one batch of the weight at every prefix
        assert abs(taken[name] - 400 * w) <= 1, taken
