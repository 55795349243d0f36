"""DDPG for goal-conditioned tasks (the learner used with HER), plus normalizers and checkpoints.

Paper, section "Learning algorithm" (subsection "Deep Deterministic Policy Gradients") and
Appendix "Neural network"; the authors' reference code is ddpg_agent_rrc.py, models.py and
mpi_utils/normalizer.py (Dai's hindsight-experience-replay, extended for the RRC).

Networks (reference models.py): actor pi(s, g) = max_action * tanh(MLP([o_norm, g_norm])) and
critic Q(s, g, a) = MLP([o_norm, g_norm, a / max_action]), both 3 x 256 ReLU, PyTorch default init.

One minibatch update (reference ddpg_agent_rrc.py `_update_network`), with target networks pi', Q'
(polyak averages):

    y   = clamp(r + gamma * Q'(s', g, pi'(s', g)), low / (1 - gamma), high / (1 - gamma))
    L_c = mean (Q(s, g, a) - y)^2                                  (critic loss)
    L_a = -mean Q(s, g, pi(s, g)) + action_l2 * mean (pi(s, g) / max_action)^2   (actor loss)

where (low, high) are the env's per-step reward bounds (e.g. paper position task low = -1 - 20 *
0.0675, high = 0; the reference code clamps to a hand-set -50 per sparse term instead, see the
README's "Deviations from the reference code" table, row clip_return), no terminal masking (the
episode is a time limit), and g_{t+1} = g_t (paper, "Goal trajectories"). Both losses use the
networks from before this minibatch: actor and critic backward -> (one grad sync) -> both Adam
steps (the reference's actor-then-critic order gives the same result). Targets are soft-updated once per
cycle (after the cycle's minibatches, as the reference code):

    theta' <- polyak * theta' + (1 - polyak) * theta,   polyak = 0.95.

Exploration (reference `_select_actions`): a = clip(pi(s, g) + noise_eps * max_action * N(0, I)),
then with probability random_eps the whole action is replaced by U(-max_action, max_action).

Workers (torch.distributed, any backend; gloo on CPU) start identical (broadcast_from_rank0) and
stay identical: cfg.sync = "params" averages the parameters after every update (the paper's
"weights are synchronized by averaging"), "grads" averages the gradients before each Adam step
(what the reference code does, up to a sum instead of a mean; README deviations table, row worker
sync). Normalizer statistics are averaged across workers in Normalizer.recompute_stats(). Everything
is a no-op in a single process.

Run `python ddpg.py --benchmark` to print update speed at batch 256 with the paper's networks.
"""

import argparse
import copy
import dataclasses
import hashlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

FORMAT = "ddpg-her-v1"


class UsageError(Exception):
    """A user mistake: one sentence naming the problem and the fix; CLIs print it and exit 2."""


