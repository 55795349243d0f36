"""Train DDPG + HER on the TriFingerPro cube tasks with N workers that average their updates.

Paper, sections "Learning algorithm" and "Train, test, and evaluate". One worker = one process with
its own env, replay buffer and RNG (seed + rank). All workers run the same loop (`worker`, below)
and stay identical: after every minibatch update the parameters (or, with `--sync grads`, the
gradients before each Adam step) are averaged over all workers with torch.distributed (gloo), and
the normalizer statistics are merged (ddpg.py does both).

Epoch, per worker (the paper's hyperparameters):

    for cycle in 1..50:
        2 exploration episodes (a = pi(s, g) + 0.2 a_max N(0, I), 30 % uniform actions)
        store them; normalizer update from HER-sampled transitions of these episodes
        40 x { HER minibatch of 256, rewards (Eq. 3-6) recomputed for the relabelled goals
               -> critic / actor Adam step -> average over workers }
        soft target update  theta' <- 0.95 theta' + 0.05 theta
    10 deterministic test episodes, also stored and fed to the normalizer (the paper's 90/10 split)
    success rate = is_success at the last step of the test episodes, averaged over all workers
    test score   = mean over test episodes of the summed official RRC cost (info['rrc_score'], Eq. 1)

One transition's way through the code:

    env.step(a)                      env.py     obs, achieved goal ag, goal g        (90 per episode)
      -> rollout                     train.py   episode arrays obs / ag / g / actions
      -> ReplayBuffer.store          her.py     one slot per episode (random overwrite when full)
      -> sample_her_transitions      her.py     g -> future ag of the same goal window (p = 0.8)
      -> env.compute_reward          env.py     r = r_xy + r_z for the relabelled goal (Eq. 3-4)
      -> DDPG.update                 ddpg.py    critic and actor Adam steps on normalized inputs
      -> average over workers        ddpg.py    all-reduce of parameters (or gradients)

With the paper's settings a worker collects 9,000 exploration and 900 test steps per epoch; the
paper's 300 epochs x 8 workers are 21.6 M steps and 15,000 target updates.

Runs survive stops: every epoch writes checkpoint.pt and appends the epoch's episodes to each
worker's replay buffer on disk (runs/<name>/buffers/, her.save_buffer), so `--resume` continues
with the same experience. SIGTERM / SIGINT, `--hours H` or `--deadline HH:MM` stop a run cleanly.

Usage (one machine; train.py spawns the workers itself, default one per CPU core):

    python train.py --preset position                 # the paper's position task, 300 epochs
    python train.py --preset fig2-iii --quick         # a few minutes on 2 cores
    python train.py --resume runs/position-s123       # continue a stopped run (with its buffers)
    python train.py --preset position --physics fast --hours 2.5   # fast physics, stop in time
    python train.py --preset dr-tune --init-from pretrained/position.pt
    python train.py --preset pro-collect --teacher pretrained/kt-teacher.pt
    python train.py --env-id FetchReach-v4 --env-module gymnasium_robotics
    python train.py --benchmark                       # env steps/s: 8 agents as 2 and 8 workers, 2 agents

Several machines (every node runs the same command; --run-dir must be a shared folder, or only node
0's run dir gets the files):

    torchrun --nnodes 2 --nproc-per-node 4 --rdzv-backend c10d --rdzv-endpoint HOST0:29500 \\
        train.py --preset position --run-dir /shared/runs --name position-8w

Under torchrun (RANK / WORLD_SIZE set) --workers is ignored: the world is torchrun's.
"""

import argparse
import contextlib
import csv
import dataclasses
import datetime
import importlib
import json
import math
import os
import queue
import random
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
import typing
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import ddpg
import her
from ddpg import UsageError  # the one user-error type: one sentence, exit code 2


