"""The critic's trainer: one process or torchrun/DDP, streaming data, safetensors checkpoints, resume, validation.

Layout of `--out`:
  checkpoints/step-NNNNNNN/  critic/ (a loadable critic), optimizer.safetensors, trainer_state.json
  best/                      the critic with the lowest validation video->text cross-entropy
  metrics.jsonl              one line per logged step and per validation
  keys-rankR.txt             (--log-keys) the training samples each rank read, in order
Nothing is pickled: tensors go to safetensors, everything else to JSON.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from vlcdata.errors import UserError
from vlcdata.fsutil import atomic_write_bytes
from vlcmodel import losses
from vlcmodel.checkpoint import build_critic, load_critic, replace_dir, write_critic_files
from vlcmodel.data import LeRobotStream, ShardStream, StreamSettings, expand_shards, make_loader
from vlcmodel.metrics import auroc
from vlcmodel.model import VideoLanguageCritic
from vlcmodel.preprocess import pixels_from_uint8

CKPT_DIR = "checkpoints"
STATE_FILE = "trainer_state.json"
OPT_FILE = "optimizer.safetensors"


@dataclass
class TrainConfig:
    out: str
    shards: str | None = None
    val_shards: str | None = None
    lerobot: str | None = None
    lerobot_camera: str | None = None
    clip: str = "tiny"
    text_tower: str | None = None
    image_size: int | None = None
    objective: str = "vlc"  # "vlc" (contrastive + sequential ranking) or "lorel"
    alpha: float = 33.0
    steps: int = 1000
    batch_size: int = 16
    lr: float = 1e-4
    clip_lr_mult: float = 1e-3
    weight_decay: float = 0.2
    warmup: int = 100
    grad_clip: float = 1.0
    workers: int = 2
    shuffle_buffer: int = 256
    augment: bool = True
    seed: int = 0
    save_every: int = 500
    val_every: int = 500
    val_limit: int | None = None
    log_every: int = 10
    keep: int = 2
    resume: bool = False
    log_keys: bool = False
    quiet: bool = False
    stop_at: int | None = None  # stop after this step as if interrupted (the schedule still spans `steps`)
    model_overrides: dict[str, Any] = field(default_factory=dict)


# -- distributed set-up ---------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


def setup_distributed() -> Dist:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK: nccl on GPU, gloo on CPU; else one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world <= 1:
        return Dist(device=torch.device("cuda" if cuda else "cpu"))
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return Dist(rank, world, local, torch.device(f"cuda:{local}" if cuda else "cpu"))


# -- objective ------------------------------------------------------------------------------------
def caption_targets(captions: list[str | None], success: Tensor) -> tuple[list[str], Tensor]:
    """Unique captions of captioned successes, and each video's caption index (-1: a negative-only video)."""
    unique: dict[str, int] = {}
    positive = []
    for cap, ok in zip(captions, success.tolist(), strict=True):
        if cap is not None and ok:
            positive.append(unique.setdefault(cap, len(unique)))
        else:
            positive.append(-1)
    return list(unique), torch.tensor(positive, dtype=torch.long)


class Objective(nn.Module):
    """critic + loss in one forward (what DDP wraps, so gradient sync sees every parameter)."""

    def __init__(self, critic: VideoLanguageCritic, objective: str, alpha: float) -> None:
        super().__init__()
        if objective not in ("vlc", "lorel"):
            raise UserError(f"unknown --objective {objective!r}; choose vlc or lorel")
        self.critic, self.objective, self.alpha = critic, objective, alpha

    def forward(self, pixels: Tensor, mask: Tensor, captions: list[str | None], success: Tensor) -> dict[str, Tensor]:
        unique, positive = caption_targets(captions, success)
        positive = positive.to(pixels.device)
        text = self.critic.encode_text(unique or [""])  # a dummy caption keeps every parameter in the graph
        frames = self.critic.encode_frames(pixels)
        if not unique:
            scores = self.critic.score_matrix(text, frames, mask)
            return {"loss": scores.sum() * 0.0 + self.critic.logit_scale * 0.0,
                    "ce": scores.sum().detach() * 0.0, "rank": scores.sum().detach() * 0.0}
        if self.objective == "vlc":
            scores = self.critic.score_matrix(text, frames, mask)
            return losses.vlc_loss(scores, self.critic.logit_scale, mask, positive, self.alpha)
        fwd_idx, rev_idx = losses.lorel_pairs(mask)
        take = torch.arange(frames.shape[0], device=frames.device)[:, None]
        fwd, rev = frames[take, fwd_idx], frames[take, rev_idx]
        cross = self.critic.score_matrix(text, fwd)[..., -1]  # [C, V]
        own = text[positive.clamp(min=0)]
        rev_logits = self.critic.score_features(own, rev)[:, -1]
        pos_logits = cross[positive.clamp(min=0), torch.arange(frames.shape[0], device=frames.device)]
        out = losses.lorel_loss(pos_logits, rev_logits, cross, positive)
        out["loss"] = out["loss"] + self.critic.logit_scale * 0.0
        out["rank"] = out["loss"].detach() * 0.0
        return out


