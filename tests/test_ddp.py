"""Several processes: gathered negatives equal the one-process loss and gradients, the MiniLM tower under DDP,
clear errors for more processes than GPUs, per-rank RNG states, precision and device settings.

Every multi-process test runs on the CPU (gloo) with CUDA hidden (CUDA_VISIBLE_DEVICES=), also on a GPU machine.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import write_toy_train_val
from numerics import assert_fp32_close, critic_reductions
from safetensors.torch import load_file

from vlcdata.core.errors import UserError
from vlcmodel.train import distributed
from vlcmodel.train.loop import TrainConfig, _train_episodes, _workers_for, train
from vlcmodel.train.rundir import checkpoint_dirs

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from ddp_worker import global_batch, make_objective  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_env(**extra: str) -> dict[str, str]:
    return {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONPATH": str(ROOT), **extra}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_train_val(tmp_path_factory.mktemp("toy"), train=(32, 4), val=(12, 2))


@pytest.mark.numerics
def test_gathered_negatives_give_the_one_process_loss_and_gradients_of_the_global_batch(tmp_path):
    env = _cpu_env(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()))
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "ddp_worker.py"), str(r), "2", str(tmp_path)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(2)]
    logs = [p.communicate(timeout=240)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    batch = global_batch()
    for ranking in ("absolute", "relative"):
        objective = make_objective(ranking)  # the same weights, one process, all 8 videos
        ref = objective(batch["pixels"], batch["mask"], batch["caption"], batch["success"])
        ref["loss"].backward()
        assert ref["rank"].item() > 0 and ref["ce"].item() > 0  # both terms are present
        # two processes of 4 videos + all-gathers vs one process of 8: the same sums in other shapes. The loss
        # carries the critic's forward bound; a gradient its backward too (twice the depth, and the weight
        # gradients sum over all 8 x 4 frames' tokens), at the scale of the whole backward pass: some
        # gradients are zero up to cancellation (a bias just before a LayerNorm), their ~1e-10 values are
        # rounding noise of terms at that scale, not a scale of their own.
        fwd = critic_reductions(objective.critic)
        bwd = {"terms": max(fwd["terms"], 8 * 4 * 5), "depth": 2 * fwd["depth"]}
        for got in ranks:
            assert_fp32_close(got[ranking]["loss"], ref["loss"].detach(), **fwd)
            assert_fp32_close(got[ranking]["rank"], ref["rank"].detach(), **fwd, scale=float(ref["loss"].abs()))
            grads = {n: p.grad for n, p in objective.named_parameters() if p.grad is not None}
            assert got[ranking]["grads"].keys() == grads.keys()
            grad_scale = max(float(g.abs().max()) for g in grads.values())
            for name, g in grads.items():
                assert_fp32_close(got[ranking]["grads"][name], g, **bwd, scale=grad_scale)
    # per-rank negatives (what the trainer did before) give another loss: the check above can fail
    objective = make_objective("absolute")
    half = objective(batch["pixels"][:4], batch["mask"][:4], batch["caption"][:4], batch["success"][:4])
    assert abs(half["ce"].item() - ranks[0]["absolute"]["ce"].item()) > 1e-3


def test_minilm_tower_has_no_pooler_and_every_parameter_gets_a_gradient():
    objective = make_objective_minilm()
    batch = global_batch()
    out = objective(batch["pixels"], batch["mask"], batch["caption"], batch["success"])
    out["loss"].backward()
    assert objective.critic.text.encoder.pooler is None
    no_grad = [n for n, p in objective.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []  # what DDP with find_unused_parameters=False needs


def make_objective_minilm():
    from vlcmodel.model.checkpoint import build_critic
    from vlcmodel.train.objective import Objective

    return Objective(build_critic("tiny", text_tower="minilm", image_size=32, max_frames=4).train(), "vlc", 5.0)


def test_checkpoint_written_with_a_pooler_still_loads(tmp_path):
    from safetensors.torch import save_file

    from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic

    critic = build_critic("tiny", text_tower="minilm", image_size=32)
    save_critic(critic, tmp_path / "c")
    weights = load_file(str(tmp_path / "c" / "model.safetensors"))
    weights["text.encoder.pooler.dense.weight"] = torch.zeros(384, 384)
    weights["text.encoder.pooler.dense.bias"] = torch.zeros(384)
    save_file(weights, str(tmp_path / "c" / "model.safetensors"))
    loaded = load_critic(tmp_path / "c")
    for name, t in loaded.state_dict().items():
        torch.testing.assert_close(t, critic.state_dict()[name], msg=name)


@pytest.mark.parametrize("text", ["tuned", "frozen"])
def test_two_process_ddp_with_the_minilm_tower_trains_and_keeps_per_rank_rng_states(toy, tmp_path, text):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
           str(_free_port()), "-m", "vlcmodel", "train", "--shards", f"{toy}/train/train-*.tar", "--out", str(out),
           "--clip", "tiny", "--text-tower", "minilm", "--image-size", "32", "--batch-size", "4", "--steps", "3",
           "--warmup", "1", "--workers", "0", "--save-every", "3", "--log-every", "1", "--quiet",
           "--val-shards", f"{toy}/val/val-*.tar", "--val-every", "3"] + (["--freeze-text"] if text == "frozen" else [])
    proc = subprocess.run(cmd, cwd=ROOT, env=_cpu_env(), capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3]  # past step 2, where the pooler stopped DDP
    assert [r["replica_max_abs_diff"] for r in rows if "replica_max_abs_diff" in r] == [0.0]
    val = [r for r in rows if "val_videos" in r]
    assert len(val) == 1 and val[0]["val_videos"] == 12.0  # each rank encoded its shard; rank 0 merged all 12
    ckpt = checkpoint_dirs(out)[-1]
    rng = {k: v for k, v in load_file(str(ckpt / "optimizer.safetensors")).items() if k.startswith("rng.rank")}
    assert set(rng) == {"rng.rank0.torch", "rng.rank1.torch"}
    assert not torch.equal(rng["rng.rank0.torch"], rng["rng.rank1.torch"])  # each rank's own generator
    state = json.loads((ckpt / "trainer_state.json").read_text())
    assert state["runtime"] == {"device": "cpu", "precision": "fp32", "world": 2, "workers": 0}
    if text == "frozen":  # under DDP too the frozen encoder is exactly the pretrained one; the projection trained
        from vlcmodel.model.checkpoint import build_critic, load_critic

        trained, fresh = load_critic(ckpt / "critic"), build_critic("tiny", text_tower="minilm", image_size=32)
        assert all(torch.equal(t, fresh.text.encoder.state_dict()[k])
                   for k, t in trained.text.encoder.state_dict().items())
        assert not torch.equal(trained.text.projection.weight, fresh.text.projection.weight)


def test_more_processes_than_gpus_is_a_one_line_error(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)  # a 1-GPU machine
    monkeypatch.setattr(torch.cuda, "set_device", lambda *_: pytest.fail("set_device reached"))
    with pytest.raises(UserError, match="2 processes on this node but 1 visible CUDA device"):
        distributed.setup_distributed("auto")
    with pytest.raises(UserError, match="unknown --device"):
        distributed.setup_distributed("tpu")


def test_torchrun_asking_for_cuda_without_gpus_stops_with_the_reason(toy, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
           str(_free_port()), "-m", "vlcmodel", "train", "--shards", f"{toy}/train/train-*.tar", "--out",
           str(tmp_path / "x"), "--device", "cuda", "--workers", "0", "--quiet"]
    proc = subprocess.run(cmd, cwd=ROOT, env=_cpu_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode != 0
    assert "error: 2 processes on this node but 0 visible CUDA device(s)" in proc.stderr + proc.stdout


def test_device_names():
    assert distributed.resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert distributed.resolve_device("auto") == torch.device("cpu")
        with pytest.raises(UserError, match="no CUDA device"):
            distributed.resolve_device("cuda")


def test_bf16_training_keeps_scores_fp32_and_records_its_precision(toy, tmp_path):
    from vlcmodel.model.checkpoint import build_critic

    critic = build_critic("tiny", image_size=32, max_frames=4)
    text, frames = torch.randn(3, 64), torch.randn(3, 4, 64)
    ref = critic.score_features(text, frames)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        scores = critic.score_features(text, frames)
        head_in = torch.randn(3, 4, 64)
        head = critic._head(head_in)
    assert scores.dtype == torch.float32 and head.dtype == torch.float32
    torch.testing.assert_close(head, critic.head(critic.final_norm(head_in)).squeeze(-1))  # exactly the fp32 head
    assert (scores - ref).abs().max().item() < 0.05  # the blocks ran in bf16
    out = tmp_path / "bf16"
    last = train(TrainConfig(out=str(out), shards=f"{toy}/train/train-*.tar", image_size=32, batch_size=8, steps=2,
                             warmup=1, workers=0, save_every=2, log_every=1, quiet=True, precision="bf16"))
    assert torch.isfinite(torch.tensor(last["loss"]))
    state = json.loads((checkpoint_dirs(out)[-1] / "trainer_state.json").read_text())
    assert state["runtime"]["precision"] == "bf16" and state["config"]["precision"] == "bf16"
    with pytest.raises(UserError, match="unknown --precision"):
        train(TrainConfig(out=str(tmp_path / "bad"), shards=f"{toy}/train/train-*.tar", precision="fp16"))


def test_default_workers_follow_the_cores_within_the_shards(toy, tmp_path, monkeypatch):
    from vlcmodel.train import loop as train_mod

    def workers(cfg: TrainConfig, world: int) -> int:
        return _workers_for(cfg, _train_episodes(cfg, world), world)

    cfg = TrainConfig(out=str(tmp_path), shards=f"{toy}/train/train-*.tar")  # 4 shards, workers=None
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    monkeypatch.setattr(train_mod, "available_cores", lambda: 16)
    assert workers(cfg, 1) == 4  # 15 free cores, but 4 shards
    assert workers(cfg, 2) == 2  # 2 shards per rank
    monkeypatch.setattr(train_mod, "available_cores", lambda: 3)
    assert workers(cfg, 1) == 2
    assert workers(TrainConfig(out="x", shards=cfg.shards, workers=1), 1) == 1


def test_rng_states_round_trip(tmp_path):
    from safetensors.torch import load_file, save_file

    from vlcmodel.train.distributed import Dist
    from vlcmodel.train.loop import _restore_rng, _rng_states

    d = Dist()
    torch.manual_seed(5)
    save_file(_rng_states(d), str(tmp_path / "rng.safetensors"))
    expected = torch.rand(4)
    torch.manual_seed(99)
    _restore_rng({"rng.torch": torch.get_rng_state(), **load_file(str(tmp_path / "rng.safetensors"))}, d)
    torch.testing.assert_close(torch.rand(4), expected)


def test_reward_scorers_import_no_gymnasium():
    code = ("import sys; sys.path.insert(0, 'benchmarks'); import vlcmodel.reward.online, reward_step; "
            "assert 'gymnasium' not in sys.modules, 'gymnasium imported'; "
            "from vlcmodel.reward.gym_wrapper import VLCRewardWrapper; assert 'gymnasium' in sys.modules")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_cpu_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_gpu_check_without_cuda_says_so_and_exits_non_zero(tmp_path):
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, env=_cpu_env(PYTHON=sys.executable, OUT=str(tmp_path)))
    assert proc.returncode == 3
    assert "error: no CUDA device here" in proc.stderr


@pytest.mark.gpu
def test_loss_and_temporal_pass_on_cuda_need_no_host_sync():
    """Targets built on the host and sent once: the scores and the loss of a step run without a device->host wait."""
    from vlcmodel.model.checkpoint import build_critic
    from vlcmodel.train import losses
    from vlcmodel.train.targets import batch_targets

    critic = build_critic("tiny", image_size=32, max_frames=4).cuda()
    batch = global_batch()
    text, frames = torch.randn(3, 64, device="cuda"), torch.randn(8, 4, 64, device="cuda")
    mask = batch["mask"].cuda()
    critic.score_matrix(text, frames, mask)  # warm-up (lazy CUDA initialisation may sync)
    targets = batch_targets([(batch["caption"], batch["success"].tolist())])
    torch.cuda.set_sync_debug_mode("error")
    try:
        t = targets.to(torch.device("cuda"))
        with torch.autocast("cuda", dtype=torch.bfloat16):
            scores = critic.score_matrix(text, frames, mask)
            out = losses.global_vlc_loss(scores, critic.logit_scale, mask, t, 5.0, "relative")
        out["loss"].backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert scores.dtype == torch.float32  # the head ran in fp32 under bf16 autocast
    cpu = losses.global_vlc_loss(scores.detach().cpu(), critic.logit_scale.detach().cpu(), mask.cpu(), targets, 5.0,
                                 "relative")
    torch.testing.assert_close(out["loss"].detach().cpu(), cpu["loss"], rtol=1e-4, atol=1e-5)


@pytest.mark.gpu
def test_saving_a_cuda_critic_leaves_it_on_the_gpu(tmp_path):
    from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic

    critic = build_critic("tiny", image_size=32).cuda()
    before = {n: p.data_ptr() for n, p in critic.named_parameters()}
    save_critic(critic, tmp_path / "c")
    assert {n: p.data_ptr() for n, p in critic.named_parameters()} == before  # not moved to the host and back
    loaded = load_critic(tmp_path / "c", device="cuda")
    for name, t in critic.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], t, msg=name)


@pytest.mark.gpu
def test_fused_adamw_on_cuda():
    from vlcmodel.model.checkpoint import build_critic
    from vlcmodel.train.loop import _make_optimizer

    critic = build_critic("tiny", image_size=32).cuda()
    opt = _make_optimizer(critic, TrainConfig(out="x"), torch.device("cuda"))
    assert all(g["fused"] for g in opt.param_groups)