# ------------------------------------------------------------------------------------- settings
def arg(default, help):
    """A Config field with its --help text (the CLI is built from the fields, build_parser)."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclass
class Config:
    """Settings of one training run (defaults = the paper's position task, appendix Table of
    hyperparameters)."""

    preset: str = arg("position", "named configuration from PRESETS (applied first; explicit flags override "
                                  "it)")
    quick: bool = arg(False, "shrink the run (QUICK: 2 epochs of 5 cycles) so it finishes in a few minutes on"
                             " 2 cores")
    name: str | None = arg(None, "run name: files go to <run-dir>/<name>/ (default: <preset>[-quick]-s<seed>,"
                                 " made unique)")
    run_dir: str = arg("runs", "folder that holds the runs")
    seed: int = arg(123, "base seed; worker `rank` uses seed + rank for python, numpy, torch and its env ")
    workers: int = arg(os.cpu_count() or 1, "number of worker processes on this machine (default: one per CPU"
                                            " core; with --agents N the most cores that divide N; ignored "
                                            "by torchrun)")
    agents: int = arg(0, "the paper's N agents on any number of workers: --rollouts, --batch-size, "
                         "--test-rollouts and --buffer-size are per agent and split over the workers, one "
                         "Adam step on all N x batch samples (--sync grads); 0: one agent per worker")
    task: str = arg("position", "cube task: 'position' (Move Cube on Trajectory) or 'pro' (Move Cube on "
                                "Trajectory Pro)")
    reward: str = arg("paper", "reward variant of Figure 2: 'paper' (r_xy + r_z, HER on xy), 'xyz_z', "
                               "'sparse' or 'dis'")
    domain_randomization: bool = arg(False, "randomize physics and add observation / action noise (paper, "
                                            "\"Domain randomization\")")
    xy_threshold: float = arg(0.02, "r_xy success radius in m (Eq. 3; the reference code used 0.016)")
    ori_threshold: float = arg(0.384, "r_ori threshold in rad (Eq. 5, 22 deg; the reference Pro script used "
                                      "0.5236 = 30 deg)")
    start_yaw_walk: bool = arg(False, "start yaw as the authors' code draws it, a random walk over each "
                               "worker's resets (z += N(0, 1), yaw = 2 atan(z)); default: a fresh "
                               "2 atan(N(0, 1)) per episode")
    reset_mode: str = arg("exact", "env reset: 'exact' (rebuild the world, as the reference: each episode "
                                   "as a fresh env's) or 'inplace' (reset body states; keeps contact caches)")
    physics: str = arg("official", "collision geometry: 'official' (trifinger_simulation's) or 'fast' "
                                   "(coarser hulls, env.py); may change between resumes")
    robot: str = arg("current", "finger URDF: 'current' (robot_properties_fingers 2.0.2) or 'rrc2021' (the "
                                "2021 fingertip inertials)")
    env_id: str | None = arg(None, "train on this registered gymnasium goal env instead of the cube task")
    env_module: str | None = arg(None, "python module to import before gymnasium.make(env_id) (e.g. "
                                       "gymnasium_robotics)")
    epochs: int = arg(300, "training epochs (paper: 300 position, 500 pro, 100 for DR tuning)")
    cycles: int = arg(50, "cycles per epoch; each ends with one soft target update")
    rollouts: int = arg(2, "exploration episodes per worker per cycle")
    batches: int = arg(40, "minibatch updates per cycle")
    test_rollouts: int = arg(10, "deterministic test episodes per worker per epoch (stored in the buffer "
                                 "too)")
    batch_size: int = arg(ddpg.DDPGConfig.batch_size, "minibatch size (transitions)")
    buffer_size: int = arg(1_000_000, "replay buffer capacity per worker (transitions)")
    future_p: float = arg(0.8, "HER relabel probability, 1 - 1/(1 + replay_k) with replay_k = 4; 0 switches "
                               "HER off")
    gamma: float = arg(ddpg.DDPGConfig.gamma, "discount factor")
    lr_actor: float = arg(ddpg.DDPGConfig.lr_actor, "actor Adam learning rate")
    lr_critic: float = arg(ddpg.DDPGConfig.lr_critic, "critic Adam learning rate")
    polyak: float = arg(ddpg.DDPGConfig.polyak, "target networks: theta' <- polyak theta' + (1 - polyak) "
                                                "theta, once per cycle")
    action_l2: float = arg(ddpg.DDPGConfig.action_l2, "weight of the actor's action penalty mean((a / "
                                                      "a_max)^2)")
    noise_eps: float = arg(ddpg.DDPGConfig.noise_eps, "exploration Gaussian noise std as a fraction of "
                                                      "max_action")
    random_eps: float = arg(ddpg.DDPGConfig.random_eps, "probability of a uniformly random exploration "
                                                        "action")
    clip_obs: float = arg(ddpg.DDPGConfig.clip_obs, "observations and goals are clipped to +-clip_obs before "
                                                    "normalizing")
    clip_range: float = arg(ddpg.DDPGConfig.clip_range, "normalized inputs are clipped to +-clip_range")
    sync: str = arg(ddpg.DDPGConfig.sync, "worker sync after every update: 'params' (average weights, paper) "
                                          "or 'grads' (average grads)")
    init_from: str | None = arg(None, "start from this checkpoint's weights, optimizers and normalizers (DR "
                                      "tuning); epochs restart at 0")
    resume: str | None = arg(None, "continue the run in this folder from its checkpoint.pt (its config.json; "
                                   "given flags override)")
    refill_episodes: int = arg(0, "--resume: a worker whose restored buffer holds fewer episodes first "
                                  "collects up to this many exploration episodes with the current policy "
                                  "(stored and normalized, no updates), e.g. on a machine without the "
                                  "stored buffers; 0: off")
    kt: str | None = arg(None, "knowledge transfer mode for --task pro: actor-critic, actor, collect or "
                               "scratch (kt.py); --kt collect --teacher scripted also on --task position")
    teacher: str | None = arg(None, "position-task teacher checkpoint for --kt actor-critic / actor / collect"
                                    " (--quick: pretrained/position.pt), or 'scripted' (kt.ScriptedTeacher)")
    kt_carry_normalizer: bool = arg(True, "KT: carry the teacher's full normalizer state (False = reference: "
                                          "its mean/std for one cycle)")
    kt_early_noise: bool = arg(True, "KT: \"increase action noise early\": noise 0.3 / random 0.4 decaying to"
                                     " the base over 50 epochs")
    kt_teacher_p_high: float = arg(0.9, "KT COLLECT: probability that the teacher drives an exploration "
                                        "episode before epoch 50 (reference 0.9; 1: every one)")
    kt_teacher_deterministic_p: float = arg(0.05, "KT COLLECT: probability that a teacher episode is acted "
                                                  "without exploration noise (reference 0.05; 1: every one)")
    keep_epochs: str = arg("", "also keep checkpoint.pt as checkpoint-e<EPOCH>.pt at these epochs (comma-"
                               "separated, e.g. 61,76,99,120; epochs count from 0, so each is below "
                               "--epochs), for screens later; '': none")
    hours: float | None = arg(None, "stop cleanly (after an epoch, checkpoint and buffers saved) before H "
                                    "hours have passed")
    deadline: str | None = arg(None, "stop cleanly before this local time HH:MM (the next one to come)")
    timeout: float = arg(60.0, "seconds a collective may wait for a silent worker before the run is stopped")
    tensorboard: bool = arg(True, "write TensorBoard event files into the run folder")
    save_worker_states: bool = arg(False, "(testing) every worker also writes worker<rank>.pt at the end, to "
                                          "check that they agree")
    benchmark: bool = arg(False, "measure env steps/s side by side (--agents N: as the workers and as N "
                                 "workers, and 2 agents on 2 workers; --agents 0: 1 and 2 workers); JSON")


PAPER_AGENTS = 8
"""The paper's agent count ("Train, test, and evaluate": 8 agents in parallel): every preset's --agents."""

# name -> (description, overrides). The Figure 2 variants follow the paper's caption, (i)-(vi).
PRESETS = {
    "position": ("paper defaults, Move Cube on Trajectory (= Figure 2 (i))", {}),
    "fig2-i": ("Figure 2 (i): r_xy + r_z, HER on xy only (the paper's method)", {"reward": "paper"}),
    "fig2-ii": ("Figure 2 (ii): r_xy + r_z, HER on x, y and z", {"reward": "xyz_z"}),
    "fig2-iii": ("Figure 2 (iii): standard sparse xyz reward with HER", {"reward": "sparse"}),
    "fig2-iv": ("Figure 2 (iv): distance reward r_dis (Eq. 6) with HER", {"reward": "dis"}),
    "fig2-v": ("Figure 2 (v): distance reward r_dis without HER", {"reward": "dis", "future_p": 0.0}),
    "fig2-vi": ("Figure 2 (vi): sparse reward without HER", {"reward": "sparse", "future_p": 0.0}),
    "dr-scratch": ("domain randomization from the start, 300 epochs", {"domain_randomization": True}),
    "dr-tune": ("DR tuning of a non-DR checkpoint (--init-from CKPT), 100 epochs",
                {"domain_randomization": True, "epochs": 100}),
    "pro-actor-critic": ("Pro task, KT actor-critic from --teacher CKPT, 500 epochs",
                         {"task": "pro", "kt": "actor-critic", "epochs": 500}),
    "pro-actor": ("Pro task, KT actor from --teacher CKPT, 500 epochs",
                  {"task": "pro", "kt": "actor", "epochs": 500}),
    "pro-collect": ("Pro task, KT collect (teacher drives episodes) from --teacher CKPT, 500 epochs",
                    {"task": "pro", "kt": "collect", "epochs": 500}),
    "pro-scratch": ("Pro task from scratch (KT baseline; early-noise schedule), 500 epochs",
                    {"task": "pro", "kt": "scratch", "epochs": 500}),
}
for _, _overrides in PRESETS.values():
    _overrides.setdefault("agents", PAPER_AGENTS)


QUICK = {"epochs": 2, "cycles": 5, "batches": 10, "test_rollouts": 2, "buffer_size": 100_000}
"""--quick: applied after the preset, before explicit flags (same for every preset)."""


CHOICES = {"task": ("position", "pro"), "reward": ("paper", "xyz_z", "sparse", "dis"),
           "reset_mode": ("inplace", "exact"), "physics": ("official", "fast"),
           "robot": ("current", "rrc2021"),
           "sync": ("params", "grads"), "kt": ("actor-critic", "actor", "collect", "scratch"),
           "preset": tuple(PRESETS)}


SHIPPED_TEACHER = Path(__file__).resolve().parent / "pretrained" / "position.pt"
"""The shipped position-task policy: the default --teacher of the KT presets under --quick."""


# ------------------------------------------------------- the loop (paper, "Learning algorithm")
def worker(rank, world, cfg, run_path, stop_event=None, stop_at=None):
    """One worker's training run (paper, "Learning algorithm"); every worker runs this same loop."""
    torch.set_num_threads(1)
    w = setup_worker(rank, world, cfg, run_path, StopFlag(stop_at, stop_event))
    env, agent, buffer, rng, T, her_args, flow = w.env, w.agent, w.buffer, w.rng, w.T, w.her_args, w.flow
    for epoch in range(w.start_epoch, cfg.epochs):
        clock, losses, explore = Clock(), [], []
        noise = w.kt.exploration_noise(epoch, cfg) if cfg.kt else (cfg.noise_eps, cfg.random_eps)
        for cycle in range(cfg.cycles):
            if w.stop.requested():
                return w.finish(stopped_at=(epoch, cycle))
            tmask, dmask = (w.kt.teacher_episodes(epoch, flow.rollouts, rng, w.kt.settings_from(cfg))
                            if w.teacher else (None, None))
            episodes, st = rollout(env, agent, flow.rollouts, T, True, noise, rng, clock, w.teacher,
                                   tmask, dmask)
            explore.append(st)
            with clock("normalizer"):
                buffer.store(episodes)
                update_normalizer(agent, episodes, T, her_args, rng)
            for _ in range(cfg.batches):
                with clock("sample"):
                    batch = buffer.sample(flow.batch_size, rng=rng, **her_args)
                with clock("update"):
                    losses.append({**agent.update(batch), "samples": len(batch["r"])})
            agent.soft_update()
            w.show_cycle(epoch, cycle, clock)
        test = None
        if flow.test_rollouts:  # deterministic episodes, also stored and normalized (paper's 90/10)
            episodes, test = rollout(env, agent, flow.test_rollouts, T, False, noise, rng, clock,
                                     parts=("test", "test"))
            with clock("normalizer"):
                buffer.store(episodes)
                update_normalizer(agent, episodes, T, her_args, rng)
        w.end_epoch(epoch, clock, losses, explore, test, noise)
        if w.stop.deadline_near():
            return w.finish(stopped_at=(epoch + 1, 0))
    return w.finish()


