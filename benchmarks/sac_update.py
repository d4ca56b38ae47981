"""SAC updates per second: `vlcmodel.eval.sac.agent.SACAgent.update` vs a CleanRL-style update, same sizes and batch.

The baseline is CleanRL's `sac_continuous_action.py` training step written out here (two separate Q
MLPs, `torch.distributions.Normal`, `alpha = log_alpha.exp().item()` after every alpha step, a Python loop
over parameters for the target update, the actor loss backpropagating into both Q networks), with the
paper's sizes: 3 hidden layers of 400 for actor and critics, batch 256, Meta-World's 39-d observations and
4-d actions. Both run the same sequence of global steps (Q update every step, 2 actor + alpha updates every
2nd step, target update every step) on the same batches.

`--update-mode` picks how ours runs: eager, compile (`torch.compile` of the losses) or graph (CUDA: the
whole update replayed as CUDA graphs with capturable Adam, `vlcmodel.eval.sac.agent`).

  python benchmarks/sac_update.py           # CPU: a few hundred updates each
  python benchmarks/sac_update.py --full    # more updates; uses CUDA when present
  python benchmarks/sac_update.py --full --update-mode graph
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from bench_common import add_threads_option, apply_threads

from vlcmodel.eval.sac.agent import SACAgent, SACConfig

OBS, ACT, HIDDEN, LAYERS = 39, 4, 400, 3
LOG_STD_MIN, LOG_STD_MAX = -5, 2


def mlp(inp: int, out: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = inp
    for _ in range(LAYERS):
        mods += [nn.Linear(d, HIDDEN), nn.ReLU()]
        d = HIDDEN
    return nn.Sequential(*mods, nn.Linear(d, out))


class CleanRLQ(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = mlp(OBS + ACT, 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, a], 1))


class CleanRLActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.trunk = mlp(OBS, HIDDEN)[:-1]
        self.fc_mean = nn.Linear(HIDDEN, ACT)
        self.fc_logstd = nn.Linear(HIDDEN, ACT)
        self.register_buffer("action_scale", torch.ones(ACT))
        self.register_buffer("action_bias", torch.zeros(ACT))

    def get_action(self, x: torch.Tensor):
        h = self.trunk(x)
        mean = self.fc_mean(h)
        log_std = torch.tanh(self.fc_logstd(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = normal.log_prob(x_t) - torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        return action, log_prob.sum(1, keepdim=True), torch.tanh(mean) * self.action_scale + self.action_bias


class CleanRLSAC:
    """CleanRL's training step (policy_frequency 2, target_network_frequency 1, autotune)."""

    def __init__(self, device: str) -> None:
        self.actor = CleanRLActor().to(device)
        self.qf1, self.qf2 = CleanRLQ().to(device), CleanRLQ().to(device)
        self.qf1_t, self.qf2_t = CleanRLQ().to(device), CleanRLQ().to(device)
        self.qf1_t.load_state_dict(self.qf1.state_dict())
        self.qf2_t.load_state_dict(self.qf2.state_dict())
        self.q_opt = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=1e-3)
        self.actor_opt = torch.optim.Adam(list(self.actor.parameters()), lr=3e-4)
        self.target_entropy = -float(ACT)
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)
        self.alpha = self.log_alpha.exp().item()
        self.a_opt = torch.optim.Adam([self.log_alpha], lr=1e-3)

    def update(self, obs, act, rew, next_obs, done, global_step: int) -> None:
        with torch.no_grad():
            na, nlp, _ = self.actor.get_action(next_obs)
            q_next = torch.min(self.qf1_t(next_obs, na), self.qf2_t(next_obs, na)) - self.alpha * nlp
            target = rew.flatten() + (1 - done.flatten()) * 0.99 * q_next.view(-1)
        q1 = self.qf1(obs, act).view(-1)
        q2 = self.qf2(obs, act).view(-1)
        loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.q_opt.zero_grad()
        loss.backward()
        self.q_opt.step()
        if global_step % 2 == 0:
            for _ in range(2):
                pi, log_pi, _ = self.actor.get_action(obs)
                actor_loss = ((self.alpha * log_pi) - torch.min(self.qf1(obs, pi), self.qf2(obs, pi))).mean()
                self.actor_opt.zero_grad()
                actor_loss.backward()
                self.actor_opt.step()
                with torch.no_grad():
                    _, log_pi, _ = self.actor.get_action(obs)
                alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
                self.a_opt.zero_grad()
                alpha_loss.backward()
                self.a_opt.step()
                self.alpha = self.log_alpha.exp().item()
        for q, qt in ((self.qf1, self.qf1_t), (self.qf2, self.qf2_t)):
            for p, tp in zip(q.parameters(), qt.parameters(), strict=True):
                tp.data.copy_(0.005 * p.data + (1 - 0.005) * tp.data)


def measure(agent, batches, device: str) -> float:
    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    for step in range(10):  # warm-up
        agent.update(*batches[step % len(batches)], global_step=step)
    sync()
    t0 = time.perf_counter()
    n = len(batches)
    for step in range(n):
        agent.update(*batches[step], global_step=step)
    sync()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--updates", type=int, default=None)
    ap.add_argument("--device", default=None)
    ap.add_argument("--update-mode", default="eager", choices=["eager", "compile", "graph"],
                    help="how our update runs (graph: CUDA only)")
    add_threads_option(ap)
    args = ap.parse_args()
    apply_threads(args)
    use_cuda = (args.full or args.update_mode == "graph") and torch.cuda.is_available()
    device = args.device or ("cuda" if use_cuda else "cpu")
    n = args.updates or (2000 if args.full else 200)
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    batches = [(torch.randn(256, OBS, generator=g), torch.rand(256, ACT, generator=g) * 2 - 1,
                torch.randn(256, generator=g), torch.randn(256, OBS, generator=g),
                (torch.rand(256, generator=g) < 0.01).float()) for _ in range(min(n, 64))]
    batches = [tuple(x.to(device) for x in b) for b in batches]
    batches = (batches * (n // len(batches) + 1))[:n]
    low, high = -np.ones(ACT, dtype=np.float32), np.ones(ACT, dtype=np.float32)
    ours = SACAgent(OBS, ACT, low, high, SACConfig(update_mode=args.update_mode), device)
    base = CleanRLSAC(device)
    ups_base = ups_ours = 0.0
    for _ in range(2):  # interleaved rounds, best of each: robust to load changing on a shared machine
        ups_base = max(ups_base, measure(base, batches, device))
        ups_ours = max(ups_ours, measure(ours, batches, device))
    print(f"device {device}, torch threads {torch.get_num_threads()}, batch 256, 3x400 MLPs, {n} updates each")
    print(f"CleanRL-style update: {ups_base:.1f} updates/s ({1000 / ups_base:.1f} ms)")
    print(f"ours (batched Q ensemble, fused Adam, no host syncs; {args.update_mode}): {ups_ours:.1f} updates/s "
          f"({1000 / ups_ours:.1f} ms)")
    print(f"ratio: {ups_ours / ups_base:.2f}")


if __name__ == "__main__":
    main()