# -- optimiser and schedule -----------------------------------------------------------------------
def param_groups(critic: VideoLanguageCritic, cfg: TrainConfig) -> list[dict[str, Any]]:
    """Four groups: (pretrained backbone | new layers) x (weight decay | none for biases, norms, embeddings)."""
    pretrained = critic.pretrained_parameters()
    groups: dict[tuple[bool, bool], list[nn.Parameter]] = {}
    for name, p in critic.named_parameters():
        if not p.requires_grad:
            continue
        no_decay = p.ndim < 2 or "embedding" in name
        groups.setdefault((id(p) in pretrained, no_decay), []).append(p)
    out = []
    for (pre, no_decay), params in sorted(groups.items()):
        lr = cfg.lr * (cfg.clip_lr_mult if pre else 1.0)
        out.append({"params": params, "lr": lr, "base_lr": lr, "weight_decay": 0.0 if no_decay else cfg.weight_decay,
                    "name": f"{'pretrained' if pre else 'new'}/{'no_decay' if no_decay else 'decay'}"})
    return out


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1, then cosine to 0 (a pure function of the step: nothing to pickle)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, state in sd["state"].items():
        for k, v in state.items():
            if isinstance(v, Tensor):
                tensors[f"state.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, t in tensors.items():
        if name.startswith("state."):
            _, pid, k = name.split(".", 2)
            state.setdefault(int(pid), {})[k] = t
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    opt.load_state_dict({"state": state, "param_groups": groups})


# -- checkpoints ----------------------------------------------------------------------------------
def checkpoint_dirs(out: Path) -> list[Path]:
    """Complete checkpoints (trainer_state.json is written last), oldest first."""
    root = out / CKPT_DIR
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob("step-*") if (p / STATE_FILE).is_file())


def save_checkpoint(out: Path, critic: VideoLanguageCritic, opt: torch.optim.Optimizer, state: dict[str, Any],
                    keep: int) -> Path:
    final = out / CKPT_DIR / f"step-{state['step']:07d}"
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=final.parent))
    try:
        (tmp / "critic").mkdir()
        write_critic_files(critic, tmp / "critic", {"step": state["step"], "objective": state["config"]["objective"]})
        tensors, opt_meta = optimizer_tensors(opt)
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                tensors[f"rng.cuda.{i}"] = s
        save_file(tensors, str(tmp / OPT_FILE))
        (tmp / STATE_FILE).write_text(json.dumps({**state, "optimizer": opt_meta}, indent=1, default=float))
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in checkpoint_dirs(out)[:-max(1, keep)]:
        shutil.rmtree(old, ignore_errors=True)
    return final


# -- validation -----------------------------------------------------------------------------------
@torch.no_grad()
def validate(critic: VideoLanguageCritic, loader: Any, device: torch.device, limit: int | None,
             autocast: Any) -> dict[str, float]:
    """Video->text cross-entropy over the validation captions (model selection) and success-vs-failure AUROC.

    Every video's final score is computed against every unique caption; a failure is scored with the
    caption of its task (taken from the successes of that task) for the AUROC.
    """
    was_training = critic.training
    critic.eval()
    feats, masks, captions, success, tasks = [], [], [], [], []
    for batch in loader:
        with autocast():
            feats.append(critic.encode_frames(pixels_from_uint8(batch["frames"].to(device))).float())
        masks.append(batch["mask"].to(device))
        captions += batch["caption"]
        success += batch["success"].tolist()
        tasks += batch["task"]
        if limit and len(captions) >= limit:
            break
    critic.train(was_training)
    if not captions:
        return {}
    frames, mask = torch.cat(feats), torch.cat(masks)
    unique, positive = caption_targets(captions, torch.tensor(success))
    if not unique:
        return {"val_videos": float(len(captions))}
    task_caption = {t: positive_caption for t, positive_caption in
                    ((t, p) for t, p in zip(tasks, positive.tolist(), strict=True) if p >= 0)}
    with autocast():
        text = critic.encode_text(unique).float()
        final = []
        for v0 in range(0, frames.shape[0], 64):
            s = critic.score_matrix(text, frames[v0:v0 + 64], mask[v0:v0 + 64]).float()
            final.append(losses.final_scores(s, mask[v0:v0 + 64]))
    final_scores = torch.cat(final, 1)  # [C, V]
    logits = final_scores * losses.temperature(critic.logit_scale.float())
    vids = torch.nonzero(positive >= 0).squeeze(1).to(device)
    caps = positive.to(device)[vids]
    ce = torch.nn.functional.cross_entropy(logits[:, vids].t(), caps).item()
    acc = (logits[:, vids].argmax(0) == caps).float().mean().item()
    labelled = [(final_scores[task_caption[t], v].item(), ok) for v, (t, ok) in enumerate(zip(tasks, success,
                                                                                              strict=True))
                if t in task_caption]
    metrics = {"val_v2t_ce": ce, "val_v2t_acc": acc, "val_videos": float(len(captions)),
               "val_captions": float(len(unique))}
    scores_, labels = [s for s, _ in labelled], [bool(ok) for _, ok in labelled]
    if any(labels) and not all(labels):
        metrics["val_auroc"] = auroc(np.asarray(scores_), np.asarray(labels))
    return metrics