def rollout(env, agent, n, T, explore, noise, rng, clock, teacher=None, teacher_mask=None, det_mask=None,
            parts=("env", "act")):
    """Run `n` episodes of T steps; returns (episodes dict for her.ReplayBuffer, stats dict).

    episodes: obs [n, T+1, obs], ag [n, T+1, G], g [n, T, G] (the goal each action was chosen for),
    actions [n, T, act]. stats per episode: last-step is_success / pos_success / ori_success
    / xy_success (xy error <= xy_threshold, what r_xy of Eq. 3 rewards), mean pos_error / xy_error /
    ori_error / tilt_error (pro: its part no turn about the vertical removes) over the steps,
    score = sum of info['rrc_score'] (else of env rewards), lifted_any /
    lifted_last, airborne_any / airborne_last: info['lifted'], info['airborne'] (cube env) at any step
    / at the last step, reward_pos / reward_ori /
    reward_pose: the episode's sum of info['r_pos'] (r_xy + r_z), of info['r_ori'] (pro), of both.
    With a KT `teacher`, episodes where teacher_mask[i] are driven by it (greedily if det_mask[i]).
    Seconds spent stepping the env and choosing actions go to clock(parts[0]) and clock(parts[1]).
    """
    space = env.observation_space
    od, gd = space["observation"].shape[0], space["desired_goal"].shape[0]
    ep = {"obs": np.zeros((n, T + 1, od), np.float32), "ag": np.zeros((n, T + 1, gd), np.float32),
          "g": np.zeros((n, T, gd), np.float32),
          "actions": np.zeros((n, T, env.action_space.shape[0]), np.float32)}
    stats = {k: np.full(n, np.nan) for k in (*SUCCESS_KEYS, *ERROR_KEYS, *LIFT_KEYS, *REWARD_KEYS, "score")}
    for i in range(n):
        with clock(parts[0]):
            o, _ = env.reset()
        policy = teacher if teacher is not None and teacher_mask[i] else agent
        greedy = not explore or (policy is teacher and det_mask[i])
        score, errors, terms = 0.0, {k: [] for k in ERROR_KEYS}, np.zeros(2)
        flags = {k: [] for k in LIFT_FLAGS}
        for t in range(T):
            ep["obs"][i, t], ep["ag"][i, t], ep["g"][i, t] = (o["observation"], o["achieved_goal"],
                                                              o["desired_goal"])
            with clock(parts[1]):
                a = policy.act(o["observation"], o["desired_goal"], explore=not greedy,
                               noise_eps=noise[0], random_eps=noise[1], rng=rng)
            with clock(parts[0]):
                o, r, terminated, truncated, info = env.step(a)
            ep["actions"][i, t] = a
            score += float(info.get("rrc_score", r))
            for k in ERROR_KEYS:
                errors[k].append(info.get(k, np.nan))
            for k in LIFT_FLAGS:
                flags[k].append(info.get(k, np.nan))
            terms += (info.get("r_pos", np.nan), info.get("r_ori", np.nan))
            if terminated or (truncated and t < T - 1):
                raise RuntimeError(f"the env ended its episode at step {t + 1} of {T}; train.py "
                                   "needs fixed-length goal envs (no termination).")
        ep["obs"][i, T], ep["ag"][i, T] = o["observation"], o["achieved_goal"]
        for k in SUCCESS_KEYS:
            stats[k][i] = float(info.get(k, np.nan))
        for k in ERROR_KEYS:
            stats[k][i] = np.mean(errors[k])
        stats["score"][i] = score
        for k in LIFT_FLAGS:
            stats[f"{k}_any"][i], stats[f"{k}_last"][i] = max(flags[k]), flags[k][-1]
        stats["reward_pos"][i], stats["reward_ori"][i], stats["reward_pose"][i] = *terms, terms.sum()
    if teacher is not None:
        stats["teacher"] = np.asarray(teacher_mask, dtype=float)
    return ep, stats

SUCCESS_KEYS = ("is_success", "pos_success", "ori_success", "xy_success")  # info flags at the last step

ERROR_KEYS = ("pos_error", "xy_error", "ori_error", "tilt_error")  # info errors, averaged over the steps

LIFT_FLAGS = ("lifted", "airborne")  # info flags of the cube off the floor (env.CubeTrajectoryEnv.step)

LIFT_KEYS = tuple(f"{k}_{when}" for k in LIFT_FLAGS for when in ("any", "last"))  # at any / the last step

REWARD_KEYS = ("reward_pos", "reward_ori", "reward_pose")  # per-episode sums of the paper's reward terms


def update_normalizer(agent, episodes, T, her_args, rng):
    """Normalizer update from T HER-sampled transitions of the new episodes (reference her_modules/her.py).

    o_norm sees the sampled obs, g_norm the (relabelled) goals; recompute_stats merges the local
    sums across workers, so all workers hold the same mean and std afterwards.
    """
    agent.update_normalizer(her.sample_her_transitions(episodes, T, rng=rng, **her_args))


# --------------------------------------------------------------------------- one worker's state
class Worker:
    """A worker's state between epochs: env, agent, buffer, RNG, counters, and (rank 0) the logs."""

    def __init__(self, rank, world, cfg, run_path, stop):
        self.rank, self.world, self.cfg, self.run_path = rank, world, cfg, run_path
        self.rng = seed_everything(cfg.seed + rank)
        self.env = make_env(cfg)
        self.T = episode_length(self.env)
        self.agent, self.dims = make_agent(cfg, self.env)
        self.flow = data_flow(cfg, world)
        mask, window = her.env_her_params(self.env, self.T)
        self.her_args = {"future_p": cfg.future_p, "relabel_mask": mask, "goal_window": window,
                         "reward_fn": self.env.unwrapped.compute_reward}
        self.buffer = her.ReplayBuffer(self.T, *self.dims[:3], size=self.flow.buffer_size, rng=self.rng)
        self.buffer_dir = run_path / "buffers" / f"worker{rank}"
        self.buffer_meta = her.buffer_meta(self.buffer, task=cfg.env_id or cfg.task)
        self.stop = stop
        self.ckpt_path = run_path / "checkpoint.pt"
        self.start_epoch, self.env_steps, self.best = 0, 0, -math.inf
        self.teacher = self.kt = None
        self.steps_per_epoch = (cfg.cycles * self.flow.rollouts + self.flow.test_rollouts) * self.T * world
        self.parent_pid = int(os.environ.get("TRAIN_PARENT_PID", "0"))  # set by launch(), not torchrun
        self.log = None

    def say(self, text):
        """Print one line from rank 0 (above the progress bar)."""
        if self.rank == 0:
            (self.log.pbar.write if self.log else print)(text)

    def show_cycle(self, epoch, cycle, clock):
        """Parent-alive check, and the progress bar (rank 0)."""
        if self.parent_pid and os.getppid() != self.parent_pid:
            raise RuntimeError("the launching train.py process is gone; stopping this worker.")
        if self.log:
            done = (cycle + 1) * self.flow.rollouts * self.T * self.world
            self.log.pbar.set_postfix_str(f"epoch {epoch} env steps {self.env_steps + done:,} "
                                          f"({done / (time.perf_counter() - clock.start):.0f}/s)")
            self.log.pbar.update(1)  # after the text: a log line shows this cycle's, not the last one's

    def end_epoch(self, epoch, clock, losses, explore, test, noise):
        """Average the epoch's metrics over workers, save buffer and checkpoint, write progress."""
        local = epoch_metrics(losses, explore, test, noise, epoch)
        local.update(flow_counts(losses, explore, test, self.buffer.capacity * self.T))
        with clock("buffer"):
            try:
                mb = her.save_buffer(self.buffer, self.buffer_dir, epoch, self.buffer_meta)
            except OSError as e:  # disk full, permissions: train on, save these episodes next epoch
                mb = float("nan")
                (self.log.pbar.write if self.log else print)(
                    f"worker {self.rank}: could not save the replay buffer to {self.buffer_dir} "
                    f"({e.strerror or e}); training goes on and the next epoch tries to save again.")
        local.update({f"time_{k}": v for k, v in clock.seconds.items()})
        local["time_learn"] = sum(clock.seconds[k] for k in ("normalizer", "sample", "update"))
        local.update({"time_epoch": time.perf_counter() - clock.start, "buffer_mb": mb})
        metrics = all_mean(local)
        for k in FLOW_COUNTS:  # per worker -> in all (every worker reports them)
            metrics[k] *= self.world
        self.env_steps += self.steps_per_epoch
        self.stop.last_epoch_s = metrics["time_epoch"]
        states = [None] * self.world
        walk = getattr(self.env.unwrapped, "start_yaw_z", None)  # the start-yaw walk goes on after --resume
        dist.all_gather_object(states, {**rng_state(self.rng), "start_yaw_z": walk})
        if self.rank == 0:
            self.log.epoch(self, epoch, metrics, states)

    def finish(self, stopped_at=None):
        """End of the run: close the logs; after a stop of its own (not the parent's), say how to go on."""
        if self.log:
            self.log.close()
        why = self.stop.reason or "another worker's stop signal"
        if self.parent_pid and why in ("parent", self.stop.signal):
            why = None  # the launching train.py reports a signal it got (spawned workers see it too)
        if stopped_at is not None and why:
            self.say(stop_message(why, self.run_path, stopped_at[0] - 1, stopped_at))
        if self.cfg.save_worker_states:
            ddpg.save_checkpoint(str(self.run_path / f"worker{self.rank}.pt"), make_checkpoint(
                self.agent, self.cfg, self.cfg.epochs - 1, self.env_steps, [], {}))
        dist.barrier()
        self.env.close()
        return stopped_at


