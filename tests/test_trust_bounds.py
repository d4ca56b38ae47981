"""Issue 12, hostile input: bounded pickles, tars, JPEGs, JSON, time per item; strict validate; one-line errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import hostile
import numpy as np
import pytest
from conftest import ListedUnits, synthetic_episode
from typer.testing import CliRunner
from vlmbench_fixture import EpisodeSpec, VariationSpec, build_layout

from vlcdata.cli import app
from vlcdata.core import limits, safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import sha256_file
from vlcdata.dataset.manifest import read_manifest
from vlcdata.dataset.validate import validate_dataset
from vlcdata.formats.webdataset.reader import decode_jpeg, iter_stored, iter_tar_samples
from vlcdata.formats.webdataset.writer import encode_jpeg
from vlcdata.pipeline.job import DatasetJob, write_dataset
from vlcdata.pipeline.units import WorkUnit
from vlcdata.sources.vlmbench.safe_pickle import UnsafePickleError, loads_restricted

REPO = Path(__file__).resolve().parents[1]
# this process's peak RSS in MB; VmHWM, not ru_maxrss, which keeps the high-water mark of the forking parent
PEAK_MB = "int(next(line for line in open('/proc/self/status') if line.startswith('VmHWM')).split()[1]) // 1024"


class Units(ListedUnits):
    def read_unit(self, unit: WorkUnit, writer) -> None:
        for i in unit.payload["ids"]:
            writer.add(synthetic_episode(i, split=unit.payload.get("split", "train")))


def small_dataset(out: Path, n_units: int = 2) -> dict:
    units = [WorkUnit(u, f"u{u}", {"ids": [2 * u, 2 * u + 1]}) for u in range(n_units)]
    return write_dataset(DatasetJob(out_dir=out, source=Units(units), units=units, fingerprint={"t": 1},
                                    command="test", frame_info={"stored_frames": 8, "height": 32, "width": 32},
                                    workers=0, quiet=True))


def relist(out: Path, manifest: dict) -> None:
    """After editing a shard on purpose: make the manifest's checksums match, so only the edit is reported."""
    for f in manifest["shards"]:
        f["sha256"], f["bytes"] = sha256_file(out / f["file"]), (out / f["file"]).stat().st_size
    (out / "manifest.json").write_text(json.dumps(manifest))


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


def one_error_line(res, code: int) -> str:
    assert res.exit_code == code, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output, res.output
    return lines[0]


# ---- the restricted unpickler ---------------------------------------------------------------------------------

@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_numpy_data_rebuilt_from_dtype_descriptions_reads_as_numpy_itself_reads_it(protocol):
    """Dtypes are rebuilt from their pickled description, never by numpy's trusting dtype.__setstate__; every
    numeric kind a demo can hold still reads back exactly as a plain unpickler reads it."""
    import pickle

    values = [np.arange(12, dtype="f4").reshape(3, 4), np.arange(6, dtype=">i2").reshape(2, 3).T,
              np.zeros(3, dtype=[("a", "<f4"), ("b", "<i4")]), np.ones(2, dtype=("f4", (2,))),
              np.asfortranarray(np.arange(6.0).reshape(2, 3)), np.array([b"ab"], "S5"), np.array([True, False]),
              np.float32(3.5), np.int64(-7)]
    for value in values:
        data = pickle.dumps(value, protocol=protocol)
        ours, plain = loads_restricted(data), pickle.loads(data)
        assert ours.dtype == plain.dtype and np.array_equal(np.asarray(ours), np.asarray(plain)), value
        assert np.ascontiguousarray(ours).tobytes() == np.ascontiguousarray(plain).tobytes()


@pytest.mark.parametrize("kind,reason", [("offset", "refused dtype"), ("object", "refused an object array")])
def test_a_forged_dtype_state_is_refused_before_numpy_sees_it(kind, reason):
    with pytest.raises(UnsafePickleError, match=reason):
        loads_restricted(hostile.forged_dtype_demo(kind=kind))


def test_objects_are_counted_while_loading_not_after():
    t0 = time.perf_counter()
    with pytest.raises(UnsafePickleError, match="while loading"):
        loads_restricted(hostile.many_references(3_000_000))
    assert time.perf_counter() - t0 < 10.0  # stops at the first million pushes (~1 s here on a shared core)