# -- the loop -------------------------------------------------------------------------------------
def _make_train_stream(cfg: TrainConfig, image_size: int, start_batches: int, world: int) -> Any:
    settings = StreamSettings(image_size=image_size, train=True, augment=cfg.augment, seed=cfg.seed)
    if cfg.lerobot:
        return LeRobotStream(cfg.lerobot, settings, cfg.batch_size, camera=cfg.lerobot_camera,
                             start_batches=start_batches)
    if not cfg.shards:
        raise UserError("give --shards or --lerobot")
    urls = expand_shards(cfg.shards)
    if not urls:
        raise UserError(f"--shards {cfg.shards}: no shard matched")
    if len(urls) < world:
        raise UserError(f"{len(urls)} shards for {world} processes: every process needs at least one shard")
    return ShardStream(urls, settings, cfg.batch_size, shuffle_buffer=cfg.shuffle_buffer, start_batches=start_batches)


def _val_loader(cfg: TrainConfig, image_size: int) -> Any:
    if not cfg.val_shards:
        return None
    urls = expand_shards(cfg.val_shards)
    if not urls:
        raise UserError(f"--val-shards {cfg.val_shards}: no shard matched")
    stream = ShardStream(urls, StreamSettings(image_size=image_size, train=False, seed=cfg.seed), cfg.batch_size,
                         repeat=False, split_nodes=False)
    return lambda: make_loader(stream, min(cfg.workers, len(urls)))