def setup_worker(rank, world, cfg, run_path, stop):
    """Build the worker; resume (checkpoint, RNG, buffer) or start (init / KT); sync from rank 0."""
    w = Worker(rank, world, cfg, run_path, stop)
    if cfg.kt:
        import kt  # knowledge transfer: only needed for --kt runs

        w.kt = kt
        if not cfg.resume or cfg.kt == "collect":  # a resumed student's weights come from its checkpoint
            w.teacher = kt.build_student(cfg.kt, cfg.teacher, w.agent, kt.settings_from(cfg), robot=cfg.robot)
    if cfg.resume:
        ckpt = ddpg.load_checkpoint(str(w.ckpt_path))
        w.agent.load_state_dict(ckpt)
        w.start_epoch, w.env_steps = ckpt["epoch"] + 1, ckpt["env_steps"]
        w.best = ckpt.get("metrics", {}).get("best", -math.inf)
        states = ckpt.get("rng", {}).get("workers") or []
        if len(states) == world:
            set_rng_state(w.rng, states[rank])
            if states[rank].get("start_yaw_z") is not None:
                w.env.unwrapped.start_yaw_z = states[rank]["start_yaw_z"]
        _, message = her.load_buffer(w.buffer, w.buffer_dir, ckpt["epoch"], w.buffer_meta)
        print(f"worker {rank}: {message}", flush=True)
    elif cfg.init_from:
        w.agent.load_state_dict(ddpg.load_checkpoint(cfg.init_from))
    ddpg.broadcast_from_rank0(w.agent)  # fresh inits differ across workers (seed + rank)
    # the first reset seeds the env (seed + rank); a resumed run draws a fresh env seed from its RNG
    w.env.reset(seed=cfg.seed + rank if w.start_epoch == 0 else int(w.rng.integers(2**31)))
    if cfg.resume and cfg.refill_episodes:
        refill(w, cfg)
    if rank == 0:
        w.log = RunLog(cfg, run_path, w.start_epoch)
    return w


def refill(w, cfg):
    """--refill-episodes: before the first update of a resumed run, every worker collects exploration
    episodes with the current policy (stored, normalized, no updates) until the emptiest buffer holds
    refill_episodes (or is full), so that the first updates do not fit a near-empty buffer."""
    want = min(cfg.refill_episodes, w.buffer.capacity)
    short = torch.tensor([float(max(0, want - w.buffer.n_episodes))])
    dist.all_reduce(short, op=dist.ReduceOp.MAX)  # every worker runs the same number of rounds
    rounds = math.ceil(short.item() / w.flow.rollouts)
    if not rounds:
        return
    w.say(f"refilling the replay buffers: {rounds * w.flow.rollouts} exploration episodes per worker with "
          "the current policy before the first update")
    clock, noise = Clock(), (cfg.noise_eps, cfg.random_eps)
    for _ in range(rounds):
        if w.stop.requested():  # agreed by all workers (one all-reduce), so all leave in the same round
            return
        episodes, _ = rollout(w.env, w.agent, w.flow.rollouts, w.T, True, noise, w.rng, clock)
        w.buffer.store(episodes)
        update_normalizer(w.agent, episodes, w.T, w.her_args, w.rng)
        w.env_steps += w.flow.rollouts * w.T * w.world  # per round, so a refill cut short counts its steps
    w.say(f"refilled: the buffers hold {w.buffer.n_episodes} episodes (worker {w.rank}) after "
          f"{time.perf_counter() - clock.start:.0f} s")


class Flow(typing.NamedTuple):
    """One worker's share of the run's data flow (data_flow)."""

    rollouts: int  # exploration episodes per cycle
    batch_size: int  # samples per update (the update averages the workers' gradients)
    test_rollouts: int  # test episodes per epoch
    buffer_size: int  # replay capacity (transitions)


def data_flow(cfg, world):
    """This worker's share of the data flow of cfg.agents agents on `world` workers.

    The paper's N agents (section "Train, test, and evaluate") each collect `rollouts` episodes per
    cycle into their own buffer of `buffer_size` and take `batch_size` samples per update; the
    authors' update is one Adam step on the gradient of all N x batch_size samples. With --agents N
    each of the `world` workers does N / world agents' share: rollouts, batch_size, test_rollouts
    and buffer_size times N / world, and --sync grads averages the workers' gradients, so the Adam
    step sees the mean over all N x batch_size samples. --agents 0: one agent per worker (as given).
    """
    if not cfg.agents:
        return Flow(cfg.rollouts, cfg.batch_size, cfg.test_rollouts, cfg.buffer_size)
    if cfg.agents % world:
        raise UsageError(f"--agents {cfg.agents} must split evenly over the workers, and {world} workers "
                         f"do not divide it; use a worker count that divides {cfg.agents}.")
    k = cfg.agents // world
    return Flow(k * cfg.rollouts, k * cfg.batch_size, k * cfg.test_rollouts, k * cfg.buffer_size)


def flow_counts(losses, explore, test, capacity):
    """This worker's data flow of one epoch as counted (progress.csv, summed over workers)."""
    return {"episodes_per_cycle": float(np.mean([len(st["is_success"]) for st in explore])),
            "samples_per_update": float(np.mean([out["samples"] for out in losses])),
            "test_episodes": float(len(test["is_success"])) if test is not None else 0.0,
            "buffer_capacity": float(capacity)}


FLOW_COUNTS = ("episodes_per_cycle", "samples_per_update", "test_episodes", "buffer_capacity")
"""progress.csv columns of the data flow, in all workers: exploration episodes stored per cycle,
samples per update (one Adam step), test episodes per epoch, replay capacity in transitions."""


def make_env(cfg):
    """The training env: the cube task (env.make) or any registered gymnasium goal env."""
    if cfg.env_id:
        if cfg.env_module:
            importlib.import_module(cfg.env_module)
        return gym.make(cfg.env_id)
    import env as cube_env  # imported here so that --env-id runs need no PyBullet

    e = cube_env.make(cfg.task, reward=cfg.reward, domain_randomization=cfg.domain_randomization,
                      xy_threshold=cfg.xy_threshold, ori_threshold=cfg.ori_threshold,
                      reset_mode=cfg.reset_mode, physics=cfg.physics, robot=cfg.robot,
                      start_yaw_walk=cfg.start_yaw_walk)
    e.render_mode = None  # training never renders: no visual shapes to load at each rebuild
    return e


