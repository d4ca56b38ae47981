"""MP4 video files for LeRobot datasets: encode a stream of frames, decode only the frames asked for.

Encoding: AV1 (SVT-AV1; h264/hevc selectable), yuv420p, constant frame rate, pts = frame number from 0,
a keyframe every `GOP` frames, so LeRobot's frame lookup (query time -> round(t * fps) -> decoded pts
within 1e-4 s) holds exactly and a random frame costs at most GOP-1 extra decoded frames. See `CODEC`
for the measured trade-off. Decoding: PyAV, seeking to the keyframe before a target unless the target
is only a frame or two ahead of the current decode position.
"""

from __future__ import annotations

import bisect
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from vlcdata.core import lfs
from vlcdata.core.errors import DataError
from vlcdata.core.fsutil import commit_file, tmp_path_for

# AV1 (SVT-AV1 encoder, dav1d decoder) with a keyframe every 2 frames, CRF 30: LeRobot's own default
# encoding. Measured with benchmarks/loader_formats.py --codecs (2 CPU cores shared with other jobs, load
# 5-9; 80 Meta-World episodes of 48 stored 224x224 frames, 240 samples of 12 random frames, one decode
# thread): ms per sampled frame, ours (PyAV, `VideoFile`) / the real LeRobot reader (torchcodec), MP4 size:
#   av1  g=2  crf 30: 0.79-0.86 / 0.91-0.99 ms, 12.4 MB  <- chosen
#   av1  g=12 crf 30: 0.90 / 1.00 ms,  5.0 MB  (same cost for 12-of-48 sampling, 2.5x smaller: gop=12)
#   h264 g=1  crf 18: 0.71-0.77 / 0.82-0.87 ms, 23.5 MB
#   h264 g=2  crf 18: 0.97-1.02 / 1.13 ms, 20.2 MB
#   h264 g=12 crf 18: 0.95 / 1.09 ms,  8.8 MB
#   h264 g=48 crf 18: 1.30 / 0.95-1.00 ms,  6.5 MB
# g=2 keeps the worst case for a lone random frame at one extra decode; the whole range is within noise
# of the real reader. Mean absolute pixel error vs the source frames: 2.7 (av1 crf 30), 2.4-2.6 (h264 crf 18).
CODEC = "libsvtav1"  # reported as "av1" in info.json
GOP = 2
CRFS = {"libsvtav1": 30, "libx264": 18, "libx265": 20}
PIX_FMT = "yuv420p"  # what LeRobot writes and every FFmpeg decoder reads
AV1_MIN_SIDE = 64  # SVT-AV1 mis-orders frames of tiny pictures (seen at 16x16): use h264 below this
FALLBACK_CODEC = "libx264"
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise


class VideoEncoder:
    """Append frames to one MP4 written under a temporary name; `close()` renames it into place."""

    def __init__(self, path: Path, fps: int, *, codec: str = CODEC, gop: int = GOP, crf: int | None = None) -> None:
        self.path = Path(path)
        self.tmp = tmp_path_for(self.path)
        self.fps, self.codec, self.gop = int(fps), codec, int(gop)
        self.crf = int(crf if crf is not None else CRFS.get(codec, 23))
        self.frames = 0
        self.height = self.width = 0
        self._container: av.container.OutputContainer | None = None
        self._stream = None

    def _open(self, height: int, width: int) -> None:
        if height % 2 or width % 2:
            raise ValueError(f"video frames need even height and width for {PIX_FMT}, got {height}x{width}")
        if self.codec == "libsvtav1" and min(height, width) < AV1_MIN_SIDE:
            self.codec, self.crf = FALLBACK_CODEC, CRFS[FALLBACK_CODEC]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.tmp), "w", format="mp4")
        stream = self._container.add_stream(self.codec, rate=self.fps)
        stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
        stream.codec_context.time_base = Fraction(1, self.fps)
        opts = {"g": str(self.gop), "bf": "0", "threads": "1"}
        if self.codec in ("libx264", "libx265"):
            opts.update({"crf": str(self.crf), "preset": "fast"})
        elif self.codec == "libsvtav1":
            opts = {"g": str(self.gop), "crf": str(self.crf), "preset": "10"}
        stream.options = opts
        self._stream = stream
        self.height, self.width = height, width

    def add(self, frames: np.ndarray) -> int:
        """Append uint8 T x H x W x 3 frames; returns the index of the first one in this file."""
        first = self.frames
        if self._container is None:
            self._open(int(frames.shape[1]), int(frames.shape[2]))
        if frames.shape[1:3] != (self.height, self.width):
            raise ValueError(f"frame size {frames.shape[1]}x{frames.shape[2]} differs from the file's "
                             f"{self.height}x{self.width}: every episode of a LeRobot dataset needs one size")
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            vf.pts = self.frames
            for packet in self._stream.encode(vf):
                self._container.mux(packet)
            self.frames += 1
        return first

    def close(self) -> Path:
        if self._container is None:
            raise ValueError("no frames written")
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        commit_file(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            if self._container is not None:
                for _ in self._stream.encode():  # drain the encoder (SVT-AV1 complains otherwise)
                    pass
                self._container.close()
        except Exception:  # noqa: BLE001 - a broken half-written file is deleted anyway
            pass
        self.tmp.unlink(missing_ok=True)


class VideoFile:
    """One open MP4 for random access by time; keeps the decode position between calls.

    To reach a target frame it decodes forward from the current position unless seeking is cheaper: it
    seeks when a keyframe already seen lies between the current frame and the target (the seek lands on
    it or later), or when the target is further ahead than the typical keyframe spacing seen so far
    (at least `max_forward`). Irregular GOPs (scene-cut keyframes) never cause a wasted seek.
    Either way the frame returned is the one whose pts is nearest the requested time.
    """

    def __init__(self, path: Path, max_forward: int = 2) -> None:
        self.path = Path(path)
        try:
            self.container = av.open(str(self.path))
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as exc:
            raise DataError(lfs.pointer_hint(self.path) or f"{self.path.name}: unreadable video ({exc})") from None
        self.stream.thread_type = "SLICE"
        self.stream.codec_context.thread_count = 1
        self.time_base = float(self.stream.time_base)
        rate = self.stream.average_rate or self.stream.guessed_rate
        self.frame_ticks = 1.0 / (float(rate) * self.time_base) if rate else 1.0  # pts ticks per frame
        self.max_forward = max_forward
        self._keys: list[int] = []  # frame numbers of keyframes seen, sorted
        self._spacing = max_forward  # median spacing of consecutive keyframes seen
        self._iter = None
        self._frame: int | None = None  # frame number of the last decoded frame

    def _seek(self, target_pts: int) -> None:
        self.container.seek(max(int(target_pts), 0), stream=self.stream, backward=True, any_frame=False)
        self._iter = self.container.decode(self.stream)
        self._frame = None

    def _next(self) -> av.VideoFrame | None:
        try:
            frame = next(self._iter)
        except StopIteration:
            return None
        self._frame = round(frame.pts / self.frame_ticks)
        if frame.key_frame:
            j = bisect.bisect_left(self._keys, self._frame)
            if j == len(self._keys) or self._keys[j] != self._frame:
                self._keys.insert(j, self._frame)
                if len(self._keys) <= 64:  # the spacing estimate settles quickly; keep lookups O(log n)
                    gaps = np.diff(self._keys)
                    self._spacing = max(self.max_forward, int(np.median(gaps))) if len(gaps) else self.max_forward
        return frame

    def _should_seek(self, target: int) -> bool:
        if self._iter is None or self._frame is None or target <= self._frame:
            return True
        j = bisect.bisect_right(self._keys, self._frame)
        if j < len(self._keys) and self._keys[j] <= target:
            return True  # a known keyframe after us, at or before the target
        # No keyframe known between here and the target. The frames decoded since the last keyframe had none
        # either, so the GOP is at least that long: a seek to a target closer than that would land on the
        # keyframe already passed and decode the same frames again (H.264 as ffmpeg writes it: one keyframe
        # per 250 frames; seeking every few frames decoded each frame ~7 times over).
        open_gap = self._frame - self._keys[j - 1] + 1 if j else 0
        return target - self._frame > max(self._spacing, open_gap)

    def frames_at(self, seconds: Sequence[float],
                  transform: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """uint8 N x H x W x 3 RGB frames at these times (nearest frame within half a frame); `transform` (a
        resize) is applied to each frame as it is decoded, so at most one full-size frame is held at a time."""
        targets = [round(s / self.time_base) for s in seconds]
        half = self.frame_ticks / 2
        found: dict[int, np.ndarray] = {}
        try:
            for t in sorted(set(targets)):
                if self._should_seek(round(t / self.frame_ticks)):
                    self._seek(t)
                while True:
                    frame = self._next()
                    if frame is None:
                        self._iter = None
                        raise DataError(f"{self.path.name}: no frame at {t * self.time_base:.4f} s (past the end)")
                    if frame.pts >= t - half:
                        break
                if abs(frame.pts - t) > half:
                    raise DataError(f"{self.path.name}: no frame at {t * self.time_base:.4f} s "
                                    f"(nearest decoded at {frame.pts * self.time_base:.4f} s)")
                rgb = frame.to_ndarray(format="rgb24")
                found[t] = transform(rgb) if transform is not None else rgb
        except av.error.FFmpegError as exc:
            self._iter = None
            raise DataError(f"{self.path.name}: undecodable video ({exc})") from None
        return np.stack([found[t] for t in targets])

    def close(self) -> None:
        self.container.close()


class VideoCache:
    """Open VideoFiles, least recently used evicted: consecutive episodes usually share one MP4, and a
    training epoch revisits the same few files in random order (32 small files open: ~15% faster than 8).
    Bounded by count and by total picture area, so high-resolution sources keep fewer decoders alive."""

    def __init__(self, size: int = 32, max_pixels: int = 16_000_000) -> None:
        self.size, self.max_pixels = size, max_pixels
        self._open: OrderedDict[Path, VideoFile] = OrderedDict()

    def get(self, path: Path) -> VideoFile:
        vf = self._open.pop(path, None)
        if vf is None:
            if not Path(path).is_file():
                raise DataError(f"{path}: video file missing")
            vf = VideoFile(path)
        self._open[path] = vf
        while len(self._open) > 1 and (len(self._open) > self.size or self._pixels() > self.max_pixels):
            _, old = self._open.popitem(last=False)
            old.close()
        return vf

    def _pixels(self) -> int:
        return sum(vf.stream.codec_context.width * vf.stream.codec_context.height for vf in self._open.values())

    def clear(self) -> None:
        for vf in self._open.values():
            vf.close()
        self._open.clear()
