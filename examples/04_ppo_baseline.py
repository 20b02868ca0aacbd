"""A PPO baseline on the Gymnasium environment (needs the gym extra: pip install -e '.[gym]').

    python examples/04_ppo_baseline.py [--total-steps 4096] [--num-envs 8] [--log-dir runs/ppo]

Proximal policy optimisation (clipped objective, GAE) in the style of CleanRL's ``ppo.py``, on
``gymnasium.make_vec("torchcontain/Containment-v0")``: the agent replaces the learned position
loop of every follower, the released attitude loop stays inside. One small Gaussian policy is
shared by the followers and reads only its follower's observation row (a distributed
controller, like the paper's); the critic sums per-follower values into the team's value.
Observations and rewards are normalised by Gymnasium's vector wrappers. TensorBoard tags:
``train/episodic_return``, ``train/policy_loss``, ``train/value_loss``, ``train/entropy``,
``time/env_steps_per_s``; the hyperparameters as a text table. A few thousand steps show the
pipeline working, not a controller that rivals the learned cascade (README, "Gymnasium").
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import os
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch
from torch import nn
from torch.utils.tensorboard import SummaryWriter

import torchcontain.envs  # noqa: F401  (registers torchcontain/Containment-v0)
from torchcontain import load_trained
from torchcontain.workflow.checkpoint import CheckpointError
from torchcontain.workflow.runlog import make_run_dir

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    total_steps: int = 4096
    """transitions to collect (worlds x steps)"""
    num_envs: int = 8
    """worlds flown as one batch"""
    num_steps: int = 64
    """control periods per world between updates"""
    episode_s: float = 2.0
    """episode length [s] (100 control periods of 20 ms)"""
    learning_rate: float = 3e-4
    """Adam step size"""
    gamma: float | None = None
    """discount per control period (default: the env's, the paper's e^(-alpha 20 ms) = 0.9992)"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    update_epochs: int = 4
    """passes over each batch"""
    num_minibatches: int = 4
    """minibatches per pass"""
    clip_coef: float = 0.2
    """PPO clipping range"""
    vf_coef: float = 0.5
    """value-loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    hidden: int = 64
    """width of the two hidden layers"""
    seed: int = 0
    """seed of torch, the env's start offsets and the action samples"""
    checkpoint: str = str(ROOT / "checkpoints" / "paper.pt")
    """released policy whose learned attitude loop flies inside"""
    log_dir: str = "runs/ppo"
    """TensorBoard directory; where it exists, a new one beside it (runs/ppo-1, ...)"""


def layer(n_in: int, n_out: int, std: float = 2**0.5) -> nn.Linear:
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class Agent(nn.Module):
    """Per-follower actor ``obs_i -> N(mu_i, sigma)`` and critic ``V = sum_i v(obs_i)``."""

    def __init__(self, n_obs: int, hidden: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer(n_obs, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 1, 1.0)
        )
        self.actor = nn.Sequential(
            layer(n_obs, hidden),
            nn.Tanh(),
            layer(hidden, hidden),
            nn.Tanh(),
            layer(hidden, 3, 0.01),
        )
        # sigma = 0.2 (1 m/s^2): rougher exploration flips followers (the stiff attitude loop).
        self.log_std = nn.Parameter(torch.full((3,), -1.6))

    def value(self, obs: torch.Tensor) -> torch.Tensor:  # (B, n_f, k) -> (B,)
        return self.critic(obs).sum((-2, -1))

    def act(self, obs: torch.Tensor, action: torch.Tensor | None = None):
        dist = torch.distributions.Normal(self.actor(obs), self.log_std.exp())
        if action is None:
            action = dist.sample()
        logp = dist.log_prob(action).sum((-2, -1))
        return action, logp, dist.entropy().sum((-2, -1)), self.value(obs)


