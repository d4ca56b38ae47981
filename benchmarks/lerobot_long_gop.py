"""Where an H.264 LeRobot v3.0 set's ingest time goes, against AV1 (issue 25, item 8).

Two v3.0 sets of 12 episodes x 150 frames at 240x320, 30 fps, all episodes in one MP4: H.264 as ffmpeg
writes it (libx264 defaults: keyframe every 250 frames plus scene cuts, B-frames) and AV1 as LeRobot
writes it (g=2). Ingest inline at 48 frames, 224x224, counting the frames PyAV decodes.

Measured (2 shared CPU cores, load from other jobs), before / after the seek fix in `video.VideoFile`:
  h264: 13.39 s, 4188 frames decoded for 576 stored  ->  10.68 s, 1801 decoded (each frame of the file once)
  av1:  14.93 s,  877 frames decoded for 576 stored  ->  15.23 s,  877 decoded (unchanged: g=2)
With a keyframe every 250 frames, the reader sought back to the keyframe it had already passed for every
stored frame more than 2 frames ahead. cProfile of the fixed H.264 run: resize 2.7 s, YUV->RGB 2.0 s,
decoding 0.8 s. An H.264 file with long GOPs still costs every frame of the episode decoded (1800 here),
against ~1.5 per stored frame for AV1 g=2: that part is the codec layout, not the reader.

    python benchmarks/lerobot_long_gop.py /tmp/gop-bench
"""

from __future__ import annotations

import shutil
import sys
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import lerobot_fixtures as lf  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

import vlcdata.formats.lerobot.video as video  # noqa: E402
from vlcdata.cli import app  # noqa: E402

EPISODES, LENGTH, H, W, FPS = 12, 150, 240, 320, 30
CODECS = {"h264": ("libx264", {"preset": "fast", "crf": "23", "threads": "1"}),  # ffmpeg defaults: g=250, bf=3
          "av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "10"})}


def _encode(path: Path, episodes: list[np.ndarray], codec: str, options: dict[str, str]) -> None:
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.codec_context.time_base = Fraction(1, FPS)
        stream.options = options
        pts = 0
        for frames in episodes:
            for f in frames:
                frame = av.VideoFrame.from_ndarray(f, format="rgb24")
                frame.pts, pts = pts, pts + 1
                out.mux(stream.encode(frame))
        out.mux(stream.encode())


def make(root: Path, name: str) -> Path:
    """The fixture's v3.0 metadata and data, its video replaced by one in this codec."""
    lf.H, lf.W = H, W
    lf.build_v3(root, [{"length": LENGTH, "task": "pick the box"}] * EPISODES, fps=FPS, codec="libx264", gop=2)
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(EPISODES):
        base = rng.integers(0, 255, (H, W, 3)).astype(np.int16)
        episodes.append(np.stack([np.clip(base + 2 * t, 0, 255) for t in range(LENGTH)]).astype(np.uint8))
    _encode(root / "videos/observation.images.top/chunk-000/file-000.mp4", episodes, *CODECS[name])
    return root


def main() -> None:
    base = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/gop-bench")
    decoded = {"n": 0}
    plain_next = video.VideoFile._next

    def counting(self):
        frame = plain_next(self)
        decoded["n"] += frame is not None
        return frame

    video.VideoFile._next = counting
    for name in CODECS:
        root = base / name
        if not (root / "meta/info.json").is_file():
            shutil.rmtree(root, ignore_errors=True)
            make(root, name)
        out = base / f"out-{name}"
        shutil.rmtree(out, ignore_errors=True)
        decoded["n"] = 0
        t0 = time.perf_counter()
        res = CliRunner().invoke(app, ["ingest", "lerobot", "--root", str(root), "--out", str(out), "--workers", "0",
                                       "--frames", "48", "--resolution", "224", "--quiet"])
        dt = time.perf_counter() - t0
        assert res.exit_code == 0, res.output
        print(f"{name}: {dt:.2f} s, {EPISODES / dt:.2f} episodes/s, decoded {decoded['n']} frames for "
              f"{EPISODES * 48} stored")


if __name__ == "__main__":
    main()
