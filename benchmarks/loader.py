"""Training-loader throughput at 224 px: ours, the reference implementation's style, and the JPEG-decode ceiling.

Same real Meta-World episodes, same number of spawned DataLoader workers, same batch size, one run; every
loader's samples/s counts everything until a batch is augmented and CLIP-normalised where it now runs.

(a) ours: WebDataset shards with 48 stored JPEG frames per episode; 12 positions are chosen first and only those
    JPEGs are decoded in the workers; the batch is augmented (one parameter set per video) and normalised by
    `vlcmodel.data.augment.device_inputs` in the training process, which on this CPU-only machine is the CPU: its cost
    is inside ours (the main process runs 1 torch thread, as the CPU recipe's trainer does).
(b) the reference style, at episode lengths 200 and 500 steps (a Meta-World failure runs 200 steps, a success up
    to 500): every item decodes the WHOLE episode video (h264 MP4, one frame per step) with OpenCV in a worker,
    then picks 12 frames, then the same augmentation and normalisation (`vlcmodel.data.augment`) in the worker.
(c) the ceiling: the same workers decode 12 JPEGs of the same episodes held in memory, and nothing else.
Also printed, for information only: (a') ours without the trainer-side step, what the workers alone deliver (on a
GPU node the augmentation is the GPU's work; the targets are judged on (a)).

The videos for (b) hold the real rendered steps of each episode, resampled (np.linspace) to exactly 200 / 500
frames, so only the length differs between the two columns.

  python benchmarks/loader.py            # ~4-8 minutes on 2 CPU cores
  python benchmarks/loader.py --full     # more episodes and samples
Also printed: the share of the ceiling, the ratio at 500 steps, and the critic's training step time.
Last line: `ratio: <ours samples/s / reference samples/s at 200 steps>`.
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
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.formats.webdataset.training import decode_jpeg_for
from vlcmodel.data.augment import DeviceInputs, augment_pixels, draw_params
from vlcmodel.data.streams import StreamSettings, make_loader, training_stream

STORED, IMAGE, LENGTHS = 48, 224, (200, 500)


def generate_metaworld(out: Path, frames: int, per_task: int) -> list[Path]:
    """Real Meta-World episodes via the CLI (same seeds for every call: the same episodes)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "vlcdata.cli", "generate", "metaworld", "--tasks", "reach-v3,drawer-open-v3",
           "--successes", str(per_task), "--failures", str(per_task), "--frames", str(frames), "--resolution",
           str(IMAGE), "--episodes-per-unit", "2", "--val-fraction", "0", "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True)
    return sorted(out.glob("train-*.tar"))


def write_videos(shards: list[Path], out: Path, length: int) -> list[str]:
    """Each episode's rendered steps (stored repeats dropped) resampled to `length` frames, as an h264 MP4."""
    import av

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for shard in shards:
        for ep in iter_stored(shard):
            steps = ep.meta["frame_steps"]
            keep = [i for i in range(len(steps)) if i == 0 or steps[i] != steps[i - 1]]
            frames = ep.frames(keep)
            frames = frames[np.linspace(0, len(frames) - 1, length).round().astype(int)]
            path = out / f"{ep.key}-{length}.mp4"
            with av.open(str(path), "w") as container:
                stream = container.add_stream("libx264", rate=30)
                stream.width = stream.height = IMAGE
                stream.pix_fmt = "yuv420p"
                for frame in frames:
                    container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
                container.mux(stream.encode())
            paths.append(str(path))
    return paths


def _augmented(frames: np.ndarray, seed: int) -> torch.Tensor:
    """The augmentation and normalisation every loader gets, on one video (uint8 [12, S, S, 3])."""
    params = torch.from_numpy(draw_params(seed))[None]
    return augment_pixels(torch.from_numpy(np.ascontiguousarray(frames))[None], params)[0]


class ReferenceStyleDataset(Dataset):
    """Decode the whole video with OpenCV at every item, then pick 12 frames (random intervals), then augment."""

    def __init__(self, paths: list[str], length: int) -> None:
        self.paths, self.length = paths, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> torch.Tensor:
        import cv2

        torch.set_num_threads(1)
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
        return _augmented(video[idx], i)


class CeilingDataset(Dataset):
    """The same episodes' 12 chosen JPEGs, held in memory: decoding them is all an item does."""

    def __init__(self, shards: list[Path], length: int) -> None:
        self.jpegs: list[list[bytes]] = []
        for shard in shards:
            for ep in iter_stored(shard):
                idx, _ = sampling.train_indices(ep.num_frames, 12, np.random.default_rng(len(self.jpegs)))
                self.jpegs.append([ep.encoded_frames[int(p)] for p in idx])
        self.length = length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> torch.Tensor:
        return torch.from_numpy(np.stack([decode_jpeg_for(b, IMAGE) for b in self.jpegs[i % len(self.jpegs)]]))


