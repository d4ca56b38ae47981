"""The critic's training loop: one process or torchrun/DDP, streaming data, resume, validation.

The pieces live beside it: settings (train_config), processes (distributed), loss (objective), optimiser and
schedule (optim), the run directory and checkpoints (rundir).
"""

from __future__ import annotations

import json
import math
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors.torch import load_file
from torch import nn
from tqdm import tqdm

from vlcdata.core.errors import UserError
from vlcmodel import losses
from vlcmodel.batching import BatchSettings
from vlcmodel.checkpoint import build_critic, load_critic
from vlcmodel.data import DeviceInputs, LeRobotStream, ShardStream, StreamSettings, expand_shards, make_loader
from vlcmodel.distributed import replica_difference, setup_distributed
from vlcmodel.features import FeatureCritic, FeatureStream, critic_for_features, read_manifest
from vlcmodel.objective import Objective
from vlcmodel.optim import load_optimizer, lr_factor, param_groups
from vlcmodel.rundir import (
    OPT_FILE,
    STATE_FILE,
    append_metrics,
    checkpoint_dirs,
    save_best,
    save_checkpoint,
    trim_metrics,
)
from vlcmodel.train_config import TrainConfig
from vlcmodel.validation import collapse_warning, validate

__all__ = ["TrainConfig", "train"]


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
    if cfg.features:  # stored frame features (vlcmodel embed): same order, positions and batches as the shards'
        stream = FeatureStream(cfg.features, settings, cfg.batch_size, shuffle_buffer=cfg.shuffle_buffer,
                               start_batches=start_batches, batching=batching)
        if len(stream.units) < world:
            raise UserError(f"{len(stream.units)} feature units for {world} processes: every process needs one")
        return stream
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
    if cfg.features:
        return max(0, min(cfg.workers, len(read_manifest(cfg.features)["units"]) // max(1, world)))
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
        if cfg.features:  # the encoder's frozen image tower, fresh temporal and text sides
            critic = critic_for_features(cfg.features, cfg.text_tower, cfg.seed, overrides).train()
        else:
            critic = build_critic(cfg.clip, text_tower=cfg.text_tower, seed=cfg.seed, **overrides).train()
    torch.manual_seed(cfg.seed + d.rank)
    critic.to(d.device)
    frame_side = FeatureCritic(critic) if cfg.features else critic  # features: the image tower is skipped
    objective = Objective(frame_side, cfg.objective, cfg.alpha, cfg.ranking).to(d.device)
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
        trim_metrics(metrics_path, start)
    keys_file = open(out / f"keys-rank{d.rank}.txt", "a") if cfg.log_keys else None  # noqa: SIM115
    stop = min(cfg.steps, cfg.stop_at or cfg.steps)
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", disable=cfg.quiet or not d.main,
               dynamic_ncols=True)
    last: dict[str, Any] = {}
    t0, seen = time.perf_counter(), 0
    trained_before = float(state.get("train_seconds", 0.0))  # wall time of the steps before a resume
    step = start
    it = iter(loader)
    to_inputs = DeviceInputs(d.device)  # augments + normalises pixels (or passes features) on the device
    while step < stop:
        batch = next(it)
        if keys_file:
            keys_file.write("\n".join(batch["key"]) + "\n")
        factor = lr_factor(step, cfg.warmup, cfg.steps)
        objective.alpha = cfg.alpha * (min(1.0, step / cfg.alpha_warmup) if cfg.alpha_warmup > 0 else 1.0)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * factor
        with autocast():
            res = model(to_inputs(batch), batch["mask"].to(d.device),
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
                append_metrics(metrics_path, last)
            bar.set_postfix(loss=f"{last['loss']:.3f}", samples_per_s=f"{rate:.1f}")
        bar.update(1)
        if val_loader is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            if d.main:
                vm = validate(critic, val_loader(), d.device, cfg.val_limit, autocast)
                if vm:
                    append_metrics(metrics_path, {"step": step, **vm})
                    last.update(vm)
                    warning = collapse_warning(vm, step)
                    if warning:
                        tqdm.write(warning, file=sys.stderr)
                    if "val_v2t_ce" in vm and (state.get("best") is None or vm["val_v2t_ce"] < state["best"]):
                        state["best"] = vm["val_v2t_ce"]
                        save_best(out, critic, step, vm)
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
            append_metrics(metrics_path, {"step": step, "replica_max_abs_diff": last["replica_max_abs_diff"]})
    if keys_file:
        keys_file.close()
    if val_loader is None and d.main and step == cfg.steps:
        save_best(out, critic, step, {})  # no validation: the final critic is the one to use
    d.barrier()
    return last