def _distributed():
    """True when torch.distributed is initialised with more than one worker."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


# ------------------------------------------------------------------------------------------------
# Normalizer (reference mpi_utils/normalizer.py)
# ------------------------------------------------------------------------------------------------
class Normalizer:
    """Running mean / std normalizer: normalize(v) = clip((clip(v, +-clip_obs) - mean) / std, +-clip_range).

    Statistics (as the reference normalizer.py): total_sum and total_sumsq start at 0, total_count at 1
    (per dimension, a count VECTOR so that kt.py can carry a teacher's statistics for some dimensions only).
    update(x) accumulates local sums of clipped x; recompute_stats() averages the local sums over
    workers (all-reduce SUM / world_size when torch.distributed is initialised), adds them to the
    totals and sets

        mean = total_sum / total_count,   std = sqrt(max(eps^2, total_sumsq / total_count - mean^2)).
    """

    def __init__(self, size, eps=0.01, clip_range=5.0, clip_obs=200.0):
        self.size, self.eps, self.clip_range, self.clip_obs = int(size), eps, clip_range, clip_obs
        self.local_sum = np.zeros(self.size)
        self.local_sumsq = np.zeros(self.size)
        self.local_count = np.zeros(self.size)
        self.total_sum = np.zeros(self.size)
        self.total_sumsq = np.zeros(self.size)
        self.total_count = np.ones(self.size)
        self.mean = np.zeros(self.size)
        self.std = np.ones(self.size)
        self._mean32 = self.mean.astype(np.float32)
        self._std32 = self.std.astype(np.float32)

    def update(self, x):
        """Accumulate local sums of x [..., size] (clipped to +-clip_obs first)."""
        x = np.clip(np.asarray(x, dtype=np.float64).reshape(-1, self.size), -self.clip_obs, self.clip_obs)
        self.local_sum += x.sum(axis=0)
        self.local_sumsq += np.square(x).sum(axis=0)
        self.local_count += x.shape[0]

    def recompute_stats(self, average=None):
        """Fold the local sums into the totals (averaged over workers) and refresh mean / std.

        average: all-reduce across torch.distributed workers; None = when it is initialised.
        """
        local = np.stack([self.local_sum, self.local_sumsq, self.local_count])
        self.local_sum[:] = 0.0
        self.local_sumsq[:] = 0.0
        self.local_count[:] = 0.0
        if (_distributed() if average is None else average) and _distributed():
            t = torch.from_numpy(local)
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
            local = t.numpy() / dist.get_world_size()
        self.total_sum += local[0]
        self.total_sumsq += local[1]
        self.total_count += local[2]
        self.mean = self.total_sum / self.total_count
        self.std = np.sqrt(np.maximum(self.eps ** 2,
                                      self.total_sumsq / self.total_count - np.square(self.mean)))
        self._mean32 = self.mean.astype(np.float32)
        self._std32 = self.std.astype(np.float32)

    def normalize(self, v):
        """clip((clip(v, +-clip_obs) - mean) / std, +-clip_range), float32."""
        v = np.clip(np.asarray(v, dtype=np.float32), -self.clip_obs, self.clip_obs)
        return np.clip((v - self._mean32) / self._std32, -self.clip_range, self.clip_range)

    def state_dict(self):
        """Full state as a plain dict of float64 numpy arrays (totals, pending local sums, mean, std)."""
        return {"sum": self.total_sum.copy(), "sumsq": self.total_sumsq.copy(),
                "count": self.total_count.copy(), "mean": self.mean.copy(), "std": self.std.copy(),
                "local_sum": self.local_sum.copy(), "local_sumsq": self.local_sumsq.copy(),
                "local_count": self.local_count.copy(),
                "eps": float(self.eps), "clip_range": float(self.clip_range),
                "clip_obs": float(self.clip_obs)}

    def load_state_dict(self, d):
        """Load a state_dict() (numpy arrays, tensors or lists); mean / std are recomputed from the sums."""
        def arr(k, default):
            v = d.get(k)
            return default.copy() if v is None else np.asarray(v, dtype=np.float64).reshape(-1).copy()

        for k in ("sum", "sumsq", "count"):
            if k not in d:
                raise UsageError(f"normalizer state lacks '{k}'; load a state written by "
                                 "Normalizer.state_dict().")
        if np.asarray(d["sum"]).size != self.size:
            raise UsageError(f"normalizer state has {np.asarray(d['sum']).size} dimensions but this "
                                  f"normalizer has {self.size}; use a checkpoint for the same task.")
        self.total_sum, self.total_sumsq, self.total_count = (arr("sum", None), arr("sumsq", None),
                                                              arr("count", None))
        zeros = np.zeros(self.size)
        self.local_sum, self.local_sumsq, self.local_count = (arr("local_sum", zeros),
                                                              arr("local_sumsq", zeros),
                                                              arr("local_count", zeros))
        self.eps = float(d.get("eps", self.eps))
        self.clip_range = float(d.get("clip_range", self.clip_range))
        self.clip_obs = float(d.get("clip_obs", self.clip_obs))
        self.mean = self.total_sum / self.total_count
        self.std = np.sqrt(np.maximum(self.eps ** 2,
                                      self.total_sumsq / self.total_count - np.square(self.mean)))
        self._mean32 = self.mean.astype(np.float32)
        self._std32 = self.std.astype(np.float32)


# ------------------------------------------------------------------------------------------------
# Networks (reference models.py)
# ------------------------------------------------------------------------------------------------
def _mlp(n_in, n_out, hidden=256, layers=3):
    """Linear(n_in, h), ReLU, [Linear(h, h), ReLU] * (layers - 1), Linear(h, n_out)."""
    mods, d = [], n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


class Actor(nn.Module):
    """pi(s, g) = max_action * tanh(MLP([o_norm, g_norm])); first layer self.net[0]."""

    def __init__(self, obs_dim, goal_dim, act_dim, max_action, hidden=256):
        super().__init__()
        self.max_action = float(max_action)
        self.net = _mlp(obs_dim + goal_dim, act_dim, hidden)

    def forward(self, x):
        """x = [o_norm, g_norm] of shape [B, obs + goal] -> actions [B, act]."""
        return self.max_action * torch.tanh(self.net(x))


class Critic(nn.Module):
    """Q(s, g, a) = MLP([o_norm, g_norm, a / max_action]) -> [B, 1]; first layer self.net[0]."""

    def __init__(self, obs_dim, goal_dim, act_dim, max_action, hidden=256):
        super().__init__()
        self.max_action = float(max_action)
        self.net = _mlp(obs_dim + goal_dim + act_dim, 1, hidden)

    def forward(self, x, a):
        """x = [o_norm, g_norm], a = actions (unscaled) -> Q values [B, 1]."""
        return self.net(torch.cat([x, a / self.max_action], dim=-1))


# ------------------------------------------------------------------------------------------------
# DDPG
# ------------------------------------------------------------------------------------------------
@dataclass
class DDPGConfig:
    """DDPG settings; defaults are the paper's (Appendix "Hyper-parameter") and the reference arguments.py."""

    gamma: float = 0.98
    """discount factor"""
    lr_actor: float = 1e-3
    """Adam learning rate of the actor"""
    lr_critic: float = 1e-3
    """Adam learning rate of the critic"""
    polyak: float = 0.95
    """target update theta' <- polyak theta' + (1 - polyak) theta, once per cycle"""
    action_l2: float = 1.0
    """weight of the action penalty mean((pi / max_action)^2) in the actor loss"""
    batch_size: int = 256
    """minibatch size of one update"""
    noise_eps: float = 0.2
    """exploration Gaussian std as a fraction of max_action"""
    random_eps: float = 0.3
    """probability of a uniformly random exploration action"""
    clip_obs: float = 200.0
    """observations and goals are clipped to +-clip_obs before normalising"""
    clip_range: float = 5.0
    """normalised inputs are clipped to +-clip_range"""
    norm_eps: float = 0.01
    """lower bound of the normalizer std"""
    hidden: int = 256
    """width of the 3 hidden layers of actor and critic"""
    sync: str = "params"
    """worker sync: "params" (average parameters after every update) or "grads" (average gradients)"""


class DDPG:
    """DDPG agent for goal-conditioned tasks (see the module docstring for the math).

    reward_bounds: (low, high) per-step reward bounds; the target is clamped to
    [low / (1 - gamma), high / (1 - gamma)] (README deviations table, row clip_return); None = no clamp.
    """

    def __init__(self, obs_dim, goal_dim, act_dim, max_action, cfg=None, reward_bounds=None):
        self.cfg = DDPGConfig() if cfg is None else cfg
        if self.cfg.sync not in ("params", "grads"):
            raise ValueError(f"sync must be 'params' or 'grads', got {self.cfg.sync!r}.")
        c = self.cfg
        self.dims = {"obs": int(obs_dim), "goal": int(goal_dim), "action": int(act_dim)}
        self.max_action = float(max_action)
        self.actor = Actor(obs_dim, goal_dim, act_dim, max_action, c.hidden)
        self.critic = Critic(obs_dim, goal_dim, act_dim, max_action, c.hidden)
        self.actor_target = Actor(obs_dim, goal_dim, act_dim, max_action, c.hidden)
        self.critic_target = Critic(obs_dim, goal_dim, act_dim, max_action, c.hidden)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=c.lr_actor)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=c.lr_critic)
        self.o_norm = Normalizer(obs_dim, c.norm_eps, c.clip_range, c.clip_obs)
        self.g_norm = Normalizer(goal_dim, c.norm_eps, c.clip_range, c.clip_obs)
        self.reward_bounds = (None if reward_bounds is None
                              else (float(reward_bounds[0]), float(reward_bounds[1])))
        if self.reward_bounds is None:
            self.clip_return = (-float("inf"), float("inf"))
        else:
            self.clip_return = (self.reward_bounds[0] / (1.0 - c.gamma),
                                self.reward_bounds[1] / (1.0 - c.gamma))

    # -- inputs ----------------------------------------------------------------------------------
    def _inputs(self, obs, g):
        """[o_norm, g_norm] as a float32 tensor [B, obs + goal]."""
        return torch.from_numpy(np.concatenate([self.o_norm.normalize(obs), self.g_norm.normalize(g)],
                                               axis=-1))

    def _check(self, obs, g):
        obs, g = np.asarray(obs, dtype=np.float32), np.asarray(g, dtype=np.float32)
        if (obs.shape[-1:] != (self.dims["obs"],) or g.shape[-1:] != (self.dims["goal"],)
                or obs.shape[:-1] != g.shape[:-1]):
            raise ValueError(f"act() got obs {obs.shape} and goal {g.shape} but the agent expects "
                             f"[..., {self.dims['obs']}] and [..., {self.dims['goal']}]; "
                             "pass matching arrays.")
        return obs, g

    # -- acting (reference _select_actions) ------------------------------------------------------
    def act(self, obs, g, explore=False, noise_eps=None, random_eps=None, rng=None):
        """Action(s) for obs [., obs_dim], g [., goal_dim] (batched or single), float32 numpy.

        explore=True: a = clip(pi + noise_eps * max_action * N(0, I), +-max_action), then with
        probability random_eps (one draw per action vector) a ~ U(-max_action, max_action)^act.
        """
        obs, g = self._check(obs, g)
        single = obs.ndim == 1
        obs2, g2 = obs.reshape(1, -1) if single else obs, g.reshape(1, -1) if single else g
        with torch.no_grad():
            a = self.actor(self._inputs(obs2, g2)).numpy()
        if explore:
            rng = np.random.default_rng() if rng is None else rng
            noise_eps = self.cfg.noise_eps if noise_eps is None else noise_eps
            random_eps = self.cfg.random_eps if random_eps is None else random_eps
            m = self.max_action
            a = np.clip(a + noise_eps * m * rng.standard_normal(a.shape), -m, m)
            rand = rng.random(a.shape[0]) < random_eps
            a = np.where(rand[:, None], rng.uniform(-m, m, size=a.shape), a)
        a = a.astype(np.float32)
        return a[0] if single else a

    def update_normalizer(self, transitions):
        """o_norm <- obs, g_norm <- (HER-relabelled) g of `transitions`, then recompute_stats()."""
        self.o_norm.update(transitions["obs"])
        self.g_norm.update(transitions["g"])
        self.o_norm.recompute_stats()
        self.g_norm.recompute_stats()

    # -- learning (reference _update_network) ----------------------------------------------------
    def update(self, batch):
        """One minibatch update from a HER batch dict (obs, g, actions, obs_next, g_next, r).

        Returns dict(actor_loss, critic_loss, q_mean) as floats. Syncs workers per cfg.sync.
        """
        c = self.cfg
        x = self._inputs(batch["obs"], batch["g"])
        x_next = self._inputs(batch["obs_next"], batch["g_next"])
        a = torch.from_numpy(np.asarray(batch["actions"], dtype=np.float32))
        r = torch.from_numpy(np.asarray(batch["r"], dtype=np.float32).reshape(-1, 1))
        with torch.no_grad():
            q_next = self.critic_target(x_next, self.actor_target(x_next))
            y = (r + c.gamma * q_next).clamp(self.clip_return[0], self.clip_return[1])
        q = self.critic(x, a)
        critic_loss = (y - q).pow(2).mean()
        pi = self.actor(x)
        self.critic.requires_grad_(False)  # the actor loss needs dQ/da only, not dQ/dtheta_critic
        q_pi = self.critic(x, pi)
        self.critic.requires_grad_(True)
        actor_loss = -q_pi.mean() + c.action_l2 * (pi / self.max_action).pow(2).mean()
        # Both losses are computed from the same pre-update networks, so both gradients can be taken
        # before either step: one all-reduce for both under --sync grads.
        self.actor_optim.zero_grad(set_to_none=True)
        self.critic_optim.zero_grad(set_to_none=True)
        actor_loss.backward()
        critic_loss.backward()
        if c.sync == "grads" and _distributed():
            average_gradients(self.actor, self.critic)
        self.actor_optim.step()
        self.critic_optim.step()
        if c.sync == "params" and _distributed():
            average_parameters(self.actor, self.critic)
        return {"actor_loss": actor_loss.item(), "critic_loss": critic_loss.item(),
                "q_mean": q.detach().mean().item()}

    def soft_update(self):
        """theta' <- polyak theta' + (1 - polyak) theta for actor and critic (once per cycle)."""
        with torch.no_grad():
            for net, tgt in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                tp, sp = list(tgt.parameters()), list(net.parameters())
                torch._foreach_mul_(tp, self.cfg.polyak)
                torch._foreach_add_(tp, sp, alpha=1.0 - self.cfg.polyak)

    # -- state -----------------------------------------------------------------------------------
    def state_dict(self):
        """Networks, targets, optimizers and full normalizer states (the checkpoint's learner part)."""
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_optim": self.actor_optim.state_dict(), "critic_optim": self.critic_optim.state_dict(),
                "o_norm": self.o_norm.state_dict(), "g_norm": self.g_norm.state_dict()}

    def load_state_dict(self, d):
        """Load a state_dict() or a whole checkpoint dict; missing targets copy the online nets,
        missing optimizer states leave fresh optimizers (slim checkpoints)."""
        dims = d.get("dims")
        if dims is not None and {k: int(v) for k, v in dims.items()} != self.dims:
            raise UsageError(f"checkpoint dims {dict(dims)} do not match the agent's {self.dims}; "
                                  "use a checkpoint trained on the same task.")
        for k in ("actor", "critic", "o_norm", "g_norm"):
            if k not in d:
                raise UsageError(f"checkpoint lacks '{k}'; use a checkpoint written by train.py.")
        try:
            self.actor.load_state_dict(d["actor"])
            self.critic.load_state_dict(d["critic"])
            self.actor_target.load_state_dict(d.get("actor_target") or d["actor"])
            self.critic_target.load_state_dict(d.get("critic_target") or d["critic"])
            if d.get("actor_optim"):
                self.actor_optim.load_state_dict(d["actor_optim"])
            if d.get("critic_optim"):
                self.critic_optim.load_state_dict(d["critic_optim"])
        except (RuntimeError, KeyError, ValueError) as e:
            raise UsageError(f"checkpoint networks do not fit this agent ({str(e).splitlines()[0]}); "
                                  "use a checkpoint with the same network sizes.") from None
        self.o_norm.load_state_dict(d["o_norm"])
        self.g_norm.load_state_dict(d["g_norm"])


