"""Benchmark `vlcdata ingest openx` against a plain `tfds` read of the same RLDS files, and its 1 -> 2 worker scaling.

Data: a fractal20220817_data-shaped RLDS dataset written here with tensorflow_datasets (256x320 JPEG
primary camera, a second camera, a 512-float instruction embedding per step, as in the release), several
TFRecord files of 40 episodes, episode lengths 30-120 steps.

Measured interleaved, best of --repeat 2, each from a cold Python process (TensorFlow import and process
start-up included, as a user sees it), on the whole dataset and on its first half of the files:
  ours-1 / ours-2   `vlcdata ingest openx --workers 1|2` (48 frames at 224x224 into WebDataset shards)
  plain read        `builder.as_dataset(split="train")`, iterating every step of every episode (TFDS decodes
                    every image of the episode): the read-only floor the conversion adds to.
Two sizes separate what a run pays once (process start-up, one TensorFlow import per worker, the dataset card)
from what each episode costs: the line through (episodes, seconds) at both sizes gives the fixed seconds
(intercept) and the per-episode seconds (slope), in wall time and in CPU time of the process tree.
Prints episodes/s of each, the 2-vs-1-worker scaling of the whole run and of the per-episode work, the CPU
seconds per episode of ours against the plain read, and last `ratio: X` = ours-2 episodes/s over the plain
read's on the whole dataset.

    python benchmarks/ingest_openx.py            # ~6 minutes on 2 cores
    python benchmarks/ingest_openx.py --full     # about 3x the data
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")

NAME = "fractal20220817_data"

PLAIN_READ = """
import os, sys, time
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3"); os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
t0 = time.perf_counter()
import tensorflow as tf, tensorflow_datasets as tfds
tf.config.set_visible_devices([], "GPU")
b = tfds.builder_from_directory(sys.argv[1])
episodes = steps = 0
for ep in b.as_dataset(split="train", shuffle_files=False):
    for step in ep["steps"]:
        step["observation"]["image"].numpy()
        step["observation"]["natural_language_instruction"].numpy()
        steps += 1
    episodes += 1