def episode_length(env):
    """Agent steps per episode: the cube env's settings, else the TimeLimit's max_episode_steps."""
    settings = getattr(env.unwrapped, "settings", None)
    if settings is not None and getattr(settings, "episode_steps", None):
        return int(settings.episode_steps)
    if env.spec is not None and env.spec.max_episode_steps:
        return int(env.spec.max_episode_steps)
    raise UsageError("the env has no episode length; register it with max_episode_steps=T.")


def make_agent(cfg, env):
    """A ddpg.DDPG sized from the env's spaces, with DDPGConfig fields taken from cfg by name."""
    space = env.observation_space
    od, gd = space["observation"].shape[0], space["desired_goal"].shape[0]
    ad = env.action_space.shape[0]
    high = env.action_space.high
    max_action = float(high[0])
    if not np.allclose(high, max_action) or not np.allclose(env.action_space.low, -max_action):
        raise RuntimeError("train.py needs a symmetric box action space with one bound for all dims.")
    dcfg = ddpg.DDPGConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ddpg.DDPGConfig)
                              if hasattr(cfg, f.name)})
    bounds = getattr(env.unwrapped, "reward_bounds", None)
    return ddpg.DDPG(od, gd, ad, max_action, dcfg, bounds), (od, gd, ad, max_action)


def seed_everything(seed):
    """The one place where seeding happens: python, numpy (global + Generator) and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def rng_state(rng):
    """RNG states as plain python / tensor values (loadable with weights_only=True)."""
    return {"python": _listify(random.getstate()), "numpy_generator": rng.bit_generator.state,
            "torch": torch.get_rng_state()}


def _listify(x):
    return [_listify(v) for v in x] if isinstance(x, (tuple, list)) else x


def set_rng_state(rng, state):
    """Inverse of rng_state."""
    v, internal, gauss = state["python"]
    random.setstate((v, tuple(internal), gauss))
    rng.bit_generator.state = state["numpy_generator"]
    torch.set_rng_state(state["torch"])


def all_mean(values):
    """Average a dict of floats over all workers (NaN-aware: workers without a value are skipped)."""
    keys = sorted(values)
    v = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    ok = torch.isfinite(v)
    t = torch.cat([torch.where(ok, v, torch.zeros_like(v)), ok.double()])
    dist.all_reduce(t)
    s, c = t[: len(keys)], t[len(keys):]
    return {k: float(s[i] / c[i]) if c[i] > 0 else float("nan") for i, k in enumerate(keys)}


def epoch_metrics(losses, explore, test, noise, epoch):
    """This worker's numbers of one epoch (averaged over workers afterwards by all_mean)."""
    local = {"explore_success": float(np.mean([st["is_success"] for st in explore])),
             "noise_eps": noise[0], "random_eps": noise[1]}
    if "teacher" in explore[0]:  # KT COLLECT: the share of exploration episodes the teacher drove
        local["teacher_share"] = float(np.mean([st["teacher"] for st in explore]))
    for k in ("critic_loss", "actor_loss", "q_mean"):  # a diverging critic shows first
        v = float(np.mean([out[k] for out in losses]))
        if not math.isfinite(v):
            raise FloatingPointError(f"{k} became {v} in epoch {epoch}; the run stopped before saving, "
                                     "so checkpoint.pt still holds the last good epoch.")
        local[k] = v
    if test is not None:
        local.update({k: float(np.mean(v)) for k, v in test.items()})
        local["success_rate"], local["test_score"] = local.pop("is_success"), local.pop("score")
    return local


# ------------------------------------------------------- stopping, timing, logs and checkpoints
class CheckpointError(RuntimeError):
    """A checkpoint could not be written: the run stops with one sentence (no traceback)."""


class StopFlag:
    """A stop requested by a signal (SIGTERM / SIGINT, here or to the parent) or by --deadline.

    requested() is checked at every cycle and agreed on by all workers (one all-reduce), so they
    all stop at the same cycle; deadline_near() stops after an epoch when the next one would not
    finish before the deadline. `reason` says why (None: another worker's reason).
    """

    def __init__(self, deadline, event=None):
        self.deadline, self.event, self.signal, self.reason = deadline, event, None, None
        self.last_epoch_s = 0.0
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame):
        self.signal = signal.Signals(signum).name

    def _agree(self, reason):
        self.reason = reason
        flag = torch.tensor([float(reason is not None)])
        if dist.is_initialized():
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def _local_reason(self, margin_s):
        if self.signal:
            return self.signal
        if self.event is not None and self.event.is_set():
            return "parent"
        if self.deadline is not None and time.time() + margin_s >= self.deadline:
            return "the deadline"
        return None

    def requested(self):
        return self._agree(self._local_reason(0.0))

    def deadline_near(self):
        return self._agree(self._local_reason(1.1 * self.last_epoch_s))


def deadline_from(cfg, started):
    """--hours H or --deadline HH:MM (the next such local time) as a time.time() value, or None."""
    if cfg.hours is not None:
        return started + 3600.0 * cfg.hours
    if cfg.deadline is not None:
        hh, mm = (int(x) for x in cfg.deadline.split(":"))
        now = datetime.datetime.fromtimestamp(started)
        at = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
        if at <= now:
            at += datetime.timedelta(days=1)
        return at.timestamp()
    return None


def stop_message(why, run_path, last_epoch, where=None):
    """The one line printed after a clean stop."""
    at = f" at epoch {where[0]} cycle {where[1]}" if where else ""
    return (f"stopped by {why}{at}: {run_path / 'checkpoint.pt'} and the replay buffers hold epoch "
            f"{last_epoch}; continue with: python train.py --resume {run_path}")


class Clock:
    """Seconds per part of an epoch: `with clock("update"): ...` adds to clock.seconds["update"]."""

    def __init__(self):
        self.start = time.perf_counter()
        self.seconds = dict.fromkeys(TIME_PARTS, 0.0)

    @contextlib.contextmanager
    def __call__(self, part):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[part] += time.perf_counter() - t0


TIME_PARTS = ("env", "act", "test", "normalizer", "sample", "update", "buffer")
"""progress.csv time_<part> columns: exploration env steps and actions, test episodes, buffer store +
normalizer, HER sampling, DDPG updates (with the worker sync), replay-buffer save."""


class RunLog:
    """Rank 0's files: progress.csv, checkpoint.pt / best.pt, TensorBoard events, the progress bar."""

    def __init__(self, cfg, run_path, start_epoch):
        from torch.utils.tensorboard import SummaryWriter

        self.cfg, self.run_path = cfg, run_path
        self.writer = SummaryWriter(str(run_path), purge_step=start_epoch) if cfg.tensorboard else None
        self.pbar = progress_bar((cfg.epochs - start_epoch) * cfg.cycles, run_path.name, "cycle")
        self.t_start, self.wall_before = time.time(), truncate_progress(run_path / "progress.csv",
                                                                       start_epoch)

    def epoch(self, w, epoch, metrics, states):
        key = "success_rate" if self.cfg.test_rollouts else "explore_success"
        score = metrics.get(key, float("nan"))
        improved = math.isfinite(score) and score >= w.best
        w.best = max(w.best, score) if math.isfinite(score) else w.best
        row = {"epoch": epoch, "env_steps": w.env_steps,
               "wall_time": round(self.wall_before + time.time() - self.t_start, 2),
               **progress_fields(metrics, self.cfg)}
        ckpt = make_checkpoint(w.agent, self.cfg, epoch, w.env_steps, states, {**row, "best": w.best})
        paths = [w.ckpt_path]
        if improved:
            paths.append(self.run_path / "best.pt")
        if epoch in kept_epochs(self.cfg):  # a copy for a later screen (--keep-epochs)
            paths.append(self.run_path / f"checkpoint-e{epoch}.pt")
        for path in paths:
            try:
                ddpg.save_checkpoint(str(path), ckpt)
            except OSError as e:
                raise CheckpointError(f"could not write {path} ({e.strerror or e}), so the run stopped; "
                                      "the previous checkpoint is intact") from None
        write_progress(self.run_path / "progress.csv", row)
        if self.writer is not None:
            for k, v in row.items():
                if k != "epoch" and isinstance(v, (int, float)):
                    self.writer.add_scalar(k, v, epoch)
            self.writer.flush()
        self.pbar.write(f"epoch {epoch}: success {row.get('success_rate', float('nan')):.3f} "
                        f"test_score {row.get('test_score', float('nan')):.1f} "
                        f"critic_loss {row['critic_loss']:.4f} env_steps {w.env_steps:,}")

    def close(self):
        self.pbar.close()
        if self.writer is not None:
            self.writer.close()


