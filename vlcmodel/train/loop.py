"""The critic's training loop: one process or torchrun/DDP, streaming data, resume, validation.

The pieces live beside it: settings (config), processes (distributed), loss (objective), optimiser and
schedule (optim), the run directory and checkpoints (rundir). The data comes from `vlcmodel.data.streams`, which
asks each format's registry entry for its training episodes.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from vlcdata.core.errors import UserError
from vlcdata.formats.webdataset.training import expand_shards
from vlcmodel.data.augment import DeviceInputs
from vlcmodel.data.batching import BatchSettings
from vlcmodel.data.streams import StreamSettings, TrainingStream, make_loader, training_episodes, training_stream
from vlcmodel.model.checkpoint import build_critic
from vlcmodel.model.critic import FUSIONS
from vlcmodel.model.device import autocast_for, resolve_precision
from vlcmodel.train import losses
from vlcmodel.train.bad_samples import BadSamples, next_batch
from vlcmodel.train.config import TrainConfig, changed_settings
from vlcmodel.train.data_check import ContrastCheck
from vlcmodel.train.distributed import Dist, gather_objects, replica_difference, setup_distributed
from vlcmodel.train.feature_critic import FeatureCritic, critic_for_features
from vlcmodel.train.objective import Objective
from vlcmodel.train.optim import load_optimizer, lr_factor, param_groups
from vlcmodel.train.paraphrase import load_paraphrases, paraphrase
from vlcmodel.train.rewind import rewind_batch
from vlcmodel.train.rundir import (
    METRICS_FILE,
    append_metrics,
    checkpoint_dirs,
    load_checkpoint,
    open_run,
    save_best,
    save_checkpoint,
    trim_metrics,
)
from vlcmodel.train.validation import collapse_warning, encode_validation, merge_encoded, validation_metrics

__all__ = ["TrainConfig", "train"]

DATA_OPTIONS = ("features", "lerobot", "shards")  # one dataset, by kind of `vlcmodel.data.streams` (the first given)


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


def _shard_urls(option: str, spec: str) -> list[str]:
    """The shards of a spec; a local path (a literal name, not a glob) that is not a file is one error line."""
    urls = expand_shards(spec)
    if not urls:
        raise UserError(f"{option} {spec}: no shard matched")
    for url in urls:
        if "://" not in url and not url.startswith("pipe:") and not Path(url).expanduser().is_file():
            raise UserError(f"{option}: {url} is not a file")
    return urls


def _train_episodes(cfg: TrainConfig, world: int) -> Any:
    """The one dataset's training episodes, as its format registers them (None for a --mixture)."""
    if cfg.mixture:
        return None
    kind = next((k for k in DATA_OPTIONS if getattr(cfg, k)), None)
    if kind is None:
        raise UserError("give --shards, --lerobot or --features")
    source = _shard_urls("--shards", cfg.shards) if kind == "shards" else getattr(cfg, kind)
    episodes = training_episodes(kind, source, train=True, seed=cfg.seed, shuffle_buffer=cfg.shuffle_buffer,
                                 camera=cfg.lerobot_camera)
    episodes.check_world(world)
    return episodes


def _make_train_stream(cfg: TrainConfig, episodes: Any, image_size: int, start_batches: int) -> Any:
    settings = StreamSettings(image_size=image_size, train=True, augment=cfg.augment, seed=cfg.seed)
    batching = batch_settings(cfg)
    if cfg.mixture:  # weighted datasets (vlcmodel.data.mixture): every batch from one of them
        from vlcmodel.data.mixture import MixtureStream, parse_mixture

        return MixtureStream(parse_mixture(cfg.mixture), settings, cfg.batch_size, shuffle_buffer=cfg.shuffle_buffer,
                             start_batches=start_batches, batching=batching)
    return TrainingStream(episodes, settings, cfg.batch_size, start_batches=start_batches, batching=batching)


