"""Trainer and scorer input bounds (issue 12): damaged critic files, hostile config sizes, a missing literal
shard, a second trainer on the same --out, and `score --video` reading only the frames it samples."""

from __future__ import annotations

import json
import resource
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vlcdata.core import sampling
from vlcmodel.cli import app
from vlcmodel.model.checkpoint import build_critic, save_critic
from vlcmodel.reward.score import read_video_frames
from vlcmodel.train.rundir import RUN_MARKER, RunLock, checkpoint_dirs


@pytest.fixture(scope="module")
def critic_dir(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("critic") / "best"
    save_critic(build_critic("tiny", image_size=32), path)
    return path


def _score(critic: Path, tmp_path: Path) -> object:
    return CliRunner().invoke(app, ["score", "--critic", str(critic), "--video", str(tmp_path / "none.mp4"),
                                    "--caption", "x"])


def test_a_truncated_weights_file_is_one_error_line(critic_dir, tmp_path):
    copy = tmp_path / "c"
    shutil.copytree(critic_dir, copy)
    weights = copy / "model.safetensors"
    for size in (weights.stat().st_size // 2, 5):  # torn after the header, and inside it
        weights.write_bytes((critic_dir / "model.safetensors").read_bytes()[:size])
        res = _score(copy, tmp_path)
        assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
        assert res.output.startswith(f"error: {weights}: damaged or not a safetensors file"), res.output


@pytest.mark.parametrize("change, message", [
    ({"embed_dim": 1 << 40}, "over the bound 2147483648"),
    ({"temporal_layers": 10**6}, "temporal_layers = 1000000 is over the bound 1024"),
    ({"vision_config": {"hidden_size": 4096}}, "shape"),  # plausible, but not what the weights hold
    ({"max_frames": 500}, "position_embedding of shape [501, "),
    ({"embed_dim": -64}, "critic config: embed_dim -64 is not an integer in "),  # issue 24: were tracebacks
    ({"vision_config": {"hidden_size": 2**31 - 1}}, "vision_config.hidden_size 2147483647 is not a size"),
])
def test_config_sizes_are_checked_before_memory_is_spent(critic_dir, tmp_path, change, message):
    copy = tmp_path / "c"
    shutil.copytree(critic_dir, copy)
    doc = json.loads((copy / "config.json").read_text())
    for k, v in change.items():
        doc["critic"][k] = {**doc["critic"][k], **v} if isinstance(v, dict) else v
    (copy / "config.json").write_text(json.dumps(doc))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = _score(copy, tmp_path)
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert message in res.output, res.output
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # kB: nothing big was allocated


def test_a_literal_shard_path_that_does_not_exist_is_one_line(tmp_path):
    missing = tmp_path / "train-000000.tar"
    res = CliRunner().invoke(app, ["train", "--out", str(tmp_path / "run"), "--shards", str(missing), "-q"])
    assert res.exit_code == 2 and res.output == f"error: --shards: {missing} is not a file\n", res.output
    assert checkpoint_dirs(tmp_path / "run") == []


def test_a_second_trainer_on_the_same_out_is_refused(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / RUN_MARKER).write_text('{"tool": "vlcmodel"}')  # a trainer holding the lock wrote its marker first
    held = RunLock(out)
    try:
        res = CliRunner().invoke(app, ["train", "--out", str(out), "--shards", str(tmp_path / "x.tar"), "-q"])
        assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
        assert "is being written by another trainer" in res.output
    finally:
        held.release()
    RunLock(out).release()  # free again once the holder is gone


def _write_video(path: Path, n: int) -> np.ndarray:
    import av

    frames = np.zeros((n, 32, 32, 3), dtype=np.uint8)
    for i in range(n):
        frames[i, :, :, :] = (4 * i) % 256
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 32, 32, "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    with av.open(str(path)) as container:  # what the file holds (lossy): every frame, decoded at once
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def test_score_video_keeps_only_the_sampled_frames(tmp_path, monkeypatch):
    import vlcmodel.reward.score as score

    frames = _write_video(tmp_path / "v.mp4", 50)
    converted = []
    real = score._decoded

    class Counted:
        def __init__(self, frame) -> None:
            self.frame = frame

        def to_ndarray(self, **kw):
            converted.append(1)
            return self.frame.to_ndarray(**kw)

    monkeypatch.setattr(score, "_decoded", lambda path: (Counted(f) for f in real(path)))
    idx, kept = read_video_frames(tmp_path / "v.mp4", 12)
    want, mask = sampling.eval_indices(50, 12)
    assert idx.tolist() == want[mask].tolist()
    np.testing.assert_array_equal(kept, frames[idx])
    assert len(converted) == 12  # 50 frames decoded as a stream, only the 12 sampled ones kept


def test_every_vlcmodel_command_with_quiet_takes_q():
    import typer.main

    def commands(group, prefix: str = ""):
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):  # a group (typer ships its own click)
                yield from commands(cmd, f"{prefix}{name} ")
            else:
                yield f"{prefix}{name}", cmd

    quiet = {name: next((p.opts for p in cmd.params if "--quiet" in p.opts), None)
             for name, cmd in commands(typer.main.get_command(app))}
    with_quiet = {name: opts for name, opts in quiet.items() if opts}
    assert {"train", "eval sac", "eval rank", "eval offline"} <= set(with_quiet), quiet
    assert all("-q" in opts for opts in with_quiet.values()), with_quiet


def test_a_failed_checkpoint_write_is_one_line_and_says_resume(tmp_path):
    """safetensors reports a failed write (ENOSPC included) as its own SafetensorError, not an OSError."""
    import torch
    from safetensors.torch import save_file

    from vlcdata.core.errors import DataError
    from vlcmodel.train.rundir import writing

    with pytest.raises(DataError, match=r"^cannot write .*model.safetensors \(Error while serializing.*--resume$"):
        with writing(tmp_path / "gone" / "model.safetensors"):
            save_file({"w": torch.zeros(2)}, str(tmp_path / "gone" / "model.safetensors"))
