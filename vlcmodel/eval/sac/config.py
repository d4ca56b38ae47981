"""SAC settings, declared once: defaults and help live here; `vlcmodel eval sac`'s options are derived from them.

Imports nothing heavy, so building the CLI does not load torch. Defaults follow the paper (Appendix "Policy
training": 3 hidden layers of 400 units) and CleanRL's `sac_continuous_action.py` otherwise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from vlcdata.core.sampling import SHORT_HISTORY
from vlcdata.core.settings import setting

UPDATE_MODES = ("eager", "compile", "graph")
REWARDS = ("sparse", "dense", "vlc")


@dataclass(kw_only=True)
class SACConfig:
    """The agent and its update."""

    hidden: int = setting(400, "Hidden units per layer of the actor and the Q networks.", min=1)
    layers: int = setting(3, "Hidden layers of the actor and the Q networks.", min=1)
    gamma: float = setting(0.99, "Discount factor.", min=0.0, max=1.0)
    tau: float = setting(0.005, "Target network smoothing coefficient.", min=0.0, max=1.0)
    batch_size: int = setting(256, "Replay batch size.", min=1)
    learning_starts: int = setting(5000, "Random actions (no updates) for this many steps first.", min=0)
    policy_lr: float = setting(3e-4, "Actor learning rate.", min=0.0)
    q_lr: float = setting(1e-3, "Q networks' (and the entropy coefficient's) learning rate.", min=0.0)
    policy_frequency: int = setting(2, "Actor (and alpha) update every this many steps, as many times.", min=1)
    target_network_frequency: int = setting(1, "Target network update every this many steps.", min=1)
    alpha: float = setting(0.2, "Entropy coefficient (its start value is 1 with --autotune).", min=0.0)
    autotune: bool = setting(True, "Tune the entropy coefficient automatically (target entropy -|A|).")
    buffer_size: int = setting(1_000_000, "Replay buffer capacity (transitions).", min=1)
    updates_per_step: float = setting(1.0, "Updates per environment step (per transition: N envs -> N x this "
                                      "updates per vector step; 1/N is CleanRL's one update per vector step).",
                                      min=0.0)
    update_mode: str = setting("eager", "How an update runs: eager, compile (torch.compile the losses) or graph "
                               "(CUDA only: the whole update replayed as a CUDA graph).")


@dataclass(kw_only=True)
class RunConfig:
    """One seed's run: task, reward, schedule. `identity()` is what a resumed run must share."""

    task: str = setting(help="Meta-World task, e.g. drawer-open-v3.")
    reward: str = setting("vlc", "sparse (50 x success), dense (Meta-World's) or vlc.")
    seed: int = setting(0, cli=False)  # the CLI runs --seeds one after another
    steps: int = setting(200_000, "Environment steps per seed.", min=1)
    episode_steps: int = setting(200, "Steps per training and evaluation episode.", min=1)
    eval_every: int = setting(20_000, "Evaluate the deterministic policy every this many steps.", min=1)
    eval_episodes: int = setting(50, "Episodes per evaluation (fixed scene initialisations).", min=1)
    checkpoint_every: int = setting(20_000, "Checkpoint (at the next episode end) every this many steps.", min=1)
    w_vlc: float = setting(1.0, "Weight of the critic's normalised reward (--reward vlc).")
    w_sparse: float = setting(50.0, "Weight of the success bonus (--reward vlc and sparse).")
    critic: str | None = setting(None, "Critic directory (for --reward vlc), e.g. runs/mw40/best.")
    caption: str | None = setting(None, "Instruction for the critic (default: the task's).")
    resolution: int = setting(224, "Render size for the critic (default: the critic's input size).", cli_default=None)
    sac: SACConfig = setting(default_factory=SACConfig, cli=False)  # its own options
    log_every: int = setting(100, "Log losses, alpha and steps/s to metrics.jsonl every this many steps.", min=1)
    num_envs: int = setting(1, "Training envs stepped together (one batched critic call and one policy call "
                            "for all); --steps, --eval-every, --checkpoint-every count transitions of all envs.",
                            min=1)
    precision: str = setting("auto", "The critic's reward in fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU); "
                             "SAC's own networks stay fp32.")
    short_history: str = setting(SHORT_HISTORY, "How the critic scores histories shorter than its 12 frames: repeat "
                                 "(frames repeated to 12, scored where every longer history is) or pad (scored at "
                                 "position t, the runs made before: a ramp with t alone, docs/rl.md).")
    async_envs: bool = setting(False, "Step and render each training env in its own process (gymnasium "
                               "AsyncVectorEnv): pays with a free CPU core per env; same results.")

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the original (not the step count or how it is run).

        num_envs and updates_per_step are left out at the values that reproduce the runs made before they
        existed (1 and 1.0), so those runs still resume."""
        d = asdict(self)
        d.pop("steps")
        d.pop("log_every")
        d.pop("async_envs")
        d.pop("precision")  # how the reward is computed, like the device
        d["sac"].pop("update_mode")
        if d["short_history"] == "pad" or d["reward"] != "vlc":  # the runs made before it; no critic, no history
            d.pop("short_history")
        if d["num_envs"] == 1:
            d.pop("num_envs")
        if d["sac"]["updates_per_step"] == 1.0:
            d["sac"].pop("updates_per_step")
        return d


def check_run(cfg: RunConfig, device: str) -> None:
    """UserError for settings no run can go with, checked once (by `vlcmodel eval sac` before it writes anything,
    and by `train_run`): the reward, the task, the update mode on `device`, the step count, the short history."""
    from vlcdata.core.errors import UserError
    from vlcdata.core.sampling import check_short_history
    from vlcmodel.eval.envs import caption_for

    if cfg.reward not in REWARDS:
        raise UserError(f"--reward {cfg.reward!r}: choose one of {', '.join(REWARDS)}")
    caption_for(cfg.task)
    mode = cfg.sac.update_mode
    if mode not in UPDATE_MODES:
        raise UserError(f"--update-mode {mode!r}: choose one of {', '.join(UPDATE_MODES)}")
    if mode == "graph" and not device.startswith("cuda"):
        raise UserError("--update-mode graph needs a CUDA device (CUDA graphs); on the CPU use eager")
    if cfg.steps % cfg.num_envs:
        raise UserError(f"--steps {cfg.steps} is not a multiple of --num-envs {cfg.num_envs}")
    check_short_history(cfg.short_history)