def _workers_for(cfg: TrainConfig, world: int) -> int:
    """Every DataLoader worker needs a shard of its own (else batches would stop coming round-robin)."""
    if cfg.lerobot or cfg.workers <= 0:
        return max(0, cfg.workers)
    per_rank = len(expand_shards(cfg.shards or "")) // max(1, world)
    return max(0, min(cfg.workers, per_rank))


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) training; returns the last metrics. Call under torchrun for DDP."""
    d = setup_distributed()
    out = Path(cfg.out)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    d.barrier()
    existing = checkpoint_dirs(out)
    if existing and not cfg.resume:
        raise UserError(f"--out {out} already holds checkpoints; pass --resume to continue or choose a new --out")
    state: dict[str, Any] = {"step": 0, "best": None}
    if cfg.resume and existing:
        ckpt = existing[-1]
        state = json.loads((ckpt / STATE_FILE).read_text())
        critic = load_critic(ckpt / "critic").train()
    else:
        overrides = dict(cfg.model_overrides)
        if cfg.image_size:
            overrides["image_size"] = cfg.image_size
        critic = build_critic(cfg.clip, text_tower=cfg.text_tower, seed=cfg.seed, **overrides).train()
    torch.manual_seed(cfg.seed + d.rank)
    critic.to(d.device)
    objective = Objective(critic, cfg.objective, cfg.alpha).to(d.device)
    model: nn.Module = objective
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(objective, device_ids=[d.local_rank] if d.device.type == "cuda"
                                                    else None)
    opt = torch.optim.AdamW(param_groups(critic, cfg), lr=cfg.lr, betas=(0.9, 0.98), eps=1e-6)
    start = int(state["step"])
    if start:
        ckpt = existing[-1]
        tensors = load_file(str(ckpt / OPT_FILE))
        load_optimizer(opt, tensors, state["optimizer"])
        torch.set_rng_state(tensors["rng.torch"])
        if state.get("data", {}).get("world") not in (None, d.world):
            print(f"warning: resumed with {d.world} processes instead of {state['data']['world']}: "
                  "the data stream restarts its position approximately")
    workers = _workers_for(cfg, d.world)
    loader = make_loader(_make_train_stream(cfg, critic.image_size, start, d.world), workers)
    val_loader = _val_loader(cfg, critic.image_size)
    use_bf16 = d.device.type == "cuda"

    def autocast() -> Any:
        return torch.autocast("cuda", dtype=torch.bfloat16) if use_bf16 else nullcontext()

    metrics_path = out / "metrics.jsonl"
    if d.main:
        _trim_metrics(metrics_path, start)
    keys_file = open(out / f"keys-rank{d.rank}.txt", "a") if cfg.log_keys else None  # noqa: SIM115
    stop = min(cfg.steps, cfg.stop_at or cfg.steps)
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", disable=cfg.quiet or not d.main,
               dynamic_ncols=True)
    last: dict[str, Any] = {}
    t0, seen = time.perf_counter(), 0
    step = start
    it = iter(loader)
    while step < stop:
        batch = next(it)
        if keys_file:
            keys_file.write("\n".join(batch["key"]) + "\n")
        factor = lr_factor(step, cfg.warmup, cfg.steps)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * factor
        with autocast():
            res = model(pixels_from_uint8(batch["frames"].to(d.device, non_blocking=True)), batch["mask"].to(d.device),
                        batch["caption"], batch["success"])
        opt.zero_grad(set_to_none=True)
        res["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
        opt.step()
        with torch.no_grad():
            critic.logit_scale.clamp_(max=math.log(losses.MAX_LOGIT_SCALE))
        step += 1
        seen += len(batch["key"]) * d.world
        if step % cfg.log_every == 0 or step == stop:
            vals = torch.stack([res["loss"].detach(), res["ce"], res["rank"]]).float()
            if d.world > 1:
                dist.all_reduce(vals)
                vals /= d.world
            rate = seen / max(time.perf_counter() - t0, 1e-9)
            last = {"step": step, "loss": vals[0].item(), "ce": vals[1].item(), "rank": vals[2].item(),
                    "lr": cfg.lr * factor, "grad_norm": float(grad_norm), "samples_per_s": rate,
                    "temperature": losses.temperature(critic.logit_scale.detach()).item()}
            if d.main:
                _append_metrics(metrics_path, last)
            bar.set_postfix(loss=f"{last['loss']:.3f}", samples_per_s=f"{rate:.1f}")
        bar.update(1)
        if val_loader is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            if d.main:
                vm = validate(critic, val_loader(), d.device, cfg.val_limit, autocast)
                if vm:
                    _append_metrics(metrics_path, {"step": step, **vm})
                    last.update(vm)
                    if "val_v2t_ce" in vm and (state.get("best") is None or vm["val_v2t_ce"] < state["best"]):
                        state["best"] = vm["val_v2t_ce"]
                        _save_best(out, critic, step, vm)
            d.barrier()
        if step % cfg.save_every == 0 or step == cfg.steps or step == stop:
            if d.main:
                state.update(step=step, config=asdict(cfg), data={"batches_per_rank": step, "world": d.world,
                                                                  "workers": workers})
                save_checkpoint(out, critic, opt, state, cfg.keep)
            d.barrier()
    bar.close()
    if d.world > 1:
        last["replica_max_abs_diff"] = replica_difference(critic)
        if d.main:
            _append_metrics(metrics_path, {"step": step, "replica_max_abs_diff": last["replica_max_abs_diff"]})
    if keys_file:
        keys_file.close()
    if val_loader is None and d.main and step == cfg.steps:
        _save_best(out, critic, step, {})  # no validation: the final critic is the one to use
    d.barrier()
    return last


def replica_difference(critic: nn.Module) -> float:
    """Largest |parameter difference| between any rank and rank 0 (0.0 when DDP kept replicas in sync)."""
    worst = torch.zeros((), device=critic.logit_scale.device)
    for p in critic.parameters():
        ref = p.detach().clone()
        dist.broadcast(ref, 0)
        worst = torch.maximum(worst, (p.detach() - ref).abs().max())
    dist.all_reduce(worst, op=dist.ReduceOp.MAX)
    return float(worst)


def _save_best(out: Path, critic: VideoLanguageCritic, step: int, metrics: dict[str, float]) -> None:
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=out))
    try:
        write_critic_files(critic, tmp, {"step": step, "metrics": metrics})
        replace_dir(tmp, out / "best")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _append_metrics(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(row, sort_keys=True) + "\n")


def _trim_metrics(path: Path, step: int) -> None:
    """On resume, drop rows logged after the checkpoint (they will be logged again)."""
    if not path.is_file():
        return
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    atomic_write_bytes(path, "".join(r + "\n" for r in rows).encode())