# ------------------------------------------------------------------------------------------------
# Worker sync (torch.distributed; no-ops in one process)
# ------------------------------------------------------------------------------------------------
def _flat_all_reduce_mean(tensors):
    """Average a list of tensors in place across workers with one all-reduce."""
    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    i = 0
    for t in tensors:
        n = t.numel()
        t.copy_(flat[i:i + n].view_as(t))
        i += n


def average_parameters(*modules):
    """theta <- mean over workers of theta, for every parameter of `modules` (the paper's sync)."""
    if not _distributed():
        return
    with torch.no_grad():
        _flat_all_reduce_mean([p.data for m in modules for p in m.parameters()])


def average_gradients(*modules):
    """grad <- mean over workers of grad (call between backward() and the optimizer step)."""
    if not _distributed():
        return
    ps = [p for m in modules for p in m.parameters()]
    for p in ps:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    _flat_all_reduce_mean([p.grad for p in ps])


def broadcast_from_rank0(agent):
    """Make every worker start identical: broadcast networks, targets and normalizers from rank 0.

    Call once on every worker after building (and possibly loading) the agent (the reference
    code's sync_networks).
    """
    if not _distributed():
        return
    with torch.no_grad():
        ts = [p.data for m in (agent.actor, agent.critic, agent.actor_target, agent.critic_target)
              for p in m.parameters()]
        flat = torch.cat([t.reshape(-1) for t in ts])
        dist.broadcast(flat, src=0)
        i = 0
        for t in ts:
            t.copy_(flat[i:i + t.numel()].view_as(t))
            i += t.numel()
    for norm in (agent.o_norm, agent.g_norm):
        s = torch.from_numpy(np.stack([norm.total_sum, norm.total_sumsq, norm.total_count]))
        dist.broadcast(s, src=0)
        sd = norm.state_dict()
        sd["sum"], sd["sumsq"], sd["count"] = s[0].numpy(), s[1].numpy(), s[2].numpy()
        norm.load_state_dict(sd)