def _val_loader(cfg: TrainConfig, image_size: int, world: int) -> tuple[Any, bool]:
    """(a factory of this rank's validation loader, whether the ranks split the shards between them).

    With at least as many shards as processes each rank validates its own shards; with fewer, every rank
    reads them all and encodes every world-th batch (`_strided`)."""
    if not cfg.val_shards:
        return None, False
    urls = _shard_urls("--val-shards", cfg.val_shards)
    split = world > 1 and len(urls) >= world
    stream = training_stream("shards", urls, StreamSettings(image_size=image_size, train=False, seed=cfg.seed),
                             cfg.batch_size, repeat=False, split_nodes=split)
    per_rank = len(urls) // world if split else len(urls)
    workers = min(_auto_workers(world) if cfg.workers is None else cfg.workers, per_rank)
    return (lambda: make_loader(stream, workers)), split


def _strided(loader: Any, rank: int, world: int) -> Any:
    for i, batch in enumerate(loader):
        if i % world == rank:
            yield batch


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _auto_workers(world: int) -> int:
    """The cores left to each process of this node after its own main thread (at most 8 each)."""
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    return max(0, min(8, available_cores() // max(1, local_world) - 1))


def _workers_for(cfg: TrainConfig, episodes: Any, world: int) -> int:
    """--workers, or (None) `_auto_workers`; every DataLoader worker needs a shard of its own (else batches would
    stop coming round-robin), so never more workers than this rank's shards (or feature units); a --mixture's
    stream runs in the training process."""
    wanted = _auto_workers(world) if cfg.workers is None else cfg.workers
    if wanted <= 0 or (episodes is not None and episodes.units is None):  # random access (LeRobot)
        return max(0, wanted)
    units = 0 if episodes is None else episodes.units
    return max(0, min(wanted, units // max(1, world)))


def _rng_states(d: Dist) -> dict[str, torch.Tensor]:
    """Every rank's generator states (CPU, and CUDA where it trains on CUDA), gathered for rank 0 to save."""
    mine = (torch.get_rng_state(), torch.cuda.get_rng_state(d.device) if d.device.type == "cuda" else None)
    out: dict[str, torch.Tensor] = {}
    for r, (cpu, cuda) in enumerate(gather_objects(mine, d.world)):
        out[f"rng.rank{r}.torch"] = cpu
        if cuda is not None:
            out[f"rng.rank{r}.cuda"] = cuda
    return out


def _make_optimizer(critic: nn.Module, cfg: TrainConfig, device: torch.device) -> torch.optim.Optimizer:
    """AdamW, fused (one kernel for all parameters) where the parameters live on CUDA."""
    fused = {"fused": True} if device.type == "cuda" else {}
    return torch.optim.AdamW(param_groups(critic, cfg), lr=cfg.lr, betas=(0.9, 0.98), eps=1e-6, **fused)


def _validate(critic: nn.Module, cfg: TrainConfig, val_loader: Any, split: bool, d: Dist,
              autocast: Any) -> dict[str, float]:
    """Every rank encodes its share of the validation videos; rank 0 merges them and computes the metrics (the
    others go on to the next collective, which waits only for that: the scoring of cached features)."""
    loader = val_loader() if split or d.world == 1 else _strided(val_loader(), d.rank, d.world)
    limit = -(-cfg.val_limit // d.world) if cfg.val_limit and d.world > 1 else cfg.val_limit
    t0 = time.perf_counter()
    encoded = encode_validation(critic, loader, d.device, limit, autocast)
    parts = gather_objects(encoded, d.world)
    if not d.main:
        return {}
    t1 = time.perf_counter()
    metrics = validation_metrics(critic, merge_encoded(parts, cfg.val_limit), d.device, autocast)
    if metrics:  # val_metrics_seconds: what the other ranks wait for (with the saving of best/)
        metrics.update(val_encode_seconds=t1 - t0, val_metrics_seconds=time.perf_counter() - t1)
    return metrics


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) training; returns the last metrics. Call under torchrun for DDP."""
    d = setup_distributed(cfg.device)
    try:
        return _locked_run(cfg, d)
    finally:
        d.shutdown()


def _locked_run(cfg: TrainConfig, d: Dist) -> dict[str, Any]:
    precision = resolve_precision(cfg.precision, d.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    lock = open_run(out) if d.main else None  # one trainer per run directory: rank 0 holds the lock
    try:
        return _train(cfg, d, out, precision)
    finally:
        if lock is not None:
            lock.release()


def _resume_point(cfg: TrainConfig, out: Path) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """(state, critic, optimizer tensors) of the last checkpoint, or a fresh state and critic."""
    existing = checkpoint_dirs(out)
    if existing and not cfg.resume:
        raise UserError(f"--out {out} already holds checkpoints; pass --resume to continue or choose a new --out")
    if cfg.resume and existing:
        state, critic, tensors = load_checkpoint(existing[-1], existing[-2] if len(existing) > 1 else None)
        changed = changed_settings(state.get("config") or {}, cfg)
        if changed:
            raise UserError(f"--resume: {out} was trained with other settings ({'; '.join(changed)}); give the "
                            "run's own values or choose a new --out")
        return state, critic, tensors
    overrides = dict(cfg.model_overrides)
    if cfg.objective == "lorel":
        overrides.setdefault("frame_conditioning", "first_last")  # LOReL scores (first, current) frame pairs
    if cfg.image_size:
        overrides["image_size"] = cfg.image_size
    if cfg.fusion not in FUSIONS:
        raise UserError(f"unknown --fusion {cfg.fusion!r}; choose {' or '.join(FUSIONS)}")
    if cfg.fusion != "early":
        overrides["fusion"] = cfg.fusion
    if cfg.text_words:
        overrides["text_words"] = True
    if cfg.features:  # the encoder's frozen image tower, fresh temporal and text sides
        critic = critic_for_features(cfg.features, cfg.text_tower, cfg.seed, overrides).train()
    else:
        critic = build_critic(cfg.clip, text_tower=cfg.text_tower, seed=cfg.seed, **overrides).train()
    return {"step": 0, "best": None}, critic, {}


def _restore_rng(tensors: dict[str, Any], d: Dist) -> None:
    """This rank's CPU and CUDA generators as they were at the checkpoint (checkpoints from before per-rank states
    hold rank 0's CPU state and every visible GPU's state)."""
    torch.set_rng_state(tensors.get(f"rng.rank{d.rank}.torch", tensors["rng.torch"]))
    if d.device.type != "cuda":
        return
    if f"rng.rank{d.rank}.cuda" in tensors:
        torch.cuda.set_rng_state(tensors[f"rng.rank{d.rank}.cuda"], d.device)
        return
    cuda = [tensors.get(f"rng.cuda.{i}") for i in range(torch.cuda.device_count())]
    if cuda and all(s is not None for s in cuda):
        torch.cuda.set_rng_state_all(cuda)


def _mixture_counts(cfg: TrainConfig, state: dict[str, Any]) -> Any:
    """The samples taken from each mixture entry so far (continued from the checkpoint), or None."""
    if not cfg.mixture:
        return None
    from vlcmodel.data.mixture import MixtureCounts, parse_mixture

    return MixtureCounts(parse_mixture(cfg.mixture), state.get("mixture", {}).get("samples"))


def _train(cfg: TrainConfig, d: Dist, out: Path, precision: str) -> dict[str, Any]:
    d.barrier()
    state, critic, tensors = _resume_point(cfg, out)
    torch.manual_seed(cfg.seed + d.rank)
    critic.to(d.device)
    if cfg.freeze_text:
        critic.freeze_text_encoder()
    frame_side = FeatureCritic(critic) if cfg.features else critic  # features: the image tower is skipped
    objective = Objective(frame_side, cfg.objective, cfg.alpha, cfg.ranking, cfg.caption_negatives,
                          state.get("caption_bank")).to(d.device)
    model: nn.Module = objective
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(objective, device_ids=[d.local_rank] if d.device.type == "cuda"
                                                    else None)
    opt = _make_optimizer(critic, cfg, d.device)
    start = int(state["step"])
    if start:
        load_optimizer(opt, tensors, state["optimizer"])
        if state.get("data", {}).get("world") not in (None, d.world):
            print(f"warning: resumed with {d.world} processes instead of {state['data']['world']}: "
                  "the data stream restarts its position approximately")
    episodes = _train_episodes(cfg, d.world)
    workers = _workers_for(cfg, episodes, d.world)
    mixture = _mixture_counts(cfg, state)
    if start and state.get("data", {}).get("workers") not in (None, workers) and d.main:
        print(f"warning: resumed with {workers} data workers instead of {state['data']['workers']}: batches are "
              "composed per worker, so the data stream continues only approximately where it stopped",
              file=sys.stderr)
    loader = make_loader(_make_train_stream(cfg, episodes, critic.image_size, start), workers)
    val_loader, val_split = _val_loader(cfg, critic.image_size, d.world)
    autocast = autocast_for(precision, d.device)
    runtime = {"device": str(d.device), "precision": precision, "world": d.world, "workers": workers}

    metrics_path = out / METRICS_FILE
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
    it = iter(loader)  # draws a seed from torch's RNG: restore the saved state only after it
    if start:
        _restore_rng(tensors, d)
    bad = BadSamples.from_state(state.get("bad_samples"), cfg.max_bad)
    phrasings = load_paraphrases(cfg.paraphrases) if cfg.paraphrases else None
    to_inputs = DeviceInputs(d.device)  # augments + normalises pixels (or passes features) on the device
    contrast = ContrastCheck()
    while step < stop:
        batch = next_batch(it)
        bad.add(batch["bad"], batch["read"], final=step + 1 == stop)
        warning = contrast.update(batch, last=step + 1 == stop)
        if warning and d.main:
            tqdm.write(warning, file=sys.stderr)
        if keys_file:
            keys_file.write("\n".join(batch["key"]) + "\n")
        if mixture is not None:  # every rank takes the same dataset at a step (the round-robin is seed-free)
            mixture.add(batch, d.world)
        factor = lr_factor(step, cfg.warmup, cfg.steps)
        objective.alpha = cfg.alpha * (min(1.0, step / cfg.alpha_warmup) if cfg.alpha_warmup > 0 else 1.0)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * factor
        inputs, mask = to_inputs(batch), batch["mask"].to(d.device, non_blocking=True)
        captions = paraphrase(batch["caption"], phrasings) if phrasings else batch["caption"]
        inputs, mask, captions, success = rewind_batch(inputs, mask, captions, batch["success"], cfg.rewind)
        with autocast():
            res = model(inputs, mask, captions, success)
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
            last = {**bad.metrics(), "step": step, "loss": vals[0].item(), "ce": vals[1].item(), "rank": vals[2].item(),
                    "lr": cfg.lr * factor, "grad_norm": float(grad_norm), "samples_per_s": rate,
                    "train_seconds": trained_before + time.perf_counter() - t0,
                    "temperature": losses.temperature(critic.logit_scale.detach()).item()}
            if d.main:
                append_metrics(metrics_path, last)
            bar.set_postfix(loss=f"{last['loss']:.3f}", samples_per_s=f"{rate:.1f}")
        bar.update(1)
        if val_loader is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            vm = _validate(critic, cfg, val_loader, val_split, d, autocast)
            if d.main:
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
            rng = _rng_states(d)
            if d.main:
                if cfg.caption_negatives:
                    state["caption_bank"] = list(objective.bank.captions)
                state.update(step=step, config=asdict(cfg), bad_samples=bad.state(),
                             train_seconds=trained_before + time.perf_counter() - t0,
                             data={"batches_per_rank": step, "world": d.world, "workers": workers}, runtime=runtime,
                             **({"mixture": mixture.state()} if mixture is not None else {}))
                save_checkpoint(out, critic, opt, state, cfg.keep, rng)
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
