"""Training-loader throughput: the same episodes as LeRobot v3.0 and as WebDataset, vs the real LeRobot reader.

A training sample = one episode with 12 frames chosen by `train_indices` (one random frame per interval of
the stored frames), decoded to uint8 RGB. Measured in one run on the same episodes (Meta-World, rendered
here), single process, single decode thread each:

- ours, LeRobot:    `vlcdata.formats.lerobot.reader.LeRobotEpisodes.frames` (PyAV, seeks only when cheaper), random
                    episode order;
- ours, WebDataset: `vlcdata.formats.webdataset.reader.iter_stored` streaming the tars + `TarEpisode.frames` (PIL JPEG);
- baseline, the real reader (PyPI `lerobot-dataset` 0.4.4, in its own venv, see
  /work/shared/tools/lerobot-reader-venv.sh): `LeRobotDataset(root)` metadata + its `decode_video_frames`
  (torchcodec, cached decoders) for the 12 timestamps of each episode, same episode order; also reported:
  12 x `dataset[index]` (the public per-frame API).

`--codecs` also compares video encodings (size, encode time, decode ms per sampled frame).
The last line is `ratio: X` = ours-LeRobot samples/s over the real reader's samples/s.

    python benchmarks/loader_formats.py [--venv /tmp/lrenv/venv] [--episodes-per-task 8] [--codecs] [--full]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlcdata.core.episode import Episode  # noqa: E402
from vlcdata.core.sampling import train_indices  # noqa: E402
from vlcdata.formats.webdataset.reader import iter_stored  # noqa: E402
from vlcdata.pipeline.job import DatasetJob, write_dataset  # noqa: E402
from vlcdata.pipeline.units import WorkUnit  # noqa: E402

TASKS = "reach-v3,push-v3,drawer-open-v3,button-press-v3,window-open-v3"
SAMPLE_FRAMES = 12


def episode_from_stored(stored) -> Episode:
    """Rebuild the Episode a shard sample was written from (frames decoded from its JPEGs)."""
    meta = dict(stored.meta)
    for k in ("num_frames", "height", "width"):
        meta.pop(k, None)
    return Episode(frames=stored.frames(), **meta)


class ShardCopy:
    """A source whose units are the shards of a WebDataset: their episodes, re-written through another sink."""

    name = "copy"

    def __init__(self, wds: Path) -> None:
        self.wds = wds

    def plan(self) -> list[WorkUnit]:
        manifest = json.loads((self.wds / "manifest.json").read_text())
        return [WorkUnit(i, s["file"], {"tar": str(self.wds / s["file"])}) for i, s in enumerate(manifest["shards"])]

    def read_unit(self, unit: WorkUnit, writer) -> None:
        for stored in iter_stored(Path(unit.payload["tar"])):
            writer.add(episode_from_stored(stored))


def to_lerobot(wds: Path, out: Path, **sink_options) -> float:
    """Write the WebDataset's episodes as a LeRobot dataset; returns seconds spent."""
    source = ShardCopy(wds)
    t0 = time.perf_counter()
    write_dataset(DatasetJob(out_dir=out, source=source, units=source.plan(), fingerprint={"copy_of": str(wds),
                  **sink_options}, command="benchmark copy", storage="lerobot", sink_options=sink_options,
                  workers=0, quiet=True, overwrite=True))
    return time.perf_counter() - t0


def bench_lerobot_ours(root: Path, order: list[int], seed: int) -> tuple[float, int]:
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes

    rng = np.random.default_rng(seed)
    eps = LeRobotEpisodes(root)
    plan = [(i, train_indices(eps.length(i), SAMPLE_FRAMES, rng)[0]) for i in order]
    t0 = time.perf_counter()
    for i, idx in plan:
        frames = eps.frames(i, idx)
        assert frames.shape[0] == SAMPLE_FRAMES
    return time.perf_counter() - t0, len(plan)


def bench_webdataset(wds: Path, passes: int, seed: int) -> tuple[float, int]:
    rng = np.random.default_rng(seed)
    tars = sorted(wds.glob("*.tar"))
    n = 0
    t0 = time.perf_counter()
    for _ in range(passes):
        for tar in tars:
            for stored in iter_stored(tar):
                idx, _ = train_indices(stored.num_frames, SAMPLE_FRAMES, rng)
                frames = stored.frames(idx)
                assert frames.shape[0] == SAMPLE_FRAMES
                n += 1
    return time.perf_counter() - t0, n


REAL_READER = r"""
import json, sys, time
import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset
from ledataset.datasets.video_utils import decode_video_frames
root, plan_path, mode = sys.argv[1], sys.argv[2], sys.argv[3]
plan = json.load(open(plan_path))
ds = LeRobotDataset("local/bench", root=root)
key = ds.meta.video_keys[0]
t0 = time.perf_counter()
for ep, positions in plan:
    row = ds.meta.episodes[ep]
    if mode == "decode":
        ts = [row[f"videos/{key}/from_timestamp"] + p / ds.fps for p in positions]
        path = ds.root / ds.meta.get_video_file_path(ep, key)
        frames = decode_video_frames(path, ts, ds.tolerance_s, "torchcodec")
    else:
        frames = [ds[row["dataset_from_index"] + p][key] for p in positions]
    assert len(frames) == len(positions)
print(json.dumps({"seconds": time.perf_counter() - t0, "samples": len(plan)}))
"""