@pytest.mark.parametrize("bomb,reason", [
    (hostile.bytearray_bomb, "refused bytearray(int)"),
    (hostile.laughs_demo, "more than 1000000 objects (limit pickle_nodes"),
    (hostile.deep_list, "nested deeper than 100 levels (limit pickle_depth)"),
    (hostile.build_defaults, "refused setting attributes on numpy _frombuffer"),
    (hostile.object_array, "refused an object array"),
    (hostile.huge_array, "refused an array of 100000000000000 bytes (over the limit pickle_array_bytes"),
])
def test_pickle_bombs_are_refused_quickly_and_change_nothing(bomb, reason):
    import numpy._core.numeric as numeric

    before = numeric._frombuffer.__defaults__
    data = bomb()  # building the bomb is not the reader's time
    t0 = time.perf_counter()
    with pytest.raises(UnsafePickleError, match=re.escape(reason)):
        loads_restricted(data)
    # quickly: 0.06 s at most on a quiet 2-core machine; an unbounded read of these runs for minutes or GBs. The
    # bound leaves room for a loaded one (5.7 s seen once at load average 20 with the bomb built inside the timing)
    assert time.perf_counter() - t0 < 10.0
    assert numeric._frombuffer.__defaults__ == before


def test_stand_in_classes_cannot_be_rewritten_by_a_pickle():
    # BUILD with slot state on the Demo class itself: setattr(Demo, "observations", ...)
    data = b"\x80\x02camsolver.demo\nDemo\nN}X\x0c\x00\x00\x00observationsK\x01s\x86b."
    with pytest.raises(DataError):
        loads_restricted(data)
    from vlcdata.sources.vlmbench.safe_pickle import Demo
    assert isinstance(Demo.__dict__["observations"], property)


def _layout_with(root: Path, bad: bytes) -> Path:
    """One variation: two good successes around an episode whose low_dim_obs.pkl is `bad`."""
    build_layout(root, [VariationSpec("train", "pick_cube_color", 0,
                                      successes=[EpisodeSpec(1), EpisodeSpec(2), EpisodeSpec(3)])])
    (root / "train/pick_cube_color/variation0/episodes/episode1/low_dim_obs.pkl").write_bytes(bad)
    return root


@pytest.mark.parametrize("bomb", ["bytearray_bomb", "laughs_demo", "deep_list", "build_defaults", "object_array"])
def test_a_pickle_bomb_costs_one_episode_not_the_unit(tmp_path, bomb):
    root = _layout_with(tmp_path / "root", getattr(hostile, bomb)())
    res = cli("ingest", "vlmbench", "--root", str(root), "--out", str(tmp_path / "out"), "--frames", "4",
              "--resolution", "16", "--workers", "0", "--max-bad", "0.5", "--quiet")
    assert res.exit_code == 0, res.output
    m = read_manifest(tmp_path / "out")
    assert m["totals"]["episodes"] == 2 and [r["item"] for r in m["rejected"]] == [
        "train/pick_cube_color/variation0/episodes/episode1"]


