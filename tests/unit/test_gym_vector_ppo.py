"""A small CleanRL-style PPO (written here, one file, no framework) learns on the Gymnasium vector env.

The agent sees only what Gymnasium gives it (``gym.make_vec(..., vectorization_mode="vector_entry_point")``,
the batched Dict observation, ``SAME_STEP`` autoreset) and is judged against the same network's
untrained deterministic policy on the same evaluation seeds. Task: mocap tracking (CoMic reward terms
and early termination, paper Sec. 2.3) on the clip store that ``$LSP_DATA`` names, 40-step episodes,
6,400 env steps: the policy learns to hold the reference pose for longer (measured on the 8-clip test
store: return 1.97 before, 3.4-4.6 after over seeds 0-3; the test runs seed 0 and asks for 1.5x)."""
import gymnasium as gym
import numpy as np
import torch
from torch import nn

import lsp_core.envs  # noqa: F401  (registers the lsp/ ids)

ENV_ID, EPISODE_STEPS = "lsp/Tracking-v0", 40
TASK = {"use_latents": False}                         # the store is $LSP_DATA's (no `lsp encode` needed)


def flat(obs: dict) -> torch.Tensor:
    return torch.as_tensor(np.concatenate([obs[k] for k in sorted(obs)], axis=-1), dtype=torch.float32)


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.critic = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 1))
        self.actor = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, act_dim))
        self.log_std = nn.Parameter(torch.full((act_dim,), -0.5))
        nn.init.zeros_(self.actor[-1].weight)
        nn.init.zeros_(self.actor[-1].bias)

    def dist(self, x):
        return torch.distributions.Normal(self.actor(x), self.log_std.exp())


def evaluate(agent: Agent, norm, seed: int = 1000, num_envs: int = 8) -> float:
    """Mean undiscounted return of the mean action over one episode per env."""
    env = gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", max_episode_steps=EPISODE_STEPS,
                       **TASK)
    obs, _ = env.reset(seed=seed)
    total, alive = np.zeros(num_envs), np.ones(num_envs, bool)
    with torch.no_grad():
        for _ in range(EPISODE_STEPS):
            action = agent.actor(norm(flat(obs))).clamp(-1, 1).numpy()
            obs, reward, term, trunc, _ = env.step(action)
            total += reward * alive
            alive &= ~(term | trunc)
    env.close()
    return float(total.mean())


def train_ppo(num_envs: int = 8, total_steps: int = 6400, rollout: int = 40, seed: int = 0):
    torch.manual_seed(seed)
    env = gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", max_episode_steps=EPISODE_STEPS,
                       **TASK)
    obs, _ = env.reset(seed=seed)
    obs_dim, act_dim = flat(obs).shape[1], env.single_action_space.shape[0]
    agent = Agent(obs_dim, act_dim)
    opt = torch.optim.Adam(agent.parameters(), lr=3e-3)
    mean, var, count = np.zeros(obs_dim), np.ones(obs_dim), 1e-4     # running observation normaliser

    def norm(x):
        scale = torch.as_tensor(np.sqrt(var) + 1e-6, dtype=torch.float32)
        return ((x - torch.as_tensor(mean, dtype=torch.float32)) / scale).clamp(-5, 5)

    baseline = None
    for _ in range(total_steps // (num_envs * rollout)):
        xs, acts, logps, rews, dones, values = [], [], [], [], [], []
        for _ in range(rollout):
            x = flat(obs)
            batch_mean, batch_var = x.numpy().mean(0), x.numpy().var(0)
            delta, n = batch_mean - mean, len(x)
            mean, var, count = (mean + delta * n / (count + n), (var * count + batch_var * n + delta ** 2 * count * n /
                                (count + n)) / (count + n), count + n)
            with torch.no_grad():
                d = agent.dist(norm(x))
                a = d.sample()
                xs.append(norm(x))
                acts.append(a)
                logps.append(d.log_prob(a).sum(-1))
                values.append(agent.critic(xs[-1])[:, 0])
            obs, reward, term, trunc, _ = env.step(a.clamp(-1, 1).numpy())
            rews.append(torch.as_tensor(reward, dtype=torch.float32))
            dones.append(torch.as_tensor(term | trunc, dtype=torch.float32))
        if baseline is None:
            baseline = evaluate(agent, norm)                 # same weights as at the start, normaliser warmed up
        with torch.no_grad():
            next_value = agent.critic(norm(flat(obs)))[:, 0]
        adv, last = torch.zeros(rollout, num_envs), torch.zeros(num_envs)
        for t in reversed(range(rollout)):                   # GAE(gamma 0.99, lambda 0.95)
            nv = next_value if t == rollout - 1 else values[t + 1]
            delta = rews[t] + 0.99 * nv * (1 - dones[t]) - values[t]
            last = delta + 0.99 * 0.95 * (1 - dones[t]) * last
            adv[t] = last
        returns = adv + torch.stack(values)
        X, A, LP = torch.cat(xs), torch.cat(acts), torch.cat(logps)
        ADV, RET = adv.reshape(-1), returns.reshape(-1)
        for _ in range(4):
            for idx in torch.randperm(len(X)).split(80):
                d = agent.dist(X[idx])
                ratio = (d.log_prob(A[idx]).sum(-1) - LP[idx]).exp()
                a_n = (ADV[idx] - ADV[idx].mean()) / (ADV[idx].std() + 1e-8)
                pg = -torch.min(ratio * a_n, ratio.clamp(0.8, 1.2) * a_n).mean()
                v_loss = 0.5 * (agent.critic(X[idx])[:, 0] - RET[idx]).pow(2).mean()
                opt.zero_grad()
                (pg + 0.5 * v_loss).backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
    env.close()
    return baseline, evaluate(agent, norm)


def test_cleanrl_style_ppo_improves_on_the_untrained_policy(small_store, monkeypatch):
    monkeypatch.setenv("LSP_DATA", str(small_store.path))        # Tracking finds its clips like every command
    torch.set_num_threads(1)
    before, after = train_ppo()
    assert after > 1.5 * before > 0, (before, after)