LOG_EVERY_S = 30.0
"""Seconds between progress lines when the output is not a terminal (nohup ... > log, CI)."""


def progress_bar(total, desc, unit, file=None, disable=False):
    """tqdm on a terminal; in a log file (not a terminal) a LineProgress, which writes whole lines."""
    from tqdm import tqdm

    file = file or sys.stderr
    if disable or getattr(file, "isatty", lambda: False)():
        return tqdm(total=total, desc=desc, unit=unit, mininterval=1.0, dynamic_ncols=True, file=file,
                    disable=disable)
    return LineProgress(total, desc, unit, file)


class LineProgress:
    """The progress bar calls used here, as one line at most every LOG_EVERY_S seconds (no '\\r')."""

    def __init__(self, total, desc, unit, file):
        self.total, self.desc, self.unit, self.file, self.n, self.postfix = total, desc, unit, file, 0, ""
        self.start = self.last = time.time()

    def update(self, k=1):
        self.n += k
        if time.time() - self.last >= LOG_EVERY_S:
            self._line()

    def set_postfix_str(self, text):
        self.postfix = text

    def write(self, text):
        print(text, flush=True)

    def close(self):
        self._line()

    def _line(self):
        self.last = time.time()
        extra = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.n:,}/{self.total:,} {self.unit}s after {self.last - self.start:.0f} s"
              f"{extra}", file=self.file, flush=True)


def make_checkpoint(agent, cfg, epoch, env_steps, rng_states, metrics):
    """The ddpg-her-v1 checkpoint dict (ddpg.build_checkpoint) of the current agent."""
    return ddpg.build_checkpoint(agent, task=None if cfg.env_id else cfg.task, env_id=cfg.env_id,
                                 epoch=epoch, env_steps=env_steps, config=dataclasses.asdict(cfg),
                                 rng={"workers": rng_states}, metrics=metrics)


def truncate_progress(path, start_epoch):
    """Drop progress rows of epochs >= start_epoch (redone after a resume); returns their start time."""
    if start_epoch == 0 or not path.exists():
        return 0.0
    with open(path) as f:
        rows = [r for r in csv.DictReader(f) if int(r["epoch"]) < start_epoch]
    path.unlink()
    for r in rows:
        write_progress(path, r)
    return float(rows[-1]["wall_time"]) if rows else 0.0


PROGRESS = ("success_rate", "test_score", "explore_success", "actor_loss", "critic_loss", "q_mean",
            "time_epoch", "time_env", "time_act", "time_learn",
            # test episodes: progress before success_rate moves
            "xy_success", "xy_error", "pos_error", *LIFT_KEYS, "reward_pos",
            *(f"time_{k}" for k in TIME_PARTS[2:]), "buffer_mb", *FLOW_COUNTS)

PROGRESS_PRO = ("pos_success", "ori_success", "success", "ori_error", "tilt_error", "reward_ori",
                "reward_pose")


def progress_fields(metrics, cfg):
    """The progress.csv columns after epoch/env_steps/wall_time (Pro runs add pose columns)."""
    row = {k: metrics[k] for k in PROGRESS if k in metrics and math.isfinite(metrics[k])}
    if not cfg.env_id:
        row["physics"] = cfg.physics  # a run may switch physics between resumes
    if cfg.task == "pro" and not cfg.env_id and "success_rate" in metrics:
        row.update({k: metrics[k] for k in PROGRESS_PRO if k in metrics})
        row["success"] = metrics["success_rate"]  # both position and orientation reached
    if cfg.kt:  # the exploration schedule of kt.py, and COLLECT's share of teacher episodes
        row.update({k: metrics[k] for k in ("noise_eps", "random_eps", "teacher_share") if k in metrics})
    return {k: round(v, 6) if isinstance(v, float) else v for k, v in row.items()}


def write_progress(path, row):
    """Append one row to progress.csv (header on first write).

    A row with columns the file lacks (a run resumed by a newer train.py) rewrites the file once
    with the union of columns; older rows get empty cells there."""
    fields = list(row)
    if path.exists():
        with open(path, newline="") as f:
            old = next(csv.reader(f), [])
        added = [k for k in fields if k not in old]
        fields = old + added
        if added:
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields, restval="")
                w.writeheader()
                w.writerows(rows)
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, restval="")
        if new:
            w.writeheader()
        w.writerow(row)


def last_epoch(run_path):
    """The last epoch in the run's progress.csv (-1 if none)."""
    try:
        with open(run_path / "progress.csv") as f:
            return max((int(r["epoch"]) for r in csv.DictReader(f)), default=-1)
    except OSError:
        return -1


# --------------------------------------------------------------------------------- command line
class _Parser(argparse.ArgumentParser):
    def error(self, message):
        """CLI misuse: one line on stderr, exit code 2, no usage dump."""
        sys.stderr.write(f"train.py: error: {message} (see python train.py --help)\n")
        sys.exit(2)


def build_parser():
    """argparse parser with one flag per Config field (--field-name); defaults are not filled in."""
    epilog = "presets (--preset NAME, add --quick for a few-minute version):\n" + "\n".join(
        f"  {k:17s} {d}" for k, (d, _) in PRESETS.items())
    p = _Parser(description=__doc__.split("\n\n")[0], epilog=epilog,
                formatter_class=argparse.RawDescriptionHelpFormatter,
                argument_default=argparse.SUPPRESS)
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        help_ = f"{f.metadata['help']} (default: {default})"
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_)
        else:
            typ = next(t for t in (*typing.get_args(f.type), f.type) if t is not type(None))
            choices = CHOICES.get(f.name)
            if choices:
                help_ = f"{help_}; one of: {', '.join(choices)}"
            p.add_argument(flag, type=typ, choices=choices, help=help_,
                           metavar=f.name.upper() if choices else None)
    return p


def parse_config(argv=None):
    """Config from the command line: defaults < preset < --quick < explicit flags (< --resume's file).

    Raises UsageError for inconsistent settings; argparse itself exits 2 on malformed flags.
    """
    given = vars(build_parser().parse_args(argv))
    if "resume" in given:
        path = Path(given["resume"])
        try:
            saved = json.loads((path / "config.json").read_text())
        except (OSError, ValueError):
            raise UsageError(f"cannot read {path / 'config.json'}; --resume needs a run folder "
                             "written by train.py (e.g. runs/position-s123).") from None
        known = {f.name for f in dataclasses.fields(Config)}
        cfg = Config(**{k: v for k, v in saved.items() if k in known})
        for k in ("init_from", "benchmark", "hours", "deadline"):  # not carried over by a resume
            setattr(cfg, k, Config.__dataclass_fields__[k].default)
    else:
        cfg = Config()
        preset = given.get("preset", cfg.preset)
        for k, v in PRESETS[preset][1].items():
            setattr(cfg, k, v)
        if given.get("quick", False):
            for k, v in QUICK.items():
                setattr(cfg, k, v)
    for k, v in given.items():
        setattr(cfg, k, v)
    if cfg.agents > 0 and "resume" not in given:  # the authors' update; workers that split the agents evenly
        cfg.sync = given.get("sync", "grads")
        cfg.workers = given.get("workers", max(d for d in range(1, cfg.agents + 1)
                                               if cfg.agents % d == 0 and d <= (os.cpu_count() or 1)))
    if cfg.kt and cfg.kt != "scratch" and not cfg.teacher and cfg.quick and SHIPPED_TEACHER.is_file():
        cfg.teacher = str(SHIPPED_TEACHER)  # the KT quick presets default to the shipped policy
    check_config(cfg)
    late = sorted(e for e in kept_epochs(cfg) if e >= cfg.epochs)
    if late and "resume" not in given:  # a resumed run keeps what it was started with
        raise UsageError(f"--keep-epochs {','.join(map(str, late))} is past the last epoch, {cfg.epochs - 1} "
                         f"(epochs count from 0, so --epochs {cfg.epochs} ends there); keep epochs below "
                         "--epochs, or raise --epochs.")
    return cfg


