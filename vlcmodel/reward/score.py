"""Per-time-step critic scores of stored episodes or of a video file, and a plot of them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlcdata.core import limits, sampling
from vlcdata.core.errors import DataError, UserError
from vlcdata.formats.webdataset.training import expand_shards
from vlcmodel.model.critic import VideoLanguageCritic
from vlcmodel.model.preprocess import frames_to_pixels, resize_crop_uint8
from vlcmodel.reward.captions import ScoringCaptions


@torch.no_grad()
def score_frames(critic: VideoLanguageCritic, frames: np.ndarray, caption: str) -> np.ndarray:
    """uint8 [n, H, W, 3] (already the sampled frames, n <= max_frames) -> scores [n] of every prefix."""
    pixels = frames_to_pixels(frames, critic.image_size)[None].to(critic.device)
    feats = critic.encode_frames(pixels)
    return critic.score_features(critic.encode_text([caption]), feats)[0].float().cpu().numpy()


def iter_shard_episodes(spec: str) -> Iterator[Any]:
    """StoredEpisodes of every shard of a spec (local files; streamed one at a time)."""
    from vlcdata.formats.webdataset.reader import iter_stored

    urls = expand_shards(spec)
    if not urls:
        raise UserError(f"--shards {spec}: no shard matched")
    for url in urls:
        if not Path(url).is_file():
            raise UserError(f"{url}: scoring reads local shard files")
        yield from iter_stored(Path(url))


def score_stored(critic: VideoLanguageCritic, episodes: Iterator[Any], limit: int,
                 caption: str | None = None) -> list[dict[str, Any]]:
    """Score up to `limit` stored episodes with `caption`, else the caption `ScoringCaptions` picks for each.

    Reads on past the first `limit` episodes only until no later episode can change a picked one's caption
    (or the shards end).
    """
    picked = []
    captions = ScoringCaptions()
    for ep in episodes:
        captions.add(ep.meta)
        if len(picked) < limit:
            picked.append(ep)
        elif caption or all(captions.settled(e.meta) for e in picked):
            break
    results = []
    for ep in picked:
        text = caption or captions.lookup(ep.meta)
        if not text:
            raise UserError(f"{ep.key}: no caption known for task {ep.meta.get('task')!r}; pass --caption")
        positions, mask = sampling.eval_positions(ep.meta, ep.num_frames, critic.config.max_frames)
        positions = positions[mask]
        scores = score_frames(critic, ep.frames(positions), text)
        steps = [int(ep.meta["frame_steps"][p]) for p in positions] if ep.meta.get("frame_steps") else positions
        results.append({"key": ep.key, "caption": text, "success": ep.meta.get("success"),
                        "steps": [int(s) for s in steps], "scores": scores.tolist()})
    return results


def _decoded(path: str | Path) -> Iterator[Any]:
    """The video's frames one at a time (PyAV frames, not yet converted); one error line if unreadable."""
    import av

    try:
        with av.open(str(path)) as container:
            if len(container.streams.video) > 16:
                raise UserError(f"--video {path}: {len(container.streams.video)} video streams (16 at most)")
            ctx = container.streams.video[0].codec_context
            try:  # from the stream header, before a frame is decoded: a 199 kB 8192x8192 file would take 12 GB
                limits.check_image(int(ctx.width), int(ctx.height), "video frame")
            except DataError as exc:
                raise UserError(f"--video {path}: {exc} (raise it with --bound if you mean it)") from None
            yield from container.decode(video=0)
    except (av.error.FFmpegError, OSError, IndexError) as exc:  # IndexError: no video stream
        raise UserError(f"--video {path}: cannot read ({exc})") from None


def read_video_frames(path: str | Path, num_frames: int, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(indices, uint8 [n, H, W, 3]) of the frames the critic samples from a video: `eval_indices` over its
    length. Streams it twice (count, then keep only the sampled frames), so memory holds n frames, not all."""
    total = sum(1 for _ in _decoded(path))
    if not total:
        raise UserError(f"--video {path}: no frames")
    idx, mask = sampling.eval_indices(total, num_frames)
    idx = idx[mask]
    wanted = set(int(i) for i in idx)
    kept: dict[int, np.ndarray] = {}
    for i, frame in enumerate(_decoded(path)):
        if i in wanted:  # resized as it is kept: memory holds n frames of the critic's size, not the video's
            kept[i] = resize_crop_uint8(frame.to_ndarray(format="rgb24")[None], size)[0] if size else \
                frame.to_ndarray(format="rgb24")
        if len(kept) == len(wanted):
            break
    if len(kept) < len(wanted):
        raise UserError(f"--video {path}: the second read gave fewer frames than the first")
    return idx, np.stack([kept[int(i)] for i in idx])


def score_video(critic: VideoLanguageCritic, path: str | Path, caption: str) -> dict[str, Any]:
    idx, frames = read_video_frames(path, critic.config.max_frames, critic.image_size)
    scores = score_frames(critic, frames, caption)
    return {"key": Path(path).name, "caption": caption, "success": None, "steps": idx.tolist(),
            "scores": scores.tolist()}


def plot_scores(results: list[dict[str, Any]], path: str | Path) -> None:
    """One line per episode: score against the original time step (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlcdata.core.fsutil import tmp_path_for
    from vlcdata.core.owned import png_metadata

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        tag = "" if r["success"] is None else (" (success)" if r["success"] else " (failure)")
        ax.plot(r["steps"], r["scores"], marker="o", label=f"{r['key']}{tag}"[:60],
                linestyle="-" if r["success"] is not False else "--")
    ax.set_xlabel("time step")
    ax.set_ylabel("critic score S(v_1:t, c)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    fig.savefig(tmp, format="png", dpi=100, metadata=png_metadata())  # marks it ours: a rerun may replace it
    plt.close(fig)
    tmp.replace(path)
