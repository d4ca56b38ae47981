"""Training throughput on stored frame features (`vlcmodel train --features`) against pixels, same model, same run.

Both go through `vlcmodel.train.loop.train` on the same real Meta-World episodes, same critic, batch, sampler,
workers (1) and torch threads (1, as the CPU recipe): pixels decode 12 JPEGs per video, augment, normalise and
run the image tower forward and backward; features read 12 stored vectors and skip the tower. The rate is
samples/s between the logged training-time stamps of steps `warm` and `steps` (worker start-up excluded).
The one-off cost of `vlcmodel embed` over the same shards is printed too. A second pair of runs adds
`--freeze-text` to both (the pretrained text encoder frozen, each caption encoded once): the feature run then
trains only the temporal transformer, the score head and the text projection.

Models: ViT-B/32 shapes with random weights at 224 px (the paper's image tower, with the arch's random CLIP
text tower), and `conv` at 64 px with the MiniLM text tower (the mw40-cpu recipe's critic, whose step is
dominated by the text tower, not the image tower).

  python benchmarks/train_features.py          # ~4-8 minutes on 2 CPU cores
  python benchmarks/train_features.py --full   # more steps
Last line: `ratio: <features samples/s / pixels samples/s>` of ViT-B/32 at 224 px, text tower trained in both.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vlcmodel.data.embed import embed
from vlcmodel.model.checkpoint import build_critic, save_critic
from vlcmodel.train.loop import TrainConfig, train


def generate(out: Path, resolution: int) -> str:
    cmd = [sys.executable, "-m", "vlcdata.cli", "generate", "metaworld", "--tasks", "reach-v3,drawer-open-v3",
           "--successes", "4", "--failures", "4", "--frames", "32", "--resolution", str(resolution),
           "--episodes-per-unit", "2", "--val-fraction", "0", "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True)
    return str(out / "train-*.tar")


def rate(out: Path, warm: int, batch: int) -> float:
    rows = {r["step"]: r for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines()) if "loss" in r}
    last = max(rows)
    return (last - warm) * batch / (rows[last]["train_seconds"] - rows[warm]["train_seconds"])


def measure(root: Path, name: str, clip: str, size: int, text_tower: str | None, batch: int, steps: int,
            warm: int) -> tuple[float, float, float, float, float]:
    shards = generate(root / f"data-{name}", size)
    encoder = build_critic(clip, image_size=size, text_tower=text_tower, seed=0)
    save_critic(encoder, root / f"encoder-{name}")
    t0 = time.perf_counter()
    manifest = embed(shards, root / f"features-{name}", critic_dir=str(root / f"encoder-{name}"), quiet=True)
    embed_s = time.perf_counter() - t0
    common = dict(text_tower=text_tower, batch_size=batch, steps=steps, warmup=1, lr=1e-3, workers=1, threads=1,
                  shuffle_buffer=32, save_every=10_000, val_every=10_000, log_every=1, quiet=True, seed=0,
                  group_successes=1, group_failures=1)
    train(TrainConfig(out=str(root / f"px-{name}"), shards=shards, clip=clip, image_size=size, **common))
    train(TrainConfig(out=str(root / f"ft-{name}"), features=str(root / f"features-{name}"), **common))
    train(TrainConfig(out=str(root / f"pxf-{name}"), shards=shards, clip=clip, image_size=size, freeze_text=True,
                      **common))
    train(TrainConfig(out=str(root / f"ftf-{name}"), features=str(root / f"features-{name}"), freeze_text=True,
                      **common))
    px, ft = rate(root / f"px-{name}", warm, batch), rate(root / f"ft-{name}", warm, batch)
    px_frozen, ft_frozen = rate(root / f"pxf-{name}", warm, batch), rate(root / f"ftf-{name}", warm, batch)
    print(f"{name}: text encoder trained: pixels {px:.3g} samples/s, features {ft:.3g} samples/s: {ft / px:.1f}x; "
          f"text encoder frozen (--freeze-text): pixels {px_frozen:.3g}, features {ft_frozen:.3g}: "
          f"{ft_frozen / px_frozen:.1f}x (embed: {manifest['frames']} frames in {embed_s:.1f} s = "
          f"{manifest['frames'] / embed_s:.0f} frames/s)")
    return px, ft, px_frozen, ft_frozen, embed_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        k = 2 if args.full else 1
        px, ft, px_frozen, ft_frozen, _ = measure(root, "vit-b32-224px", "vit-b32-random", 224, None, 4, 6 * k, 2)
        measure(root, "conv-64px-minilm", "conv", 64, "minilm", 16, 30 * k, 10)
    print(f"vit-b32-224px, --freeze-text in both: features / pixels {ft_frozen / px_frozen:.2f}x")
    print(f"ratio: {ft / px:.2f}")


if __name__ == "__main__":
    main()