def kept_epochs(cfg):
    """The epochs of --keep-epochs as a set of ints (UsageError if it is not a comma-separated list)."""
    try:
        epochs = {int(e) for e in cfg.keep_epochs.split(",") if e.strip()}
    except ValueError:
        raise UsageError(f"--keep-epochs takes comma-separated epoch numbers (e.g. 61,76,99,120), got "
                         f"{cfg.keep_epochs!r}.") from None
    return epochs


def check_config(cfg):
    """Refuse settings that cannot work, with one sentence naming the fix (UsageError)."""
    kept_epochs(cfg)
    if cfg.refill_episodes < 0:
        raise UsageError(f"--refill-episodes must be >= 0, got {cfg.refill_episodes}.")
    for k in ("workers", "epochs", "cycles", "rollouts", "batches", "batch_size", "buffer_size"):
        if getattr(cfg, k) < 1:
            raise UsageError(f"--{k.replace('_', '-')} must be >= 1, got {getattr(cfg, k)}.")
    if cfg.agents < 0:
        raise UsageError(f"--agents must be >= 0 (0: one agent per worker), got {cfg.agents}.")
    if cfg.agents and cfg.sync != "grads":
        raise UsageError(f"--agents {cfg.agents} takes the authors' update (one Adam step on the workers' "
                         "averaged gradients), so it needs --sync grads; drop --sync or use --agents 0.")
    if "RANK" not in os.environ:  # under torchrun the world size is checked when it is known
        data_flow(cfg, cfg.workers)
    if cfg.test_rollouts < 0:
        raise UsageError(f"--test-rollouts must be >= 0, got {cfg.test_rollouts}.")
    if not 0.0 <= cfg.future_p <= 1.0:
        raise UsageError(f"--future-p must be in [0, 1], got {cfg.future_p}.")
    if cfg.timeout <= 0:
        raise UsageError(f"--timeout must be positive, got {cfg.timeout}.")
    if cfg.hours is not None and cfg.hours <= 0:
        raise UsageError(f"--hours must be positive, got {cfg.hours}.")
    if cfg.deadline is not None:
        hh, _, mm = cfg.deadline.partition(":")
        if not (hh.isdigit() and mm.isdigit() and int(hh) < 24 and int(mm) < 60):
            raise UsageError(f"--deadline takes a local time HH:MM (e.g. 03:25), got {cfg.deadline!r}.")
    if cfg.env_module and not cfg.env_id:
        raise UsageError("--env-module only makes sense with --env-id ID.")
    if cfg.env_id:
        if cfg.kt:
            raise UsageError("--kt works only on the cube tasks; drop --env-id or --kt.")
        try:
            if cfg.env_module:
                importlib.import_module(cfg.env_module)
            gym.spec(cfg.env_id)
        except Exception as e:  # noqa: BLE001 - any import/registry failure is a user error here
            raise UsageError(f"cannot find env {cfg.env_id!r} ({type(e).__name__}: {e}); register it "
                             "or pass --env-module with the package that does.") from None
    for flag in ("kt_teacher_p_high", "kt_teacher_deterministic_p"):
        if not 0.0 <= getattr(cfg, flag) <= 1.0:
            name = "--" + flag.replace("_", "-")
            raise UsageError(f"{name} is a probability in [0, 1], got {getattr(cfg, flag)}.")
    if cfg.kt:
        import kt  # refuses a teacher of the wrong task or observation / action layout

        scripted = cfg.teacher == kt.SCRIPTED  # kt.ScriptedTeacher: COLLECT on the position task
        if cfg.task != "pro" and not (scripted and cfg.kt == "collect"):
            raise UsageError(f"--kt {cfg.kt} transfers to the Pro task; add --task pro.")
        if scripted and (cfg.kt != "collect" or cfg.task != "position"):
            raise UsageError(kt.SCRIPTED_COLLECT_ONLY)
        if cfg.kt != "scratch" and not cfg.teacher and not cfg.resume:
            raise UsageError(f"--kt {cfg.kt} needs --teacher CKPT (a position-task checkpoint).")
        if cfg.init_from:
            raise UsageError("--init-from and --kt both set the starting weights; use only one.")
        if cfg.teacher and not scripted:
            kt.load_teacher(cfg.teacher, what="--teacher")
    if cfg.preset == "dr-tune" and not cfg.init_from and not cfg.resume:
        raise UsageError("preset dr-tune tunes a trained agent; add --init-from CKPT (a non-DR run's "
                         "checkpoint).")
    if cfg.init_from and not cfg.resume:
        ddpg.load_checkpoint(cfg.init_from, what="--init-from",
                             **({"env_id": cfg.env_id} if cfg.env_id else {"task": cfg.task}))
    if cfg.resume:
        ddpg.load_checkpoint(Path(cfg.resume) / "checkpoint.pt", what="--resume")


def prepare_run(cfg):
    """Create <run_dir>/<name>/ and write config.json (or reuse the folder on --resume)."""
    if cfg.resume:
        path = Path(cfg.resume)
    else:
        base = cfg.name or f"{cfg.preset}{'-quick' if cfg.quick else ''}-s{cfg.seed}"
        path = Path(cfg.run_dir) / base
        if cfg.name and path.exists():
            raise UsageError(f"{path} already exists; pick another --name or continue it with "
                             f"--resume {path}.")
        i = 1
        while path.exists():
            path = Path(cfg.run_dir) / f"{base}_{i}"
            i += 1
        path.mkdir(parents=True)
        cfg.name = path.name
    (path / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    return path


# ----------------------------------------------------------------------------- worker processes
def launch(cfg):
    """Run training with cfg.workers local processes; returns the run folder.

    The parent watches the workers: when one raises or dies, all are stopped (within about a
    second) and RuntimeError names the worker and the cause. Checkpoints are atomic, so the last
    one stays loadable. SIGTERM / SIGINT ask the workers to stop at their next cycle (the last
    finished epoch's checkpoint and buffers stay); they are killed if not done in STOP_GRACE_S.
    """
    run_path = prepare_run(cfg)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    ctx = mp.get_context("spawn")
    errors, stop_event = ctx.Queue(), ctx.Event()
    done = [ctx.Event() for _ in range(cfg.workers)]  # set by a worker once its run is saved
    init = f"tcp://127.0.0.1:{_free_port()}"
    stop_at = deadline_from(cfg, time.time())
    procs = [ctx.Process(target=_worker_entry, name=f"worker{r}",
                         args=(r, cfg.workers, dataclasses.asdict(cfg), str(run_path), init, errors,
                               os.getpid(), stop_event, stop_at, done[r]))
             for r in range(cfg.workers)]
    for p in procs:
        p.start()
    failure = None
    main_thread = threading.current_thread() is threading.main_thread()
    # SIGINT too: a shell without job control starts `train.py ... &` with SIGINT ignored, and
    # Python then installs no KeyboardInterrupt handler, so `kill -INT` would be lost.
    stop_signals = (signal.SIGTERM, signal.SIGINT) if main_thread else ()
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in stop_signals}
    try:
        failure = _watch(procs, errors, done)
    except KeyboardInterrupt as e:
        stop_event.set()
        try:
            failure = _watch(procs, errors, done, time.time() + STOP_GRACE_S)
        except KeyboardInterrupt:
            failure = "interrupted twice"
        if not failure:
            print(stop_message(str(e) or "SIGINT", run_path, last_epoch(run_path)), flush=True)
    finally:
        _stop(procs)
        for sig, handler in previous.items():
            if handler is not None:  # None: set outside Python, nothing to restore
                signal.signal(sig, handler)
    if failure:
        raise RuntimeError(f"{failure}; all workers were stopped. The last checkpoint "
                           f"({run_path / 'checkpoint.pt'}) is loadable; continue with "
                           f"--resume {run_path}.")
    return run_path


