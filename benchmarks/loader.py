"""Training-loader throughput: this project's streaming loader vs a reference-implementation-style loader.

Ours: WebDataset shards with 48 stored JPEG frames per episode; 12 positions are chosen first and only
those JPEGs are decoded, then augmented (one parameter set per video) and CLIP-normalised at 224 px.
Baseline (the reference implementation's style): every item decodes the WHOLE episode video (MP4, all
steps) with OpenCV, then picks 12 frames, then the same augmentation and normalisation.
Same episodes, same number of DataLoader workers (spawned), same batch size, one run each.

Episodes (`--source`): `metaworld` (default) renders real Meta-World episodes with `vlcdata generate metaworld`
(the same seeds twice: once storing 48 frames for ours, once storing every step for the baseline's MP4, h264 as
the reference data); `toy` uses flat-coloured synthetic videos, which flatter the baseline (near-free decode).

Also prints the critic's training step time (tiny, and ViT-B/32 shapes with random weights), to show
whether training is data-bound.

  python benchmarks/loader.py            # ~3-6 minutes on 2 CPU cores
  python benchmarks/loader.py --full     # more episodes and samples
Last line: `ratio: <ours samples/s / baseline samples/s>`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from vlcdata.core import sampling
from vlcdata.sources.toy import TASKS, toy_episode, write_toy_dataset
from vlcmodel.data import ShardStream, StreamSettings, build_augment, make_loader
from vlcmodel.preprocess import normalize_uint8, pixels_from_uint8

# 200 steps: the length of a Meta-World failure run of `vlcdata generate metaworld` (successes run up to 500)
SIZE, STEPS, STORED, IMAGE = 256, 200, 48, 224


def generate_metaworld(out: Path, frames: int, per_task: int) -> list[Path]:
    """Real Meta-World episodes via the CLI (same seeds for every call: the same episodes)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "vlcdata.cli", "generate", "metaworld", "--tasks", "reach-v3,drawer-open-v3",
           "--successes", str(per_task), "--failures", str(per_task), "--frames", str(frames), "--resolution",
           str(IMAGE), "--episodes-per-unit", "2", "--val-fraction", "0", "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True)
    return sorted(out.glob("train-*.tar"))


def write_metaworld_videos(shards: list[Path], out: Path) -> list[str]:
    """Every step of each episode as an h264 MP4 (one frame per original step, stored repeats dropped)."""
    import av

    from vlcdata.formats.webdataset.reader import iter_stored

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for shard in shards:
        for ep in iter_stored(shard):
            steps = ep.meta["frame_steps"]
            keep = [i for i in range(len(steps)) if i == 0 or steps[i] != steps[i - 1]]
            path = out / f"{ep.key}.mp4"
            with av.open(str(path), "w") as container:
                stream = container.add_stream("libx264", rate=30)
                stream.width = stream.height = IMAGE
                stream.pix_fmt = "yuv420p"
                for frame in ep.frames(keep):
                    container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
                container.mux(stream.encode())
            paths.append(str(path))
    return paths