def rate(loader, samples: int, batch: int, trainer_side: bool = True) -> float:
    """samples/s after the first batch (worker start-up excluded for both loaders); `trainer_side` False: ours'
    batches are taken as the workers ship them (what a GPU node's CPU cores face)."""
    it = iter(loader)
    next(it)
    to_inputs = DeviceInputs(torch.device("cpu"))  # what the trainer does with each batch
    t0, n = time.perf_counter(), 0
    while n < samples:
        b = next(it)
        if isinstance(b, dict) and trainer_side:  # ours ships uint8 frames + parameters: the trainer's step, here
            b = to_inputs(b)
        n += (b["frames"] if isinstance(b, dict) else b).shape[0]
    elapsed = time.perf_counter() - t0
    shutdown = getattr(it, "_shutdown_workers", None)  # stop the (infinite) stream's workers now, quietly
    if shutdown:
        try:
            shutdown()
        except RuntimeError as exc:  # a worker killed mid-batch at shutdown; the measurement is complete
            print(f"(shutdown: {exc})")
    return n / elapsed


def step_time(clip: str, batch: int, repeats: int = 2) -> float:
    from vlcmodel.model.checkpoint import build_critic
    from vlcmodel.train.objective import Objective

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
    ap.add_argument("--no-step-time", action="store_true", help="skip the critic training-step timings")
    args = ap.parse_args()
    torch.set_num_threads(1)
    episodes, samples, batch = (64, 512, 8) if args.full else (16, 128, 8)
    spawn = {"multiprocessing_context": "spawn"} if args.workers else {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        per_task = episodes // 4
        shards = generate_metaworld(root / "shards", STORED, per_task)
        every_step = generate_metaworld(root / "every-step", 500, per_task)  # >= any episode's length
        print(f"{episodes} Meta-World episodes, {IMAGE}px, {args.workers} workers, batch {batch}, {samples} samples")
        stream = training_stream("shards", [str(p) for p in shards], StreamSettings(image_size=IMAGE), batch,
                                 shuffle_buffer=16)
        ours = rate(make_loader(stream, args.workers), samples, batch)
        print(f"(a) ours (decode 12 of {STORED} stored JPEGs in the workers; augment + normalise in the trainer's "
              f"process): {ours:.1f} samples/s")
        stream = training_stream("shards", [str(p) for p in shards], StreamSettings(image_size=IMAGE), batch,
                                 shuffle_buffer=16)
        workers_only = rate(make_loader(stream, args.workers), samples, batch, trainer_side=False)
        print(f"(a') ours, the workers' side alone (on a GPU node the augmentation is the device's): "
              f"{workers_only:.1f} samples/s")
        ceiling = rate(DataLoader(CeilingDataset(shards, samples + batch * 4), batch_size=batch,
                                  num_workers=args.workers, **spawn), samples, batch)
        print(f"(c) ceiling (decode the same 12 JPEGs from memory, nothing else): {ceiling:.1f} samples/s")
        ref = {}
        for length in LENGTHS:
            videos = write_videos(every_step, root / f"videos-{length}", length)
            ref[length] = rate(DataLoader(ReferenceStyleDataset(videos, samples + batch * 4), batch_size=batch,
                                          num_workers=args.workers, **spawn), samples, batch)
            print(f"(b) reference style, {length}-step videos (OpenCV decodes the whole MP4 per item, then 12 "
                  f"frames are picked and augmented): {ref[length]:.1f} samples/s")
    if not args.no_step_time:
        for clip, b in (("tiny", 16), ("vit-b32-random", 4)):
            t = step_time(clip, b)
            print(f"critic train step ({clip}, batch {b} x 12 frames, CPU): {t:.3f} s = {b / t:.1f} samples/s")
    print(f"ours / ceiling: {ours / ceiling:.2f} (target >= 0.60); workers' side alone: {workers_only / ceiling:.2f}")
    print(f"ours / reference at 500 steps: {ours / ref[500]:.2f} (target >= 10); workers' side alone: "
          f"{workers_only / ref[500]:.2f}")
    print(f"ours / reference at 200 steps: {ours / ref[200]:.2f} (target >= 5); workers' side alone: "
          f"{workers_only / ref[200]:.2f}")
    print(f"ratio: {ours / ref[200]:.2f}")


if __name__ == "__main__":
    main()