STOP_GRACE_S = 30.0
"""Seconds the workers get to stop cleanly after SIGTERM / SIGINT (a cycle takes a few seconds)."""


def _watch(procs, errors, done, until=None):
    """Wait until all workers exit; returns None if all finished, else the failure's description.

    A worker that dies after it set its `done` event (its run is saved; only the teardown of gloo
    and the interpreter was left) has finished: nothing is lost, and a note says so.
    """
    while until is None or time.time() < until:
        codes = [p.exitcode for p in procs]
        failed = [r for r, c in enumerate(codes) if c not in (None, 0) and not done[r].is_set()]
        if all(c is not None for c in codes) and not failed:
            for r in (r for r, c in enumerate(codes) if c != 0):
                sys.stderr.write(f"train.py: note: worker {r} crashed ({_how(codes[r])}) while "
                                 "shutting down, after all it trained was saved; nothing is lost.\n")
            return None
        if failed:
            time.sleep(1.0)  # let the other workers' reports arrive, then pick the root cause
            return _root_cause(procs, errors)
        time.sleep(0.2)
    return f"the workers did not stop within {STOP_GRACE_S:.0f} s of the stop signal"


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _root_cause(procs, errors):
    """'worker R failed: cause' for the first real failure (peers' collective errors come last)."""
    reports = {}
    while True:
        try:
            rank, t, collective, msg, tb = errors.get(timeout=0.1)
        except queue.Empty:
            break
        reports[rank] = (collective, t, msg, tb)
    raised = sorted((t, r) for r, (c, t, _, _) in reports.items() if not c)
    if raised:
        r = raised[0][1]
        sys.stderr.write(reports[r][3])
        return f"worker {r} failed: {reports[r][2]}"
    for r, p in enumerate(procs):
        if p.exitcode not in (None, 0) and r not in reports:
            return f"worker {r} died ({_how(p.exitcode)})"
    silent = [r for r in range(len(procs)) if r not in reports]
    if silent:  # everyone who reported only timed out waiting: the silent worker hung
        return (f"worker {silent[0]} stopped responding (its peers timed out after --timeout "
                f"seconds waiting for it)")
    r = min(reports, key=lambda k: reports[k][1])
    return f"worker {r} failed: {reports[r][2]}"


def _how(exitcode):
    """'signal SIGABRT' or 'exit code 3' for a process's exit code."""
    return f"signal {signal.Signals(-exitcode).name}" if exitcode < 0 else f"exit code {exitcode}"


def _stop(procs):
    """Terminate, then kill, every still-running worker."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.time() + 5
    for p in procs:
        p.join(max(0.0, deadline - time.time()))
        if p.is_alive():
            p.kill()
            p.join()


def _is_collective_error(e):
    """True for errors that only say a peer went away (not the root cause of a failure)."""
    text = f"{type(e).__name__} {e}".lower()
    return isinstance(e, dist.DistError) or any(
        s in text for s in ("gloo", "connection closed", "connection reset", "timed out", "broken pipe"))


def _worker_entry(rank, world, cfg_dict, run_path, init_method, errors, parent_pid, stop_event, stop_at,
                  done):
    """Spawned process: set up gloo, run the worker, report any failure to the parent (or `done`)."""
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "TRAIN_PARENT_PID": str(parent_pid)})
    try:
        cfg = Config(**cfg_dict)
        dist.init_process_group("gloo", init_method=init_method, rank=rank, world_size=world,
                                timeout=datetime.timedelta(seconds=cfg.timeout))
        worker(rank, world, cfg, Path(run_path), stop_event, stop_at)
        done.set()
        dist.destroy_process_group()
    except BaseException as e:  # noqa: BLE001 - everything is reported to the parent
        errors.put((rank, time.time(), _is_collective_error(e), f"{type(e).__name__}: {e}",
                    "" if isinstance(e, CheckpointError) else traceback.format_exc()))
        sys.exit(1)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_torchrun(cfg):
    """Entry under torchrun: the world comes from RANK / WORLD_SIZE / MASTER_ADDR (env://)."""
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    data_flow(cfg, world)  # refuses N agents that the world size does not divide (before any rendezvous)
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=cfg.timeout))
    box = [None]
    if rank == 0:
        box = [str(prepare_run(cfg)), dataclasses.asdict(cfg)]
    else:
        box = [None, None]
    dist.broadcast_object_list(box, 0)
    cfg = Config(**box[1])
    try:
        worker(rank, world, cfg, Path(box[0]), stop_at=deadline_from(cfg, time.time()))
    except Exception as e:
        sys.stderr.write(f"train.py: worker {rank} failed: {type(e).__name__}: {e}\n")
        raise
    dist.destroy_process_group()
    return Path(box[0])


# -------------------------------------------------------------------- benchmark and entry point
def benchmark(cfg):
    """End-to-end env steps/s of each layout of benchmark_layouts, side by side, and the learner's share.

    Runs one epoch per layout at the given settings (default here: 5 cycles of the paper's 2 rollouts
    per agent and 40 updates, 1 test episode per agent: the paper's 10 % share of test steps) and
    reads progress.csv: steps/s = env steps / epoch time; learner_share = time_learn / time_epoch;
    learner_over_env = (time_epoch - time_env) / time_env
    (everything that is not env stepping: acting, HER sampling, updates, syncs, normalizer, logging).
    """
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, agents, workers, sync in benchmark_layouts(cfg):
            c = dataclasses.replace(cfg, agents=agents, workers=workers, sync=sync, epochs=1, run_dir=tmp,
                                    name=label, benchmark=False, tensorboard=False)
            with open(launch(c) / "progress.csv") as f:
                row = next(csv.DictReader(f))
            steps = int(row["env_steps"])
            te, tl, tep = (float(row[k]) for k in ("time_env", "time_learn", "time_epoch"))
            updates = c.cycles * c.batches
            out[label] = {"env_steps_per_s": round(steps / tep, 1),
                          "updates_per_s_incl_sampling": round(updates / tl, 1),
                          "samples_per_update": int(float(row["samples_per_update"])),
                          "env_steps_per_s_per_worker": round(steps / workers / tep, 1),
                          "learner_share": round(tl / tep, 3),
                          "learner_over_env": round((tep - te) / te, 3),
                          "time_epoch_s": round(tep, 2)}
        first = next(iter(out))
        for label in list(out)[1:]:
            out[f"speedup_{label}_vs_{first}"] = round(out[label]["env_steps_per_s"]
                                                       / out[first]["env_steps_per_s"], 3)
    print(json.dumps(out))
    return out


def benchmark_layouts(cfg):
    """(label, agents, workers, sync) of --benchmark: with --agents N, N agents as cfg.workers and as
    N worker processes, and one agent per worker on 2 workers (the flow before --agents); without,
    one agent per worker on 1 and on 2 workers."""
    if not cfg.agents:
        return [("workers1", 0, 1, cfg.sync), ("workers2", 0, 2, cfg.sync)]
    n = cfg.agents
    layouts = [(f"agents{n}_workers{w}", n, w, "grads") for w in dict.fromkeys((cfg.workers, n))]
    return layouts + [("agents0_workers2", 0, 2, "params")]


def main(argv=None):
    """CLI entry: parse, then spawn workers (or join torchrun's world); returns the exit code.

    argv: command-line arguments (default sys.argv[1:]) or a ready Config (from python code).
    """
    try:
        if isinstance(argv, Config):
            cfg, argv = argv, []
            check_config(cfg)
        else:
            cfg = parse_config(argv)
        if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
            run_torchrun(cfg)
            return 0
        if cfg.benchmark:
            if "--cycles" not in (argv if argv is not None else sys.argv):
                cfg.cycles, cfg.test_rollouts = 5, 1  # 10 % test episodes, as 50 cycles + 10 tests
            benchmark(cfg)
            return 0
        path = launch(cfg)
    except UsageError as e:
        sys.stderr.write(f"train.py: error: {e}\n")
        return 2
    except RuntimeError as e:
        sys.stderr.write(f"train.py: {e}\n")
        return 1
    if last_epoch(path) == cfg.epochs - 1:
        print(f"run finished: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