print(episodes, steps, time.perf_counter() - t0)
"""


def build(data_dir: Path, files: int, per_file: int, seed: int = 0) -> tuple[int, int]:
    import tensorflow_datasets as tfds

    rng = np.random.default_rng(seed)
    T = tfds.features.Tensor
    features = tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
        "observation": tfds.features.FeaturesDict({
            "image": tfds.features.Image(shape=(256, 320, 3), encoding_format="jpeg"),
            "hand_image": tfds.features.Image(shape=(128, 128, 3), encoding_format="jpeg"),
            "natural_language_instruction": tfds.features.Text(),
            "natural_language_embedding": T(shape=(512,), dtype=np.float32),
            "base_pose_tool_reached": T(shape=(7,), dtype=np.float32),
        }),
        "action": tfds.features.FeaturesDict({"world_vector": T(shape=(3,), dtype=np.float32),
                                              "terminate_episode": T(shape=(3,), dtype=np.int32)}),
        "is_first": np.bool_, "is_last": np.bool_, "is_terminal": np.bool_, "reward": np.float32,
    })})
    # textured frames (a smooth gradient + noise) so JPEG sizes and decode cost are realistic (~30 KB a frame,
    # as in the release); encoded once per step index and reused across episodes to keep building fast
    yy, xx = np.mgrid[0:256, 0:320]
    base = np.stack([xx * 0.7, yy * 0.9, (xx + yy) * 0.4], -1)
    lengths = rng.integers(30, 121, size=files * per_file)

    def jpeg(a: np.ndarray) -> bytes:
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(a).save(buf, "JPEG", quality=90)
        return buf.getvalue()

    frames = [np.clip(base + 2 * t + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
              for t in range(int(lengths.max()))]
    pool = [(jpeg(f), jpeg(f[::2, ::2][:128, :128].copy())) for f in frames]

    def episode(i: int) -> dict:
        steps = []
        for t in range(int(lengths[i])):
            steps.append({"observation": {
                "image": pool[t][0], "hand_image": pool[t][1],
                "natural_language_instruction": f"pick object {i % 17} and place it in the drawer",
                "natural_language_embedding": np.zeros(512, np.float32),
                "base_pose_tool_reached": np.zeros(7, np.float32)},
                "action": {"world_vector": np.zeros(3, np.float32), "terminate_episode": np.zeros(3, np.int32)},
                "is_first": t == 0, "is_last": t == lengths[i] - 1, "is_terminal": t == lengths[i] - 1,
                "reward": 0.0})
        return {"steps": steps}

    tfds.dataset_builders.store_as_tfds_dataset(
        name=NAME, version="0.1.0", features=features,
        split_datasets={"train": ((i, episode(i)) for i in range(files * per_file))},
        data_dir=str(data_dir), disable_shuffling=True,
        download_config=tfds.download.DownloadConfig(num_shards=files))
    return files * per_file, int(lengths.sum())


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd: list[str]) -> tuple[subprocess.CompletedProcess, float, float]:
    """(result, wall seconds, CPU seconds of the process tree): CPU time is robust to a busy machine."""
    c0, t0 = _cpu_children(), time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    return res, time.perf_counter() - t0, _cpu_children() - c0


def run_ours(data_dir: Path, out: Path, workers: int) -> tuple[float, float]:
    cmd = [sys.executable, "-m", "vlcdata.cli", "ingest", "openx", "--data-dir", str(data_dir), "--datasets", NAME,
           "--out", str(out), "--workers", str(workers), "--quiet"]
    res, wall, cpu = timed(cmd)
    if res.returncode != 0:
        raise SystemExit(f"ingest failed: {res.stderr[-2000:]}")
    return wall, cpu


def run_plain(version_dir: Path, episodes: int) -> tuple[float, float]:
    res, wall, cpu = timed([sys.executable, "-c", PLAIN_READ, str(version_dir)])
    if res.returncode != 0:
        raise SystemExit(res.stderr[-2000:])
    assert int(res.stdout.split()[0]) == episodes, res.stdout
    return wall, cpu


def half_copy(version_dir: Path, dest: Path, files: int) -> int:
    """A builder of the first `files` TFRecord files (hard links) and a dataset_info.json that lists only them."""
    dest.mkdir(parents=True)
    info = json.loads((version_dir / "dataset_info.json").read_text())
    split = info["splits"][0]
    lengths = [int(n) for n in split["shardLengths"][:files]]
    split["shardLengths"] = [str(n) for n in lengths]
    names = sorted(p.name for p in version_dir.glob(f"{NAME}-train.tfrecord-*"))[:files]
    for i, name in enumerate(names):
        os.link(version_dir / name, dest / f"{NAME}-train.tfrecord-{i:05d}-of-{files:05d}")
    split["numBytes"] = str(sum((dest / n).stat().st_size for n in os.listdir(dest)))
    (dest / "dataset_info.json").write_text(json.dumps(info))
    for extra in version_dir.iterdir():
        if extra.suffix == ".json" and extra.name != "dataset_info.json":
            (dest / extra.name).write_text(extra.read_text())
    return sum(lengths)


def fit(points: list[tuple[int, float]]) -> tuple[float, float]:
    """(fixed seconds, seconds per episode) of the line through two (episodes, seconds) points."""
    (n0, t0), (n1, t1) = points
    slope = (t1 - t0) / (n1 - n0)
    return t0 - slope * n0, slope


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="about 3x the data")
    ap.add_argument("--files", type=int, default=None, help="TFRecord files (even; default 12, --full 32)")
    ap.add_argument("--per-file", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=2, help="runs of each measurement; the fastest counts")
    args = ap.parse_args()
    files = args.files or (32 if args.full else 12)
    if files < 2 or files % 2:
        raise SystemExit("--files must be an even number >= 2")
    with tempfile.TemporaryDirectory(prefix="vlc-bench-openx-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        episodes, steps = build(tmp / "data", files, args.per_file)
        version_dir = tmp / "data" / NAME / "0.1.0"
        print(f"data: {episodes} episodes, {steps} steps, {files} files "
              f"({sum(f.stat().st_size for f in version_dir.glob('*.tfrecord*')) / 2**20:.0f} MiB), "
              f"built in {time.perf_counter() - t0:.0f}s", flush=True)
        half_root = tmp / "half"
        half_eps = half_copy(version_dir, half_root / NAME / "0.1.0", files // 2)
        sizes = {"all": (tmp / "data", version_dir, episodes),
                 "half": (half_root, half_root / NAME / "0.1.0", half_eps)}
        best: dict[tuple[str, str], tuple[float, float]] = {}
        for r in range(args.repeat):  # interleaved, best of N: a busy machine slows all alike
            for size, (root, vdir, n_eps) in sizes.items():
                runs = {"plain": run_plain(vdir, n_eps)}
                for w in (1, 2):
                    runs[f"ours-{w}"] = run_ours(root, tmp / f"out-{size}-{w}-{r}", w)
                for name, v in runs.items():
                    if (name, size) not in best or v < best[name, size]:
                        best[name, size] = v
        m = json.loads((tmp / "out-all-2-0" / "manifest.json").read_text())
        assert m["totals"]["episodes"] == episodes, m["totals"]
        stored = m["totals"]["frames"]
    load = os.getloadavg()[0]
    plain_wall, plain_cpu = best["plain", "all"]
    print(f"plain tfds read  : {episodes / plain_wall:6.2f} episodes/s {steps / plain_wall:7.1f} steps/s "
          f"(wall {plain_wall:.1f}s, cpu {plain_cpu:.1f}s)")
    for w in (1, 2):
        wall, cpu = best[f"ours-{w}", "all"]
        print(f"ours, {w} worker(s): {episodes / wall:6.2f} episodes/s {steps / wall:7.1f} source steps/s "
              f"{stored / wall:7.1f} stored frames/s (wall {wall:.1f}s, cpu {cpu:.1f}s)")
    per: dict[str, dict[str, tuple[float, float]]] = {}
    n = {size: n_eps for size, (_, _, n_eps) in sizes.items()}
    for name in ("plain", "ours-1", "ours-2"):
        per[name] = {kind: fit([(n[s], best[name, s][k]) for s in ("half", "all")])
                     for k, kind in enumerate(("wall", "cpu"))}
        (fw, sw), (fc, sc) = per[name]["wall"], per[name]["cpu"]
        print(f"{name:6s}: fixed {fw:5.1f}s wall / {fc:5.1f}s cpu, then {sw * 1e3:6.1f} ms wall / "
              f"{sc * 1e3:6.1f} ms cpu per episode")
    w1, w2 = best["ours-1", "all"][0], best["ours-2", "all"][0]
    print(f"scaling 2 vs 1 workers, whole run (wall): {w1 / w2:.2f}x on {os.cpu_count()} cores, "
          f"load average {load:.1f}")
    print(f"scaling 2 vs 1 workers, per-episode work (wall slope): "
          f"{per['ours-1']['wall'][1] / per['ours-2']['wall'][1]:.2f}x")
    print(f"cpu seconds per episode (slope): plain read {per['plain']['cpu'][1]:.4f}, "
          f"ours-1 {per['ours-1']['cpu'][1]:.4f} ({per['ours-1']['cpu'][1] / per['plain']['cpu'][1]:.2f}x the floor)")
    print(f"ratio: {plain_wall / w2:.3f}")


if __name__ == "__main__":
    main()
