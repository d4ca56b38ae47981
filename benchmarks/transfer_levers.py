"""Transfer to unseen tasks (issue 22): the caption diagnosis and the scoring of many critics on identical videos.

    python benchmarks/transfer_levers.py neighbours
        each MW10 caption's nearest MW40 captions in MiniLM's space (mean-pooled, cosine)
    python benchmarks/transfer_levers.py render --tasks mw10 --inits 10 --seed 1 --resolution 64 --out v.npz
        the rank evaluation's videos (`vlcmodel eval rank`'s, rendered once: rendering is most of its cost)
    python benchmarks/transfer_levers.py score --videos v.npz --shards 'mw10/test-*.tar' --critic A --critic B
        per critic: 1-of-6 on those videos (what `eval rank --resolution 64 --seed 1` gives; critics sharing a
        frozen tower are encoded once), offline AUROC on the shards, and the neighbour test: the AUROC when each
        MW10 video is scored with its nearest MW40 caption instead of its own; the motion rule and chance beside

A critic whose MW10 scores are the same with its own caption and with the nearest MW40 one has not read the new
caption: it scores the task it learned whose caption sits closest.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vlcdata.sim import metaworld as mw  # noqa: E402


def minilm_embeddings(captions: list[str]) -> np.ndarray:
    """Unit-norm mean-pooled MiniLM embeddings (how sentence-transformers' all-MiniLM-L6-v2 compares sentences)."""
    from transformers import AutoModel, AutoTokenizer

    from vlcmodel.model.text import minilm_dir

    tok, model = AutoTokenizer.from_pretrained(str(minilm_dir())), AutoModel.from_pretrained(str(minilm_dir()))
    with torch.no_grad():
        t = tok(captions, padding=True, return_tensors="pt")
        h = model(**t).last_hidden_state
        m = t["attention_mask"].unsqueeze(-1).float()
        e = (h * m).sum(1) / m.sum(1)
    return torch.nn.functional.normalize(e, dim=-1).numpy()


def neighbours(k: int = 3) -> dict[str, list[tuple[str, float]]]:
    """MW10 task -> its k nearest MW40 tasks with cosine similarity of their captions."""
    catalog = mw.task_catalog()
    test, train = catalog["splits"]["mw10"], catalog["splits"]["mw40"]
    emb = minilm_embeddings([mw.caption(t) for t in test + train])
    sims = emb[: len(test)] @ emb[len(test):].T
    return {t: [(train[j], float(sims[i, j])) for j in np.argsort(-sims[i])[:k]] for i, t in enumerate(test)}


def cmd_neighbours(args: argparse.Namespace) -> None:
    rows = neighbours(args.k)
    print("| MW10 caption | nearest MW40 captions (cosine) |\n|---|---|")
    for task, near in rows.items():
        cells = "; ".join(f"{mw.caption(t)} ({s:.2f})" for t, s in near)
        print(f"| {mw.caption(task)} | {cells} |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


def cmd_render(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from vlcmodel.eval.envs import resolve_tasks
    from vlcmodel.eval.rank import column_videos, columns_for

    cols = columns_for(resolve_tasks(args.tasks))
    arrays: dict[str, np.ndarray] = {}
    bar = tqdm(total=len(cols) * args.inits, desc="render", unit="init")
    for c, col in enumerate(cols):
        for i, item in enumerate(column_videos(col, inits=args.inits, resolution=args.resolution, frames=12,
                                               seed=args.seed, progress=bar)):
            if item is not None:
                arrays[f"{c}/{i}/videos"], arrays[f"{c}/{i}/mask"] = np.stack(item[0]), item[1]
    bar.close()
    meta = {"tasks": args.tasks, "inits": args.inits, "seed": args.seed, "resolution": args.resolution,
            "columns": [[col.task, col.mode] for col in cols]}
    tmp = Path(args.out + ".tmp.npz")
    np.savez_compressed(tmp, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    tmp.replace(args.out)


def load_videos(path: str, max_inits: int | None = None) -> tuple[list, list]:
    from vlcmodel.eval.rank import Column

    z = np.load(path)
    meta = json.loads(bytes(z["meta"]).decode())
    cols = [Column(t, m) for t, m in meta["columns"]]
    per_col = []
    for c in range(len(cols)):
        items = []
        for i in range(min(meta["inits"], max_inits or meta["inits"])):
            key = f"{c}/{i}/videos"
            items.append((list(z[key]), z[f"{c}/{i}/mask"]) if key in z else None)
        per_col.append(items)
    return cols, per_col


@torch.inference_mode()
def neighbour_auroc(critic, videos: list[dict], near: dict[str, list[tuple[str, float]]]) -> dict[str, float | None]:
    """AUROC of the MW10 test episodes scored with their own caption and with their nearest MW40 task's caption,
    and the correlation of the two scores over the episodes."""
    from vlcmodel.train.losses import final_scores
    from vlcmodel.train.metrics import auroc

    kept = [v for v in videos if v["task"] in near]
    if not kept:  # episodes of training tasks (e.g. MW40 val shards): no held-out caption to swap
        return {}
    feats = torch.stack([v["features"] for v in kept])
    masks = torch.stack([v["mask"] for v in kept])
    out = {}
    for which in ("own", "nearest"):
        caps = [mw.caption(v["task"]) if which == "own" else mw.caption(near[v["task"]][0][0]) for v in kept]
        text = critic.encode_text(caps)
        per_time = critic.score_features(text, feats, masks).float().cpu()
        out[which] = final_scores(per_time[None], masks.cpu())[0].numpy()
    labels = np.array([v["success"] for v in kept])
    if labels.all() or not labels.any():
        return {}
    return {"auroc_own": auroc(out["own"], labels), "auroc_nearest": auroc(out["nearest"], labels),
            "corr_own_nearest": float(np.corrcoef(out["own"], out["nearest"])[0, 1])}


class StoredSide:
    """A critic's frame side cut at what `vlcmodel embed` stores (a pretrained tower's own feature): critics that
    share a frozen tower are scored from one encoding of the videos, their projections applied afterwards."""

    def __init__(self, critic) -> None:
        self.critic, self.config, self.image_size, self.device = critic, critic.config, critic.image_size, critic.device

    @torch.inference_mode()
    def encode_frames(self, pixels: torch.Tensor) -> torch.Tensor:
        from vlcmodel.model.backbones import stored_features

        b, t = pixels.shape[:2]
        return stored_features(self.critic.vision, pixels.reshape(b * t, *pixels.shape[2:])).reshape(b, t, -1)


@torch.inference_mode()
def encode_rank(side, cols, per_col) -> list[list]:
    """Per column and init: (stored features [6, n, F], motion scores [6], mask) or None."""
    from vlcmodel.eval.baselines import motion_score
    from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8

    out = []
    for items in per_col:
        rows = []
        for item in items:
            if item is None:
                rows.append(None)
                continue
            videos = [resize_crop_uint8(v, side.image_size) for v in item[0]]
            pixels = torch.stack([pixels_from_uint8(torch.from_numpy(v)) for v in videos])
            rows.append((side.encode_frames(pixels), np.array([motion_score(v, item[1]) for v in videos]), item[1]))
        out.append(rows)
    return out


@torch.inference_mode()
def rank_rows(critic, cols, encoded) -> tuple[list, list]:
    """`eval rank`'s rows of the critic and the motion rule, from stored features (as `rank._final_scores`)."""
    from vlcmodel.model.backbones import project_stored

    rows, motion = [], []
    for col, items in zip(cols, encoded, strict=True):
        caption = mw.caption(col.task)
        used = skipped = hit = hit_m = 0
        for item in items:
            if item is None:
                skipped += 1
                continue
            stored, mscore, mask = item
            feats = project_stored(critic.vision, stored)
            text = critic.encode_text([caption]).expand(len(feats), -1)
            valid = torch.from_numpy(mask)[None].expand(len(feats), -1)
            sc = critic.score_features(text, feats, valid)[:, int(mask.sum()) - 1].float().numpy()
            used += 1
            hit += int(sc[0] > sc[1:].max())
            hit_m += int(mscore[0] > mscore[1:].max())
        rows.append({"label": col.label, "inits": used, "skipped": skipped, "accuracy": hit / used if used else None})
        motion.append({"label": col.label, "accuracy": hit_m / used if used else None})
    return rows, motion


def tower_digest(critic) -> str:
    """sha256 of the pretrained part of the frame encoder (critics that share a frozen tower share it)."""
    import hashlib

    from vlcmodel.model.backbones import pretrained_part

    h = hashlib.sha256()
    for name, t in pretrained_part(critic.vision).state_dict().items():
        h.update(name.encode())
        h.update(t.detach().float().contiguous().numpy().tobytes())
    return h.hexdigest()


def stored_encodings(critic, cols, per_col, args: argparse.Namespace, tag: str) -> tuple:
    """(rank encodings, test episodes with stored features) of a tower, kept in --cache-dir as tensors only
    (torch.load with weights_only=True reads them back)."""
    from vlcmodel.eval.offline import encode_episodes
    from vlcmodel.reward.score import iter_shard_episodes

    path = Path(args.cache_dir) / f"stored-{tag}-{args.max_inits or 'all'}.pt" if args.cache_dir else None
    if path is not None and path.is_file():
        doc = torch.load(path, weights_only=True)
        rank = [[None if x is None else (x[0], x[1].numpy(), x[2].numpy()) for x in col] for col in doc["rank"]]
        return rank, doc["episodes"]
    side = StoredSide(critic)
    episodes = encode_episodes(side, iter_shard_episodes(args.shards)) if args.shards else []
    rank = encode_rank(side, cols, per_col)
    if path is not None:
        flat = [[None if x is None else (x[0], torch.from_numpy(x[1]), torch.from_numpy(x[2])) for x in col]
                for col in rank]
        torch.save({"rank": flat, "episodes": episodes}, path)
    return rank, episodes


def cmd_score(args: argparse.Namespace) -> None:
    from vlcmodel.eval.offline import offline_metrics
    from vlcmodel.eval.rank import mean_accuracy
    from vlcmodel.model.backbones import project_stored
    from vlcmodel.model.checkpoint import load_critic

    torch.set_num_threads(args.threads)
    cols, per_col = load_videos(args.videos, args.max_inits)
    near = neighbours(1)
    results = json.loads(Path(args.out).read_text()) if args.out and Path(args.out).is_file() else {}
    cache: dict[str, tuple] = {}  # tower digest + size -> (rank encodings, offline episodes with stored features)
    for path in args.critic:
        critic = load_critic(path).eval()
        key = f"{tower_digest(critic)}-{critic.image_size}"
        if key not in cache:
            cache[key] = stored_encodings(critic, cols, per_col, args, key[:16])
        encoded, episodes = cache[key]
        rows, motion = rank_rows(critic, cols, encoded)
        entry = {"rank_mw10": mean_accuracy(rows), "rank_motion": mean_accuracy(motion), "rank_chance": 1 / 6,
                 "rank_rows": {r["label"]: r["accuracy"] for r in rows}}
        if episodes:
            with torch.inference_mode():
                videos = [{**e, "features": project_stored(critic.vision, e["features"])} for e in episodes]
            off = offline_metrics(critic, videos)
            entry.update({"auroc_mw10": off["auroc"], "auroc_motion": off["baselines"]["motion"]["auroc"],
                          "group_mw10": off["group_accuracy"],
                          "group_motion": off["baselines"]["motion"]["group_accuracy"],
                          "per_task_auroc": {t: e["auroc"] for t, e in off["per_task"].items()},
                          **neighbour_auroc(critic, videos, near)})
        results[path] = entry
        print(json.dumps({path: {k: v for k, v in entry.items() if k not in ("rank_rows", "per_task_auroc")}}),
              flush=True)
        if args.out:
            Path(args.out).write_text(json.dumps(results, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("neighbours")
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--out")
    p = sub.add_parser("render")
    p.add_argument("--tasks", default="mw10")
    p.add_argument("--inits", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--out", required=True)
    p = sub.add_parser("score")
    p.add_argument("--videos", required=True)
    p.add_argument("--shards")
    p.add_argument("--critic", action="append", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache-dir", help="keep each tower's stored features of the videos here, for later calls")
    p.add_argument("--max-inits", type=int, help="score only the first N inits of each column (a quick check)")
    p.add_argument("--out")
    args = ap.parse_args()
    {"neighbours": cmd_neighbours, "render": cmd_render, "score": cmd_score}[args.cmd](args)


if __name__ == "__main__":
    main()