def bench_real(venv: Path, root: Path, order: list[int], lengths: list[int], seed: int, mode: str) -> tuple[float, int]:
    rng = np.random.default_rng(seed)
    plan = [(i, train_indices(lengths[i], SAMPLE_FRAMES, rng)[0].tolist()) for i in order]
    with tempfile.TemporaryDirectory() as tmp:
        plan_path = Path(tmp) / "plan.json"
        plan_path.write_text(json.dumps(plan))
        script = Path(tmp) / "real.py"
        script.write_text(REAL_READER)
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": ""}
        proc = subprocess.run([str(venv / "bin/python"), str(script), str(root), str(plan_path), mode],
                              capture_output=True, text=True, env=env, timeout=1200)
    if proc.returncode != 0:
        raise RuntimeError(f"real reader failed: {proc.stderr[-2000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return res["seconds"], res["samples"]


def codec_table(wds: Path, work: Path, venv: Path | None, order: list[int], seed: int) -> None:
    candidates = [("libx264", 1), ("libx264", 2), ("libx264", 4), ("libx264", 12), ("libx264", 48),
                  ("libsvtav1", 2), ("libsvtav1", 12)]
    print("\ncodec     gop  MB     encode_s  ours_ms/frame  real_ms/frame")
    for codec, gop in candidates:
        out = work / f"lr-{codec}-g{gop}"
        enc = to_lerobot(wds, out, codec=codec, gop=gop)
        size = sum(p.stat().st_size for p in (out / "videos").rglob("*.mp4")) / 1e6
        s, n = bench_lerobot_ours(out, order, seed)
        real = ""
        if venv is not None:
            from vlcdata.formats.lerobot.reader import LeRobotEpisodes

            lengths = [LeRobotEpisodes(out).length(i) for i in range(max(order) + 1)]
            rs, rn = bench_real(venv, out, order, lengths, seed, "decode")
            real = f"{1000 * rs / (rn * SAMPLE_FRAMES):.2f}"
        print(f"{codec:9s} {gop:3d}  {size:5.2f}  {enc:8.2f}  {1000 * s / (n * SAMPLE_FRAMES):13.2f}  {real:>13s}",
              flush=True)
        shutil.rmtree(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--venv", default=os.environ.get("VLC_LEROBOT_VENV", "/tmp/lrenv/venv"))
    ap.add_argument("--wds", default=None, help="reuse this WebDataset directory instead of generating one")
    ap.add_argument("--episodes-per-task", type=int, default=8, help="successes and failures each, per task")
    ap.add_argument("--passes", type=int, default=3, help="passes over the episodes per measurement")
    ap.add_argument("--codecs", action="store_true", help="also compare video codecs / GOP sizes")
    ap.add_argument("--full", action="store_true", help="more episodes (5 tasks x 40+40) and passes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.full:
        args.episodes_per_task, args.passes = 40, 5
    venv = Path(args.venv)
    if not (venv / "bin/python").is_file():
        sys.exit(f"no real-reader venv at {venv}: build it with bash /work/shared/tools/lerobot-reader-venv.sh {venv}")
    work = Path(tempfile.mkdtemp(prefix="vlc-loader-bench-"))
    try:
        if args.wds:
            wds = Path(args.wds)
        else:
            wds = work / "wds"
            n = args.episodes_per_task
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "vlcdata.cli", "generate", "metaworld", "--tasks", TASKS,
                            "--successes", str(n), "--failures", str(n), "--episodes-per-unit", "8",
                            "--seed", str(args.seed), "--out", str(wds), "--quiet"], check=True, cwd=ROOT)
            print(f"generated Meta-World WebDataset: {time.perf_counter() - t0:.1f} s")
        lr = work / "lerobot"
        print(f"wrote the LeRobot copy in {to_lerobot(wds, lr):.1f} s")
        from vlcdata.formats.lerobot.reader import LeRobotEpisodes

        eps = LeRobotEpisodes(lr)
        lengths = [eps.length(i) for i in range(len(eps))]
        rng = np.random.default_rng(args.seed)
        order = [int(i) for _ in range(args.passes) for i in rng.permutation(len(eps))]
        print(f"{len(eps)} episodes x {lengths[0]} stored frames, {eps.meta(0)['height']}x{eps.meta(0)['width']}; "
              f"{len(order)} samples of {SAMPLE_FRAMES} frames per measurement")

        results = {}
        s, n = bench_lerobot_ours(lr, order, args.seed)
        results["ours LeRobot (LeRobotEpisodes)"] = n / s
        s, n = bench_webdataset(wds, args.passes, args.seed)
        results["ours WebDataset (iter_stored)"] = n / s
        s, n = bench_real(venv, lr, order, lengths, args.seed, "decode")
        results["real reader decode_video_frames"] = n / s
        s, n = bench_real(venv, lr, order, lengths, args.seed, "getitem")
        results["real reader dataset[i] x12"] = n / s
        print()
        for name, rate in results.items():
            print(f"{name:34s} {rate:8.1f} samples/s  ({1000 / (rate * SAMPLE_FRAMES):.2f} ms/frame)")
        ours = results["ours LeRobot (LeRobotEpisodes)"]
        base = results["real reader decode_video_frames"]
        print(f"\nours-LeRobot / ours-WebDataset: {ours / results['ours WebDataset (iter_stored)']:.2f}")
        print(f"ours-WebDataset / real reader:  {results['ours WebDataset (iter_stored)'] / base:.2f}")
        print(f"ours-LeRobot / real reader dataset[i] x12: {ours / results['real reader dataset[i] x12']:.2f}")
        if args.codecs:
            codec_table(wds, work, venv, order, args.seed)
        print(f"ratio: {ours / base:.3f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
