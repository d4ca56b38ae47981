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
import sys
import tempfile
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from vlcdata.errors import UserError
from vlcdata.fsutil import atomic_write_bytes
from vlcmodel import losses
from vlcmodel.batching import BatchSettings
from vlcmodel.checkpoint import build_critic, load_critic, replace_dir, write_critic_files
from vlcmodel.data import LeRobotStream, ShardStream, StreamSettings, expand_shards, make_loader
from vlcmodel.model import VideoLanguageCritic
from vlcmodel.preprocess import pixels_from_uint8
from vlcmodel.validation import caption_targets, collapse_warning, validate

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
    alpha_warmup: int = 0  # ranking weight ramps linearly from 0 to alpha over these first steps
    ranking: str = "absolute"  # "absolute": the paper's term on S; "relative": on S minus the batch's mean (losses)
    steps: int = 1000
    batch_size: int = 16
    lr: float = 1e-4
    clip_lr_mult: float = 1e-3
    weight_decay: float = 0.2
    warmup: int = 100
    grad_clip: float = 1.0
    workers: int = 2
    threads: int | None = None  # torch CPU threads of each training process (None: torch's default)
    shuffle_buffer: int = 256
    batch_sampler: str = "grouped"  # "grouped": G tasks x (S successes + F failures); "random" (vlcmodel.batching)
    group_successes: int = 2
    group_failures: int = 2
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
class Objective(nn.Module):
    """critic + loss in one forward (what DDP wraps, so gradient sync sees every parameter)."""

    def __init__(self, critic: VideoLanguageCritic, objective: str, alpha: float, ranking: str = "absolute") -> None:
        super().__init__()
        if objective not in ("vlc", "lorel"):
            raise UserError(f"unknown --objective {objective!r}; choose vlc or lorel")
        if ranking not in losses.RANKINGS:
            raise UserError(f"unknown --ranking {ranking!r}; choose {' or '.join(losses.RANKINGS)}")
        self.critic, self.objective, self.alpha, self.ranking = critic, objective, alpha, ranking

    def forward(self, pixels: Tensor, mask: Tensor, captions: list[str | None], success: Tensor) -> dict[str, Tensor]:
        unique, positive = caption_targets(captions, success)
        positive = positive.to(pixels.device)
        text = self.critic.encode_text(unique or [""])  # a dummy caption keeps every parameter in the graph
        if self.objective == "lorel":
            return self._lorel(pixels, mask, text, positive, bool(unique))
        scores = self.critic.score_matrix(text, self.critic.encode_frames(pixels), mask)
        if not unique:
            return _zero_loss(scores.sum() + self.critic.logit_scale)
        return losses.vlc_loss(scores, self.critic.logit_scale, mask, positive, self.alpha, self.ranking)

    def _lorel(self, pixels: Tensor, mask: Tensor, text: Tensor, positive: Tensor,
               captioned: bool) -> dict[str, Tensor]:
        """LOReL: only the first and last valid frames are encoded (2-frame conditioning, and 6x less vision work)."""
        fwd_idx, _ = losses.lorel_pairs(mask)
        take = torch.arange(pixels.shape[0], device=pixels.device)[:, None]
        fwd = self.critic.encode_frames(pixels[take, fwd_idx])  # [V, 2, D]
        rev = fwd.flip(1)
        cross = self.critic.score_matrix(text, fwd)[..., -1]  # [C, V]
        if not captioned:
            return _zero_loss(cross.sum() + self.critic.logit_scale)
        own = text[positive.clamp(min=0)]
        rev_logits = self.critic.score_features(own, rev)[:, -1]
        pos_logits = cross[positive.clamp(min=0), torch.arange(pixels.shape[0], device=pixels.device)]
        out = losses.lorel_loss(pos_logits, rev_logits, cross, positive)
        out["loss"] = out["loss"] + self.critic.logit_scale * 0.0
        out["rank"] = out["loss"].detach() * 0.0
        return out


def _zero_loss(anchor: Tensor) -> dict[str, Tensor]:
    """A batch without captioned successes: a zero loss that still reaches every parameter (DDP)."""
    zero = anchor * 0.0
    return {"loss": zero, "ce": zero.detach(), "rank": zero.detach()}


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


# -- the loop -------------------------------------------------------------------------------------
def batch_settings(cfg: TrainConfig) -> BatchSettings:
    try:
        settings = BatchSettings(sampler=cfg.batch_sampler, successes=cfg.group_successes,
                                 failures=cfg.group_failures)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if settings.grouped and settings.successes + settings.failures > cfg.batch_size:
        raise UserError(f"--batch-size {cfg.batch_size} cannot hold a group of {settings.successes} successes + "
                        f"{settings.failures} failures")
    return settings


def _make_train_stream(cfg: TrainConfig, image_size: int, start_batches: int, world: int) -> Any:
    settings = StreamSettings(image_size=image_size, train=True, augment=cfg.augment, seed=cfg.seed)
    batching = batch_settings(cfg)
    if cfg.lerobot:
        return LeRobotStream(cfg.lerobot, settings, cfg.batch_size, camera=cfg.lerobot_camera,
                             start_batches=start_batches, batching=batching)
    if not cfg.shards:
        raise UserError("give --shards or --lerobot")
    urls = expand_shards(cfg.shards)
    if not urls:
        raise UserError(f"--shards {cfg.shards}: no shard matched")
    if len(urls) < world:
        raise UserError(f"{len(urls)} shards for {world} processes: every process needs at least one shard")
    return ShardStream(urls, settings, cfg.batch_size, shuffle_buffer=cfg.shuffle_buffer, start_batches=start_batches,
                       batching=batching)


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
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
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
        if cfg.objective == "lorel":
            overrides.setdefault("frame_conditioning", "first_last")  # LOReL scores (first, current) frame pairs
        if cfg.image_size:
            overrides["image_size"] = cfg.image_size
        critic = build_critic(cfg.clip, text_tower=cfg.text_tower, seed=cfg.seed, **overrides).train()
    torch.manual_seed(cfg.seed + d.rank)
    critic.to(d.device)
    objective = Objective(critic, cfg.objective, cfg.alpha, cfg.ranking).to(d.device)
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
    trained_before = float(state.get("train_seconds", 0.0))  # wall time of the steps before a resume
    step = start
    it = iter(loader)
    while step < stop:
        batch = next(it)
        if keys_file:
            keys_file.write("\n".join(batch["key"]) + "\n")
        factor = lr_factor(step, cfg.warmup, cfg.steps)
        objective.alpha = cfg.alpha * (min(1.0, step / cfg.alpha_warmup) if cfg.alpha_warmup > 0 else 1.0)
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
                    "train_seconds": trained_before + time.perf_counter() - t0,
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
                    warning = collapse_warning(vm, step)
                    if warning:
                        tqdm.write(warning, file=sys.stderr)
                    if "val_v2t_ce" in vm and (state.get("best") is None or vm["val_v2t_ce"] < state["best"]):
                        state["best"] = vm["val_v2t_ce"]
                        _save_best(out, critic, step, vm)
            d.barrier()
        if step % cfg.save_every == 0 or step == cfg.steps or step == stop:
            if d.main:
                state.update(step=step, config=asdict(cfg), train_seconds=trained_before + time.perf_counter() - t0,
                             data={"batches_per_rank": step, "world": d.world, "workers": workers})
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