def parameters_fingerprint(agent):
    """All network and target parameters as one float64 numpy vector (for identity checks)."""
    return torch.cat([p.detach().reshape(-1).double()
                      for m in (agent.actor, agent.critic, agent.actor_target, agent.critic_target)
                      for p in m.parameters()]).numpy()


# ------------------------------------------------------------------------------------------------
# Checkpoints (one format, loaded with torch.load(weights_only=True))
# ------------------------------------------------------------------------------------------------
def _plain(x):
    """numpy arrays / scalars -> lists / Python scalars, recursively (weights_only-loadable)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_plain(v) for v in x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def build_checkpoint(agent, task=None, env_id=None, epoch=0, env_steps=0, config=None, rng=None,
                     metrics=None):
    """The ddpg-her-v1 checkpoint dict of `agent` (a snapshot: tensors are copied) plus run metadata.

    Keys: format, task ('position' | 'pro' | None), env_id (a gymnasium id or None), dims
    {obs, goal, action}, max_action, the agent's state_dict() (actor, critic, targets, optimizers,
    o_norm, g_norm), epoch, env_steps, config (the run's settings), ddpg_config, metrics and, when
    given, rng (RNG states for an exact resume). Values are plain Python / tensors (weights-only).
    """
    ckpt = {"format": FORMAT, "task": task, "env_id": env_id, "dims": dict(agent.dims),
            "max_action": agent.max_action, **copy.deepcopy(agent.state_dict()), "epoch": int(epoch),
            "env_steps": int(env_steps), "config": dict(config or {}),
            "ddpg_config": dataclasses.asdict(agent.cfg), "metrics": dict(metrics or {})}
    if rng is not None:
        ckpt["rng"] = rng
    return ckpt


def save_checkpoint(path, ckpt):
    """Write `ckpt` atomically: torch.save to a temp file in the same folder, then os.replace."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(_plain(ckpt), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


_DIM_NAMES = {"obs": "observation", "goal": "goal", "action": "action"}
CHECKPOINT_FIX = "pass a checkpoint.pt written by train.py"  # the fix every checkpoint refusal names


def load_checkpoint(path, *, what="checkpoint", task=None, env_id=None, dims=None, max_action=None):
    """The one checkpoint gate: load a ddpg-her-v1 checkpoint and check it fits the caller.

    path: a file (untrusted: torch.load(weights_only=True)) or an already loaded checkpoint dict.
    what: how messages name it (e.g. "--teacher"). task: the task name it must have been trained on,
    or a tuple of accepted names; env_id: likewise for a gymnasium id; dims: required sizes, e.g.
    {"goal": 3}; max_action: required action bound. Always checked: the format, the keys a Policy
    needs, and that the first layers of actor and critic take obs + goal (+ action) inputs.
    Raises UsageError (one sentence: the problem and the fix) when anything does not fit.
    """
    name = what if isinstance(path, dict) else f"{what} {os.fspath(path)}"
    fix = CHECKPOINT_FIX
    ckpt = path if isinstance(path, dict) else _read_checkpoint(os.fspath(path), name)[0]
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise UsageError(f"{name} is not a {FORMAT} checkpoint (found {found!r}); {fix}.")
    missing = [k for k in ("dims", "max_action", "actor", "critic", "o_norm", "g_norm") if k not in ckpt]
    if missing:
        raise UsageError(f"{name} lacks {', '.join(missing)}; {fix}.")
    for key, want in (("task", task), ("env_id", env_id)):
        accepted = want if isinstance(want, tuple) else (want,)
        if want is not None and ckpt.get(key) not in accepted:
            trained_on = ckpt.get("env_id") or ckpt.get("task")
            raise UsageError(f"{name} was trained on {trained_on!r}, "
                             f"not on {' or '.join(map(repr, accepted))}; "
                             f"pass a checkpoint trained with --{key.replace('_', '-')} {accepted[0]}.")
    have = ckpt["dims"] if isinstance(ckpt["dims"], dict) else {}
    for key, need in {"obs": None, "goal": None, "action": None, **(dims or {})}.items():
        got = have.get(key)
        if not isinstance(got, int) or (need is not None and got != need):
            raise UsageError(f"{name} has a {got}-D {_DIM_NAMES[key]}"
                             f"{f' but {need}-D is needed' if need else ''}; "
                             f"pass a checkpoint trained with the same {_DIM_NAMES[key]} layout.")
    if max_action is not None and not np.isclose(float(ckpt["max_action"]), float(max_action)):
        raise UsageError(f"{name} has max_action {ckpt['max_action']} but {max_action} is needed; pass a "
                         "checkpoint trained with the same action bounds.")
    for net, n_in in (("actor", have["obs"] + have["goal"]),
                      ("critic", have["obs"] + have["goal"] + have["action"])):
        w = ckpt[net].get("net.0.weight") if isinstance(ckpt[net], dict) else None
        if tuple(getattr(w, "shape", ()))[1:] != (n_in,):
            raise UsageError(f"{name}: its {net}'s first layer does not take the {n_in} inputs its dims "
                             f"say; {fix}.")
    return ckpt


def load_checkpoint_sha256(path, *, what="checkpoint", **checks):
    """load_checkpoint of a file read once, and the sha256 of the very bytes it was loaded from:
    (ckpt, sha256 hex). The weights and the hash cannot disagree, whatever happens to the file later."""
    name = f"{what} {os.fspath(path)}"
    ckpt, sha256 = _read_checkpoint(os.fspath(path), name)
    return load_checkpoint(ckpt, what=name, **checks), sha256


def _read_checkpoint(path, name, fix=CHECKPOINT_FIX):
    """torch.load(weights_only=True) of an untrusted file read once into memory: (checkpoint, sha256
    of its bytes); every failure becomes a UsageError."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        raise UsageError(f"{name} does not exist or cannot be read; {fix}.") from None
    try:
        with warnings.catch_warnings():  # e.g. "pickle protocol 4" notes about foreign files
            warnings.simplefilter("ignore")
            ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - foreign pickles, truncated or corrupted files fail in many ways
        raise UsageError(f"{name} is unreadable ({type(e).__name__}: truncated, corrupted or not a "
                         f"weights-only torch file); {fix}.") from None
    return ckpt, hashlib.sha256(data).hexdigest()


def slim_checkpoint(ckpt):
    """A copy of `ckpt` without optimizers, targets and RNG states (for pretrained/ policies)."""
    drop = {"actor_optim", "critic_optim", "actor_target", "critic_target", "rng"}
    return {k: v for k, v in ckpt.items() if k not in drop}


class Policy:
    """Deterministic actor plus normalizers: Policy(obs_dict) -> action (evaluate.py, kt.py teachers)."""

    def __init__(self, actor, o_norm, g_norm, dims, max_action):
        self.actor, self.o_norm, self.g_norm = actor.eval(), o_norm, g_norm
        self.dims, self.max_action = dims, float(max_action)

    @classmethod
    def from_checkpoint(cls, ckpt):
        """Build from a checkpoint dict or a path to one (checked by load_checkpoint)."""
        ckpt = load_checkpoint(ckpt)
        dims = {k: int(v) for k, v in ckpt["dims"].items()}
        hidden = int(ckpt.get("ddpg_config", {}).get("hidden", DDPGConfig.hidden))
        actor = Actor(dims["obs"], dims["goal"], dims["action"], ckpt["max_action"], hidden)
        try:
            actor.load_state_dict(ckpt["actor"])
        except RuntimeError as e:
            raise UsageError(f"checkpoint actor does not fit its dims ({str(e).splitlines()[0]}); "
                             "pass a checkpoint written by train.py.") from None
        for p in actor.parameters():
            p.requires_grad_(False)
        o_norm, g_norm = Normalizer(dims["obs"]), Normalizer(dims["goal"])
        o_norm.load_state_dict(ckpt["o_norm"])
        g_norm.load_state_dict(ckpt["g_norm"])
        return cls(actor, o_norm, g_norm, dims, ckpt["max_action"])

    def act(self, obs, g):
        """Deterministic pi(obs, g) for obs [., obs], g [., goal] numpy -> float32 action(s)."""
        obs, g = np.asarray(obs, dtype=np.float32), np.asarray(g, dtype=np.float32)
        if obs.shape[-1:] != (self.dims["obs"],) or g.shape[-1:] != (self.dims["goal"],):
            raise ValueError(f"policy got obs {obs.shape} and goal {g.shape} but expects "
                             f"[..., {self.dims['obs']}] "
                             f"and [..., {self.dims['goal']}]; use a policy trained for this task.")
        x = np.concatenate([self.o_norm.normalize(obs), self.g_norm.normalize(g)], axis=-1)
        with torch.no_grad():
            return self.actor(torch.from_numpy(x)).numpy().astype(np.float32)

    def __call__(self, obs_dict):
        """Action for one env observation dict (keys observation, desired_goal)."""
        return self.act(obs_dict["observation"], obs_dict["desired_goal"])


# ------------------------------------------------------------------------------------------------
# Benchmark
# ------------------------------------------------------------------------------------------------
# the paper's position task: observation, goal and action sizes, max torque (Nm), reward bounds
BENCH_DIMS, BENCH_MAX_ACTION, BENCH_REWARD_BOUNDS = (41, 3, 9), 0.397, (-2.35, 0.0)
BENCH_T = 90  # agent steps per training episode


def _bench_agent(cfg):
    return DDPG(*BENCH_DIMS, BENCH_MAX_ACTION, cfg, reward_bounds=BENCH_REWARD_BOUNDS)


def _bench_batch(rng, n, leading=()):
    """Random obs, goals, actions (and next obs, rewards when leading == ()) of the benchmark dims."""
    obs_dim, goal_dim, act_dim = BENCH_DIMS
    m = BENCH_MAX_ACTION
    return {"obs": rng.standard_normal((n, *leading, obs_dim), np.float32),
            "g": rng.standard_normal((n, *leading, goal_dim), np.float32),
            "actions": rng.uniform(-m, m, (n, *leading, act_dim)).astype(np.float32),
            "obs_next": rng.standard_normal((n, obs_dim), np.float32), "r": -np.ones(n, np.float32)}


def benchmark(n=300, batch_size=256, seed=0):
    """Updates per second at batch 256 with the paper's networks (one thread), with and without
    HER sampling from a full-size buffer slice."""
    import her

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    agent = _bench_agent(DDPGConfig(batch_size=batch_size))
    obs_dim, goal_dim, act_dim = BENCH_DIMS
    buf = her.ReplayBuffer(BENCH_T, obs_dim, goal_dim, act_dim, size=200 * BENCH_T, rng=rng)
    ep = _bench_batch(rng, 200, (BENCH_T,))
    buf.store({"obs": rng.standard_normal((200, BENCH_T + 1, obs_dim)),
               "ag": rng.standard_normal((200, BENCH_T + 1, goal_dim)), "g": ep["g"],
               "actions": ep["actions"]})
    mask = np.array([True, True, False])

    def reward_fn(ag, g, info):
        return -(np.linalg.norm(ag[..., :2] - g[..., :2], axis=-1) > 0.02).astype(np.float32)

    def her_batch():
        return buf.sample(batch_size, 0.8, mask, 30, reward_fn)

    def per_second(fn, reps):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return round(reps / (time.perf_counter() - t0), 1)

    batch = her_batch()
    per_second(lambda: agent.update(batch), 20)  # warm-up
    obs, g = rng.standard_normal(obs_dim).astype(np.float32), rng.standard_normal(goal_dim).astype(np.float32)
    return {"threads": torch.get_num_threads(), "batch_size": batch_size,
            "updates_per_s": per_second(lambda: agent.update(batch), n),
            "updates_per_s_with_her_sampling": per_second(lambda: agent.update(her_batch()), n),
            "single_act_per_s": per_second(lambda: agent.act(obs, g, explore=True, rng=rng), 2000)}


def _benchmark_worker(rank, world, init_file, n, out_file):
    """One worker of benchmark_sync: timed updates with each sync mode on rank-dependent data."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        b = _bench_batch(np.random.default_rng(rank), 256)
        b["g_next"] = b["g"]
        res = {}
        for sync in ("params", "grads"):
            agent = _bench_agent(DDPGConfig(sync=sync))
            broadcast_from_rank0(agent)
            for _ in range(10):
                agent.update(b)
            dist.barrier()
            t0 = time.perf_counter()
            for _ in range(n):
                agent.update(b)
            dist.barrier()
            res[f"updates_per_s_{world}_workers_sync_{sync}"] = round(n / (time.perf_counter() - t0), 1)
        if rank == 0:
            with open(out_file, "w") as f:
                json.dump(res, f)
    finally:
        dist.destroy_process_group()


def benchmark_sync(world=2, n=200):
    """Updates/s per worker with `world` local gloo workers, for sync "params" and "grads"."""
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "result.json")
        mp.start_processes(_benchmark_worker, args=(world, os.path.join(d, "init"), n, out), nprocs=world,
                           join=True, start_method="spawn")
        with open(out) as f:
            return json.load(f)