def write_videos(out: Path, episodes: int) -> list[str]:
    """The same toy episodes as full-rate MP4 files (every step), as the reference implementation stores them."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    tasks = list(TASKS)
    paths = []
    for i in range(episodes):
        ep = toy_episode(i, tasks[i % len(tasks)], success=(i // len(tasks)) % 2 == 0, split="train",
                         num_steps=STEPS, stored=STEPS, size=SIZE)
        path = out / f"{i:05d}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (SIZE, SIZE))
        for f in ep.frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        paths.append(str(path))
    return paths


class ReferenceStyleDataset(Dataset):
    """Decode the whole video with OpenCV at every item, then pick 12 frames (random intervals)."""

    def __init__(self, paths: list[str], length: int) -> None:
        self.paths, self.length = paths, length
        self._augment = None

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> torch.Tensor:
        import cv2

        cap = cv2.VideoCapture(self.paths[i % len(self.paths)])
        frames = []
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        cap.release()
        video = np.stack(frames)
        idx, _ = sampling.train_indices(len(video), 12, np.random.default_rng(i))
        picked = video[idx]
        if self._augment is None:
            self._augment = build_augment(IMAGE, 12)
        self._augment.set_random_seed(i)
        out = self._augment(image=picked[0], **{f"image{k}": picked[k] for k in range(1, 12)})
        return normalize_uint8(np.stack([out["image"]] + [out[f"image{k}"] for k in range(1, 12)]))


def rate(loader, samples: int, batch: int) -> float:
    """samples/s after the first batch (worker start-up excluded for both loaders)."""
    it = iter(loader)
    next(it)
    t0, n = time.perf_counter(), 0
    while n < samples:
        b = next(it)
        if isinstance(b, dict):  # ours ships uint8 frames; the trainer normalises them (counted here, on the CPU)
            b = pixels_from_uint8(b["frames"])
        n += b.shape[0]
    elapsed = time.perf_counter() - t0
    shutdown = getattr(it, "_shutdown_workers", None)  # stop the (infinite) stream's workers now, quietly
    if shutdown:
        try:
            shutdown()
        except RuntimeError as exc:  # a worker killed mid-batch at shutdown; the measurement is complete
            print(f"(shutdown: {exc})")
    return n / elapsed


def step_time(clip: str, batch: int, repeats: int = 2) -> float:
    from vlcmodel.checkpoint import build_critic
    from vlcmodel.objective import Objective

    critic = build_critic(clip).train()
    obj = Objective(critic, "vlc", 33.0)
    opt = torch.optim.AdamW(critic.parameters(), lr=1e-4)
    s = critic.image_size
    px = torch.randn(batch, 12, 3, s, s)
    mask = torch.ones(batch, 12, dtype=torch.bool)
    caps = [f"task {i % 4}" if i % 3 else None for i in range(batch)]
    succ = torch.tensor([c is not None for c in caps])
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        obj(px, mask, caps, succ)["loss"].backward()
        opt.step()
        opt.zero_grad()
        times.append(time.perf_counter() - t0)
    return float(np.mean(times[1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--source", choices=("metaworld", "toy"), default="metaworld")
    args = ap.parse_args()
    episodes, samples, batch = (64, 512, 8) if args.full else (16, 96, 8)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if args.source == "metaworld":
            per_task = episodes // 4
            shards = generate_metaworld(root / "shards", STORED, per_task)
            every_step = generate_metaworld(root / "every-step", 500, per_task)  # >= any episode's length
            videos = write_metaworld_videos(every_step, root / "videos")
            print(f"{len(videos)} Meta-World episodes, {IMAGE}px")
        else:
            shards = write_toy_dataset(root / "shards", episodes=episodes, shards=max(args.workers, 4),
                                       num_steps=STEPS, stored=STORED, size=SIZE)
            videos = write_videos(root / "videos", episodes)
        ours_stream = ShardStream([str(p) for p in shards], StreamSettings(image_size=IMAGE), batch,
                                  shuffle_buffer=16)
        ours = rate(make_loader(ours_stream, args.workers), samples, batch)
        print(f"ours (WebDataset, decode 12 of {STORED} JPEGs, {IMAGE}px, augmented): {ours:.1f} samples/s")
        ref = DataLoader(ReferenceStyleDataset(videos, samples + batch * 4), batch_size=batch,
                         num_workers=args.workers, multiprocessing_context="spawn" if args.workers else None)
        base = rate(ref, samples, batch)
        print(f"reference-style (OpenCV decodes the whole every-step MP4 per item): {base:.1f} samples/s")
    for clip, b in (("tiny", 16), ("vit-b32-random", 4)):
        t = step_time(clip, b)
        print(f"critic train step ({clip}, batch {b} x 12 frames, CPU): {t:.3f} s = {b / t:.1f} samples/s")
    print(f"ratio: {ours / base:.2f}")


if __name__ == "__main__":
    main()