def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass (as CleanRL's tyro shows them)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {
        a.target.id: b.value.value
        for a, b in itertools.pairwise(body)
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = field_docs(Args)
    for f in dataclasses.fields(Args):
        kind = {"int": int, "float": float, "str": str, "float | None": float}[f.type]
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default,
                       help=docs[f.name])  # fmt: skip
    args = Args(**vars(p.parse_args(argv)))
    counts = ("total_steps", "num_envs", "num_steps", "update_epochs", "num_minibatches", "hidden")
    for name in counts:  # a count below 1 would fail deep in the env or the update loop
        if getattr(args, name) < 1:
            p.error(
                f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}"
            )
    batch = args.num_envs * args.num_steps
    if args.total_steps < batch:  # fewer steps than one batch would train nothing
        p.error(
            f"--total-steps: expected at least one batch, --num-envs x --num-steps = {batch}, "
            f"got {args.total_steps}"
        )
    if args.gamma is not None and not 0 < args.gamma <= 1:
        p.error(f"--gamma: expected a discount in (0, 1], got {args.gamma}")
    if not 0 < args.learning_rate < float("inf"):
        p.error(f"--learning-rate: expected a finite number > 0, got {args.learning_rate}")
    if not 0.02 <= args.episode_s < float("inf"):  # the env's control period is 20 ms
        p.error(f"--episode-s: expected at least one 20 ms control period, got {args.episode_s}")
    if not 0 <= args.seed < 2**32:  # gymnasium's seeds
        p.error(f"--seed: expected an integer in [0, 2**32), got {args.seed}")
    try:  # a missing or broken checkpoint: one line, not a traceback
        load_trained(args.checkpoint)
    except CheckpointError as exc:
        p.error(str(exc))
    # A new directory beside an existing one (runs/ppo-1, ...), as train.paper makes its runs.
    where = Path(os.path.abspath(args.log_dir))  # "." and ".." named by their directories
    if where == where.parent:  # "/": no name to add a suffix to
        p.error(f"--log-dir: expected a directory below the root, got {args.log_dir!r}")
    log_dir = make_run_dir(where.parent, where.name)
    torch.manual_seed(args.seed)
    writer = SummaryWriter(log_dir)

    envs = gymnasium.make_vec(
        "torchcontain/Containment-v0",
        num_envs=args.num_envs,
        checkpoint=args.checkpoint,
        episode_s=args.episode_s,
    )
    if args.gamma is None:  # the paper's discount over one control period
        args.gamma = envs.discount
    writer.add_text(
        "config/hparams",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()),
    )
    envs = gymnasium.wrappers.vector.RecordEpisodeStatistics(envs)
    envs = gymnasium.wrappers.vector.NormalizeObservation(envs)
    envs = gymnasium.wrappers.vector.NormalizeReward(envs, gamma=args.gamma)
    W = args.num_envs
    n_f, n_obs = envs.single_observation_space.shape
    agent = Agent(n_obs, args.hidden).double()
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    obs_buf = torch.zeros(args.num_steps, W, n_f, n_obs, dtype=torch.float64)
    act_buf = torch.zeros(args.num_steps, W, n_f, 3, dtype=torch.float64)
    logp_buf, rew_buf, done_buf, val_buf = (
        torch.zeros(args.num_steps, W, dtype=torch.float64) for _ in range(4)
    )
    obs, _ = envs.reset(seed=args.seed)
    obs = torch.as_tensor(obs, dtype=torch.float64)
    done = torch.zeros(W, dtype=torch.float64)
    returns, step, t0 = [], 0, time.perf_counter()
    iterations = args.total_steps // (W * args.num_steps)
    for it in range(iterations):
        # Collect num_steps control periods of every world.
        for k in range(args.num_steps):
            obs_buf[k], done_buf[k] = obs, done
            with torch.no_grad():
                action, logp, _, value = agent.act(obs)
            act_buf[k], logp_buf[k], val_buf[k] = action, logp, value
            obs, reward, term, trunc, info = envs.step(action.clamp(-1, 1).numpy())
            obs = torch.as_tensor(obs, dtype=torch.float64)
            rew_buf[k] = torch.as_tensor(reward)
            done = torch.as_tensor(np.logical_or(term, trunc), dtype=torch.float64)
            step += W
            if "episode" in info:
                for w in np.flatnonzero(info["_episode"]):
                    returns.append(float(info["episode"]["r"][w]))
                    writer.add_scalar("train/episodic_return", returns[-1], step)
        # Generalised advantage estimates. Next-step autoreset: the step after a done is a
        # reset (reward 0), so it neither bootstraps nor carries an advantage.
        with torch.no_grad():
            next_value = agent.value(obs)
        adv = torch.zeros_like(rew_buf)
        last = torch.zeros(W, dtype=torch.float64)
        for k in reversed(range(args.num_steps)):
            nv = next_value if k == args.num_steps - 1 else val_buf[k + 1]
            nd = done if k == args.num_steps - 1 else done_buf[k + 1]
            delta = rew_buf[k] + args.gamma * nv * (1 - nd) - val_buf[k]
            last = delta + args.gamma * args.gae_lambda * (1 - nd) * last
            adv[k] = last
        valid = (done_buf == 0).reshape(-1)  # drop the autoreset steps
        ret = (adv + val_buf).reshape(-1)[valid]
        b_obs, b_act = obs_buf.reshape(-1, n_f, n_obs)[valid], act_buf.reshape(-1, n_f, 3)[valid]
        b_logp, b_adv = logp_buf.reshape(-1)[valid], adv.reshape(-1)[valid]
        # Clipped policy-gradient updates.
        n = b_obs.shape[0]
        size = max(1, n // args.num_minibatches)
        for _ in range(args.update_epochs):
            for idx in torch.randperm(n).split(size):
                _, logp, entropy, value = agent.act(b_obs[idx], b_act[idx])
                ratio = (logp - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(
                    -a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)
                ).mean()
                v_loss = 0.5 * (value - ret[idx]).pow(2).mean()
                loss = pg_loss + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        writer.add_scalar("train/policy_loss", pg_loss.item(), step)
        writer.add_scalar("train/value_loss", v_loss.item(), step)
        writer.add_scalar("train/entropy", entropy.mean().item(), step)
        writer.add_scalar("time/env_steps_per_s", step / (time.perf_counter() - t0), step)
        print(f"iteration {it + 1}/{iterations}: {step} steps, "
              f"{len(returns)} episodes, {step / (time.perf_counter() - t0):.0f} steps/s")  # fmt: skip
    envs.close()
    writer.close()
    half = len(returns) // 2
    out = {
        "log_dir": str(log_dir),
        "steps": step,
        "episodes": len(returns),
        "gamma": args.gamma,
        "wall_s": time.perf_counter() - t0,
        "return_first_half": float(np.mean(returns[:half])) if half else float("nan"),
        "return_second_half": float(np.mean(returns[half:])) if half else float("nan"),
    }
    print(out)
    return out


if __name__ == "__main__":
    main()