def test_the_30_byte_bytearray_pickle_does_not_take_a_gigabyte(tmp_path):
    root = _layout_with(tmp_path / "root", hostile.bytearray_bomb())
    code = ("import sys\nfrom vlcdata.cli import app\n"
            "try:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            f"print({PEAK_MB}, code)")
    res = subprocess.run([sys.executable, "-c", code, "ingest", "vlmbench", "--root", str(root), "--out",
                          str(tmp_path / "out"), "--frames", "4", "--resolution", "16", "--workers", "0",
                          "--max-bad", "0.5", "--quiet"], capture_output=True, text=True, timeout=300, cwd=REPO)
    peak_mb, code = res.stdout.split()[-2:]
    assert code in ("0", "None"), res.stderr
    assert int(peak_mb) < 600, f"peak RSS {peak_mb} MB: the bomb was allocated"  # +1000 MB if it were


# ---- tars, JPEGs, frames --------------------------------------------------------------------------------------

def test_a_sparse_1gib_member_is_refused_from_its_header(tmp_path):
    tar = hostile.sparse_member_tar(tmp_path / "train-000000.tar", "k_0.f000.jpg")
    assert tar.stat().st_size < 20_000
    with pytest.raises(DataError, match=r"member k_0.f000.jpg is a sparse member of 1073741824 bytes"):
        list(iter_tar_samples(tar))
    with pytest.raises(DataError, match="over the limit tar_member_bytes"), open(tar, "rb") as fh:
        list(iter_tar_samples(fh, name="stream"))  # the trainer's streaming path too


def test_validate_a_sparse_member_shard_without_taking_memory(tmp_path):
    out = tmp_path / "ds"
    m = small_dataset(out)
    hostile.sparse_member_tar(out / m["shards"][0]["file"], "synthetic_toy_train_0.f000.jpg")
    relist(out, m)
    code = ("import sys\nfrom vlcdata.cli import app\n"
            f"try:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n    print({PEAK_MB}, e.code)")
    res = subprocess.run([sys.executable, "-c", code, "validate", str(out), "--quiet"], capture_output=True,
                         text=True, timeout=300, cwd=REPO)
    peak_mb, exit_code = res.stdout.split()[-2:]
    assert exit_code == "1" and int(peak_mb) < 400, (peak_mb, res.stderr)
    assert "member synthetic_toy_train_0.f000.jpg is not a regular file" in res.stderr


def test_a_jpeg_bomb_is_refused_before_decoding_and_named(tmp_path):
    bomb = hostile.jpeg_bomb()
    assert len(bomb) < 1_400_000
    with pytest.raises(DataError, match=r"JPEG of 9000x9000 pixels, over the limit image_pixels=16777216"):
        decode_jpeg(bomb)
    out = tmp_path / "ds"
    m = small_dataset(out)
    shard = out / m["shards"][0]["file"]
    key = next(iter_stored(shard)).key
    hostile.rewrite_tar(shard, {f"{key}.f003.jpg": bomb})
    relist(out, m)
    problems = validate_dataset(out, quiet=True)
    assert problems == [f"{shard.name}: episode {key} frame 3: JPEG of 9000x9000 pixels, over the limit "
                        "image_pixels=16777216"]
    with limits.use(limits.Limits(image_pixels=9000 * 9000)):
        assert decode_jpeg(bomb).shape == (9000, 9000, 3)  # raised, it decodes


def test_a_lerobot_embedded_image_bomb_is_refused_before_decoding():
    """LeRobot `image` features embed their bytes in parquet: the same pixel bound holds before decoding."""
    from vlcdata.formats.lerobot.reader import _decode_image

    bomb = hostile.jpeg_bomb()
    with pytest.raises(DataError, match=r"embedded image of 9000x9000 pixels, over the limit image_pixels=16777216"):
        _decode_image({"bytes": bomb, "path": None})
    small = encode_jpeg(np.full((4, 6, 3), 200, np.uint8))
    assert _decode_image({"bytes": small, "path": None}).shape == (4, 6, 3)


def test_corrupted_jpeg_and_mixed_frame_sizes_name_shard_and_episode(tmp_path):
    out = tmp_path / "ds"
    m = small_dataset(out)
    shard = out / m["shards"][0]["file"]
    key = next(iter_stored(shard)).key
    hostile.rewrite_tar(shard, {f"{key}.f002.jpg": b"\xff\xd8\xff\xe0 not really a jpeg",
                                f"{key}.f004.jpg": encode_jpeg(np.full((16, 16, 3), 90, np.uint8))})
    relist(out, m)
    problems = validate_dataset(out, quiet=True)
    assert len(problems) == 1 and problems[0].startswith(f"{shard.name}: episode {key} frame 2: undecodable JPEG")
    hostile.rewrite_tar(shard, {f"{key}.f002.jpg": encode_jpeg(np.full((32, 32, 3), 90, np.uint8))})
    relist(out, m)
    assert validate_dataset(out, quiet=True) == [
        f"{shard.name}: episode {key} frame 4 is 16x16, frame 0 is 32x32: frames of one episode must share one size"]
    res = cli("card", str(out))  # the card decodes frames of the first episode: one line, not a traceback
    assert one_error_line(res, 1) == (f"error: {shard.name}: episode {key} frame 4 is 16x16, frame 0 is 32x32: "
                                      "frames of one episode must share one size")


# ---- strict validate ------------------------------------------------------------------------------------------

def test_validate_flags_a_stray_shard_the_manifest_does_not_list(tmp_path):
    out = tmp_path / "ds"
    m = small_dataset(out)
    (out / "train-000099.tar").write_bytes((out / m["shards"][0]["file"]).read_bytes())
    assert validate_dataset(out, quiet=True) == [
        "train-000099.tar: a stray shard the manifest does not list (readers that glob the directory would take it)"]


@pytest.mark.parametrize("meta,problem", [
    ([1, 2], "sample {key}.json is a JSON list, not episode metadata"),
    ({"key": "{key}"}, "episode {key}: missing 14 fields (source, dataset, split, caption, success, ...)"),
    ("caption", "episode {key}: missing field caption"),
    ("fields", "episode {key}: field num_steps is str, expected int"),
    ("unknown", "episode {key}: unknown field colour"),
    ("action", "episode {key}: field action is list, expected list[list[float]] | None"),
    ("state", "episode {key}: field state is list, expected list[list[float]] | None"),
    ("frames", "episode {key}: 8 frame members, its metadata says 9"),
    ("size", "episode {key}: metadata says 16x16, manifest says 32x32"),
])
def test_validate_checks_each_episode_against_the_episode_schema(tmp_path, meta, problem):
    out = tmp_path / "ds"
    m = small_dataset(out)
    shard = out / m["shards"][0]["file"]
    ep = next(iter_stored(shard))
    good = dict(ep.meta)
    edit = {"fields": {**good, "num_steps": "16"}, "caption": {k: v for k, v in good.items() if k != "caption"},
            "unknown": {**good, "colour": "red"},
            "action": {**good, "action": [[0.5, 1], [0.25, True]]},  # a bool is not a number
            "state": {**good, "state": [[0.5, "1.0"]]},
            "frames": {**good, "num_frames": 9, "frame_steps": good["frame_steps"] + [99]},
            "size": {**good, "height": 16, "width": 16}}.get(meta, meta) if isinstance(meta, str) else meta
    hostile.rewrite_tar(shard, {f"{ep.key}.json": json.dumps(edit).replace("{key}", ep.key).encode()})
    relist(out, m)
    problems = validate_dataset(out, quiet=True)
    assert problems == [f"{shard.name}: {problem.format(key=ep.key)}"]
    res = cli("validate", str(out), "--quiet")
    assert res.exit_code == 1 and res.output.strip() == f"invalid: {shard.name}: {problem.format(key=ep.key)}"


def test_validate_flags_frame_sizes_that_differ_from_the_manifest(tmp_path):
    out = tmp_path / "ds"
    m = small_dataset(out)
    m["frames"] = {**m["frames"], "height": 48, "width": 48}
    (out / "manifest.json").write_text(json.dumps(m))
    problems = validate_dataset(out, quiet=True)
    assert len(problems) == 4 and all("metadata says 32x32, manifest says 48x48" in p for p in problems)


def test_validate_flags_odd_members(tmp_path):
    out = tmp_path / "ds"
    m = small_dataset(out)
    shard = out / m["shards"][0]["file"]
    hostile.add_tar_member(shard, "../../etc/evil.json", b"{}")
    relist(out, m)
    assert validate_dataset(out, quiet=True) == [
        f"{shard.name}: member ../../etc/evil.json is not named KEY.json or KEY.fNNN.jpg"]
    with limits.use(limits.Limits(tar_member_bytes=100)):
        problems = validate_dataset(out, quiet=True)
    assert any("over the limit tar_member_bytes=100" in p for p in problems)


# ---- JSON and manifests ---------------------------------------------------------------------------------------

def test_bounded_json():
    assert safejson.loads('{"a": [1, 2.5, null]}', "x") == {"a": [1, 2.5, None]}
    with pytest.raises(DataError, match=r"^doc: JSON nested deeper than 64 levels \(limit json_depth\)$"):
        safejson.loads(hostile.deep_json(), "doc")
    with pytest.raises(DataError, match="JSON nested deeper than 64 levels"):
        safejson.loads(hostile.deep_json(65), "doc")
    assert safejson.loads(hostile.deep_json(64), "doc") is not None
    with pytest.raises(DataError, match="a JSON number of 5000 characters, over the limit json_number_digits=100"):
        safejson.loads(hostile.long_number_json(), "doc")
    with pytest.raises(DataError, match="invalid JSON"):
        safejson.loads(b"\xff\xfe{", "doc")
    # brackets and quotes inside strings, escapes, another encoding: the nesting is the parsed object's
    tricky = {"a[": ["]]]\\", {"b": ["\"[[[", [["\n{"]]]}], "u": "\u005b\\"}
    assert safejson.text_depth(json.dumps(tricky).encode()) == 6
    assert safejson.loads(json.dumps(tricky).encode("utf-16"), "doc") == tricky
    with pytest.raises(DataError, match="JSON nested deeper than 64 levels"):
        safejson.loads(json.dumps({"s": "[" * 100, "deep": json.loads(hostile.deep_json(65))}).encode("utf-16"),
                       "doc")
    assert safejson.loads(json.dumps({"s": "[" * 100}), "doc") == {"s": "[" * 100}  # strings are not nesting


@pytest.mark.parametrize("text,message", [
    ("[1, 2]", "is a JSON list, not an object"),
    ("storage", "has no storage (webdataset or lerobot)"),
    ("sha256", "shards[0] (train-000000.tar) has no sha256 checksum"),
    ("version", "format_version is '1', expected an integer"),
    ("path", "shards[0]: '../../outside.tar' is not a plain relative path"),
    ("totals", "totals must hold the counts episodes, successes, failures, frames"),
    (hostile.deep_json(), "JSON nested deeper than 64 levels (limit json_depth)"),
    (hostile.long_number_json(), "a JSON number of 5000 characters, over the limit json_number_digits=100"),
    ('{"format": ', "invalid JSON (Expecting value at line 1 column 12)"),
])
def test_hand_edited_manifests_are_one_line_errors(tmp_path, text, message):
    out = tmp_path / "ds"
    m = small_dataset(out)
    edits = {"storage": {k: v for k, v in m.items() if k != "storage"},
             "sha256": {**m, "shards": [{k: v for k, v in m["shards"][0].items() if k != "sha256"}]},
             "version": {**m, "format_version": "1"},
             "path": {**m, "shards": [{**m["shards"][0], "file": "../../outside.tar"}]},
             "totals": {**m, "totals": {"episodes": "4"}}}
    (out / "manifest.json").write_text(json.dumps(edits[text]) if text in edits else text)
    for command in ("validate", "stats", "card"):
        line = one_error_line(cli(command, str(out)), 2)
        assert message in line, line


def test_bounds_can_be_raised_from_the_command_line(tmp_path):
    assert limits.parse_limits(["tar_member_bytes=1G", "item-seconds=30", "image_pixels=2e8"]) == limits.Limits(
        tar_member_bytes=1 << 30, item_seconds=30.0, image_pixels=200_000_000)
    for bad, msg in (("nope=3", "NAME one of pickle_bytes"), ("json_depth=deep", "'deep' is not a number"),
                     ("json_depth", "expected NAME=VALUE")):
        with pytest.raises(UserError, match=msg):
            limits.parse_limits([bad])
    out = tmp_path / "ds"
    small_dataset(out)
    assert cli("validate", str(out), "--quiet", "--bound", "tar_member_bytes=100").exit_code == 1
    assert cli("validate", str(out), "--quiet").exit_code == 0
    line = one_error_line(cli("validate", str(out), "--bound", "colour=3"), 2)
    assert line.startswith("error: --bound 'colour=3': expected NAME=VALUE")


# ---- one item's time ------------------------------------------------------------------------------------------

class Slow(ListedUnits):
    """Episode 1 spins (pure Python) for `spin` seconds; `catch` sources reject a DataError per item."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        for i in unit.payload["ids"]:
            try:
                if i == 1:
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < unit.payload["spin"]:
                        pass
                ep = synthetic_episode(i)
            except DataError as exc:
                if not unit.payload["catch"]:
                    raise
                writer.reject(f"episode {i}", str(exc))
                continue
            writer.add(ep)


@pytest.mark.parametrize("catch", [True, False])
def test_an_item_past_item_seconds_is_rejected_not_a_hang(tmp_path, catch):
    units = [WorkUnit(0, "u0", {"ids": [0, 1, 2], "spin": 30, "catch": catch}),
             WorkUnit(1, "u1", {"ids": [3], "spin": 30, "catch": catch})]
    job = DatasetJob(out_dir=tmp_path / "ds", source=Slow(units), units=units, fingerprint={"t": 1},
                     command="test", workers=0, quiet=True, limits=limits.Limits(item_seconds=0.5))
    t0 = time.monotonic()
    m = write_dataset(job)
    # not a hang: uncut, the two spinning items alone take 60 s; the bound leaves a loaded machine (load 20 on 2
    # cores seen while the suite ran) room for the job's own start-up and writes
    assert time.monotonic() - t0 < 40
    keys = [e["key"] for r in sorted((tmp_path / "ds" / ".vlcdata" / "done").glob("*.json"))
            for e in json.loads(r.read_text())["episodes"]]
    reason = "took longer than 0.5 s (limit item_seconds)"
    if catch:  # the source rejects the slow item and goes on
        assert [r["item"] for r in m["rejected"]] == ["episode 1"] and m["rejected"][0]["reason"] == reason
        assert keys == [synthetic_episode(i).key for i in (0, 2, 3)]
    else:  # the source cannot go on: the rest of its unit is rejected, the unit is done, the run goes on
        assert m["rejected"] == [{"unit": "u0", "item": "u0 (rest of the unit)", "reason": reason}]
        assert keys == [synthetic_episode(i).key for i in (0, 3)]


def test_the_item_timer_gives_an_outer_alarm_back(tmp_path):
    import signal

    fired = []
    old = signal.signal(signal.SIGALRM, lambda *a: fired.append(1))
    signal.setitimer(signal.ITIMER_REAL, 3.0)
    try:
        small_dataset(tmp_path / "ds")
        remaining = signal.getitimer(signal.ITIMER_REAL)[0]
        assert 0 < remaining <= 3.0 and not fired
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