def main(argv=None):
    p = argparse.ArgumentParser(description="DDPG learner for HER (import it). "
                                "--benchmark prints update speed.")
    p.add_argument("--benchmark", action="store_true",
                   help="print updates/s at batch 256, paper networks, 1 thread")
    p.add_argument("--updates", type=int, default=300, help="number of timed updates for --benchmark")
    p.add_argument("--workers", type=int, default=1,
                   help="with --benchmark: also time N local gloo workers syncing params / grads")
    p.add_argument("--slim", nargs=2, metavar=("SRC", "DST"),
                   help="write SRC's actor, critic and normalizers (no optimizers, targets, RNG) to DST")
    args = p.parse_args(argv)
    if args.slim:
        try:
            save_checkpoint(args.slim[1], slim_checkpoint(load_checkpoint(args.slim[0])))
        except UsageError as e:
            print(f"ddpg.py: error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.slim[1]} ({os.path.getsize(args.slim[1]) / 1e6:.1f} MB)")
        return 0
    if not args.benchmark:
        p.print_help()
        return 0
    if args.updates < 1:
        p.error("--updates must be at least 1")
    if args.workers < 1:
        p.error("--workers must be at least 1")
    torch.set_num_threads(1)
    res = benchmark(n=args.updates)
    if args.workers > 1:
        res.update(benchmark_sync(args.workers, args.updates))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
