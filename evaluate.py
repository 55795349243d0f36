"""Evaluate policies with the RRC 2021 protocol and regenerate the paper's tables and figures.

Paper sections "Train, test, and evaluate" and "Results", Appendix "Raw data".

RRC 2021 protocol (official ``trifinger_simulation.tasks.move_cube_on_trajectory``). One evaluation
episode lasts n = 120,000 simulator steps (2,400 actions of 50 steps at 20 Hz). A goal trajectory
[(t_0 = 0, g_0), (30000, g_1), (40000, g_2), ..., (110000, g_9)] is sampled (difficulty 3 for the
position task, difficulty-4 poses for Pro); the goal g(t) active at step t is the last g_i with
t_i <= t. The cube starts at (0, 0, 0.0325). The score is the sum of the official per-step cost
(``move_cube_on_trajectory.evaluate_state``) over all 1 kHz steps (paper Eq. 1, with d_r = 0.195 m
the arena radius and d_h = 0.1 m the goal-height range):

    s_pos = - sum_{t=1}^{n} 1/2 ( ||e_xy^t|| / (2 d_r) + |e_z^t| / d_h ),   e^t = p^t - g(t)

(the caption of the paper's Table 1 prints d_r without the factor 2; the official code and Eq. 1
use 2 d_r). For Pro policies we also report the paper's Table 4 deviations, the means over all n
steps of dev_dis = ||p^t - g_xyz(t)|| (m) and dev_angle = angle(R(q^t)^-1 R(q_g(t))) (deg), and the
RRC 2020 level-4 score  - sum_t 1/2 (pos_cost^t + dev_angle^t / pi)  (what the reference code
reports; the README's "Deviations from the reference code" table, row "Pro score"). Orientation
errors are also split (ours, not the paper's): tilt = min over psi of angle(R_g^-1 R_z(psi) R^t), the
part no turn of the cube about the vertical removes (``env.tilt_angle``), and yaw = the rest.

The env (``env.make(task, mode="rrc")``) adds these per-substep terms into ``info`` (``rrc_score``,
``rrc2020_score``, ``pos_dev``, ``ori_dev`` per agent step); ``run_episode`` below sums them,
``evaluate`` runs episodes in parallel, and the tables print them beside ``PAPER``. Evaluations run
on the official physics; ``--physics fast`` (the training geometry) is labelled as such.

Usage (``--help``): ``python evaluate.py [CKPT | --policy zero|random] [--episodes 15 --seed 0 ...]``,
``--table 1|2|3|4|raw`` / ``--figure 2|dr|kt`` [--quick] [--train] (from train.py's runs
``runs/<preset>[-quick]-s<seed>``, evaluations cached beside each checkpoint), ``--curve RUN``,
``--paired A.json B.json`` (two evaluations of the same episodes, paired; ``A1.json,A2.json`` pools
several seeds' files), ``--segments A.json [B.json]`` (where an evaluation loses its points, goal
segment by goal segment), ``--protocol train``
(training-type test episodes; with ``--task pro`` orientation and pose success too) and
``--compare-physics`` (the fast vs the official physics on identical actions).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from scipy import stats

import ddpg
import env  # quiet: env.py imports pybullet without its banner
from ddpg import UsageError
from env import p as pybullet  # pybullet, imported by env.py without its banner
from train import arg, progress_bar  # a settings field with its --help text, as train.py's Config

ROOT = Path(__file__).resolve().parent
PRETRAINED = ROOT / "pretrained" / "position.pt"
RRC_AGENT_STEPS = env.RRC_EPISODE_LENGTH // env.STEP_SIZE  # 2400 actions: one RRC 2021 episode
QUICK_EPISODES, QUICK_AGENT_STEPS = 2, 400  # --quick: 2 trajectories of 400 actions
MAIN_JOB_SEED = 3  # no CKPT: trajectory 1 of this seed starts with a goal 8.7 cm up: the clip shows a lift


# == The RRC 2021 protocol: one episode ======================================================
def run_episode(policy, trajectory, task, *, dr=False, stuck=False, seed=0, agent_steps=RRC_AGENT_STEPS,
                physics="official", render_steps=0, env_kwargs=None, on_steps=None):
    """Run one RRC 2021 episode of ``policy(obs) -> action`` on the goal ``trajectory``.

    Returns dict(score = sum of info["rrc_score"], steps, random_steps[, for pro: rrc2020_score and
    pos_dev_m, ori_dev_rad, ori_dev_deg, the Table 4 means over all simulator steps][, frames if
    render_steps]). ``on_steps(1)`` is called after every agent step (progress bars).
    """
    e = env.make(task, mode="rrc", domain_randomization=dr, physics=physics, **(env_kwargs or {}))
    rng = np.random.default_rng([seed, 7])
    heuristic = StuckHeuristic() if stuck else None
    obs, _ = e.reset(seed=seed, options={"trajectory": trajectory})
    settings = e.unwrapped.settings
    segments = GoalSegments(settings.success_threshold, settings.ori_threshold, settings.step_size)
    frames, random_steps, steps = [], 0, 0
    for k in range(agent_steps):
        if k < render_steps and k % env.VIDEO_EVERY == 0:
            frames.append(e.render())
        if heuristic is not None and heuristic.take_random():
            action = rng.uniform(e.action_space.low, e.action_space.high).astype(np.float32)
            random_steps += 1
        else:
            action = np.asarray(policy(obs), dtype=np.float32)
        goal = obs["desired_goal"]
        obs, _, terminated, truncated, info = e.step(action)
        steps += 1
        segments.step(goal, obs, info, last=k == agent_steps - 1 or terminated or truncated)
        if heuristic is not None:
            heuristic.update(info["xy_error"])
        if on_steps is not None:
            on_steps(1)
        if terminated or truncated:
            break
    n, totals = settings.step_size * steps, segments.totals  # simulator steps; the episode's sums
    e.close()
    out = {"score": totals["rrc_score"], "steps": steps, "random_steps": random_steps, **segments.counts,
           "by_segment": segments.by_segment}
    if task == "pro":
        out.update(rrc2020_score=totals["rrc2020_score"], pos_dev_m=totals["pos_dev"] / n,
                   ori_dev_rad=totals["ori_dev"] / n, ori_dev_deg=math.degrees(totals["ori_dev"] / n),
                   **tilt_split(totals["ori_dev"] / n, totals["tilt_dev"] / n, "dev"))
    if render_steps:
        out["frames"] = frames
    return out


def tilt_split(angle, tilt, kind):
    """A mean orientation error `angle` (rad) split by its mean tilt part `tilt` (rad, env.tilt_angle:
    what no turn about the vertical axis removes) into {tilt_<kind>_deg, yaw_<kind>_deg} (the rest:
    what a turn about the vertical axis alone would remove), in degrees."""
    return {f"tilt_{kind}_deg": math.degrees(tilt), f"yaw_{kind}_deg": math.degrees(angle - tilt)}


DROP_GOAL_Z = env.CUBE_WIDTH / 2 + 0.02  # m: above this goal height a cube coming down is a drop
INFO_SUMS = ("rrc_score", "rrc2020_score", "pos_dev", "ori_dev", "tilt_dev")  # summed per segment and episode


class GoalSegments:
    """One RRC episode's goal segments (a goal held from its start time to the next one's) and drops.

    counts: segments, segments_reached (the cube position, as observed, within the success radius of
    the segment's goal at its last step) and drops (the cube stops being airborne, info['airborne'],
    while the active goal is above DROP_GOAL_Z, so the cube was meant to stay up). Pro goals (7-D)
    also count segments_oriented (orientation within ori_threshold of the goal's at the last step)
    and segments_posed (both): where a policy loses its points, position or orientation.
    by_segment: one record per segment, in order: sim_steps, goal_z, score (sum of info's rrc_score
    over the segment), reached; Pro also oriented, rrc2020_score (its sum) and the segment's own
    Table 4 means over its simulator steps, pos_dev_m and ori_dev_deg, the latter split into
    tilt_dev_deg and yaw_dev_deg (``tilt_split``; ``evaluate.py --segments``).
    totals: the INFO_SUMS terms summed over the whole episode (run_episode's score and Table 4 means)."""

    def __init__(self, radius, ori_threshold=None, step_size=1):
        self.radius, self.ori_threshold, self.step_size = radius, ori_threshold, step_size
        self.airborne = False
        self.counts = {"segments": 0, "segments_reached": 0, "drops": 0}
        self.by_segment, self._sums, self._actions = [], dict.fromkeys(INFO_SUMS, 0.0), 0
        self.totals = dict.fromkeys(INFO_SUMS, 0.0)

    def step(self, goal, obs, info, last):
        """After one env step: `goal` is the one the action was chosen for, `obs` / `info` the step's."""
        for k in INFO_SUMS:
            x = float(info.get(k, 0.0))
            self._sums[k] += x
            self.totals[k] += x
        self._actions += 1
        if last or not np.array_equal(obs["desired_goal"], goal):  # the segment of `goal` ends here
            self.counts["segments"] += 1
            reached = np.linalg.norm(obs["achieved_goal"][:3] - goal[:3]) <= self.radius
            self.counts["segments_reached"] += int(reached)
            n = self._actions * self.step_size  # the segment's simulator steps
            record = {"sim_steps": n, "goal_z": float(goal[2]), "score": self._sums["rrc_score"],
                      "reached": int(reached)}
            if len(goal) == 7:
                oriented = env.quat_angle(goal[3:], obs["achieved_goal"][3:]) <= self.ori_threshold
                for k, ok in (("segments_oriented", oriented), ("segments_posed", reached and oriented)):
                    self.counts[k] = self.counts.get(k, 0) + int(ok)
                record.update(oriented=int(oriented), rrc2020_score=self._sums["rrc2020_score"],
                              pos_dev_m=self._sums["pos_dev"] / n,
                              ori_dev_deg=math.degrees(self._sums["ori_dev"] / n),
                              **tilt_split(self._sums["ori_dev"] / n, self._sums["tilt_dev"] / n, "dev"))
            self.by_segment.append(record)
            self._sums, self._actions = dict.fromkeys(INFO_SUMS, 0.0), 0
        airborne = bool(info.get("airborne", 0.0))
        self.counts["drops"] += int(self.airborne and not airborne and goal[2] > DROP_GOAL_Z)
        self.airborne = airborne


TRAIN_KEYS = ("success", "xy_success", "xy_error", "pos_error", "lifted_any", "lifted_last", "airborne_any",
              "airborne_last")
"""--protocol train: what one training-type test episode reports (the Figure 2 measure, plus lifting)."""
PRO_TRAIN_KEYS = ("pos_success", "ori_success", "ori_error_deg", "tilt_error_deg", "yaw_error_deg")
"""--protocol train --task pro also reports 3-D position success and orientation success (error within
the r_ori threshold, Eq. 5) at the last step and the orientation error in degrees (mean over the
steps), split into its tilt and yaw parts (``tilt_split``); 'success' is then pose success, position
and orientation together (the env's is_success)."""
TRAIN_STARTS = ("train", "rrc")  # --start: the noisy training start, or the RRC start (centre, yaw 0)


def run_train_episode(policy, task, *, seed=0, physics="official", start="train", on_steps=None):
    """One training-type test episode (train.py's test episodes): 90 agent steps, a new goal every 30,
    the deterministic ``policy``; the cube starts as in training (``start="train"``: xy ~ clip(N(0,
    0.1), +-0.1), yaw = 2 atan(N(0, 1))) or at the RRC start (``"rrc"``: centre, yaw 0).

    Returns success / xy_success (3-D and xy success at the last step, as Figure 2), xy_error /
    pos_error (means over the steps), lifted_any / lifted_last (info['lifted']: the cube centre above
    env.LIFT_HEIGHT at some step / at the last step), airborne_any / airborne_last (info['airborne']:
    its lowest corner above env.AIRBORNE_CLEARANCE, so a cube tipped onto an edge or corner does not
    count), score (summed RRC cost, Eq. 1), start (the cube's start position and quaternion) and
    trajectory (the episode's goals, [(t, goal)]: evaluate() writes it as JSON lists)."""
    e = env.make(task, physics=physics, noisy_reset=start == "train")
    obs, _ = e.reset(seed=seed)
    infos = []
    for _ in range(e.unwrapped.max_steps):
        obs, _, _, _, info = e.step(np.asarray(policy(obs), dtype=np.float32))
        infos.append(info)
        if on_steps is not None:
            on_steps(1)
    e.close()
    return {"start": [float(x) for part in e.unwrapped.initial_cube_pose for x in part],
            "trajectory": e.unwrapped.trajectory, **train_measures(infos, task)}


def train_measures(infos, task):
    """TRAIN_KEYS (and PRO_TRAIN_KEYS for the Pro task), score and steps of one episode's step infos."""
    def steps(k):
        return np.array([i[k] for i in infos], dtype=float)
    last, score = infos[-1], 0.0
    for i in infos:  # summed in step order, as the RRC scorer (not numpy's pairwise sum)
        score += i["rrc_score"]
    out = {"success": last["is_success"], "xy_success": last["xy_success"],
           "xy_error": float(steps("xy_error").mean()), "pos_error": float(steps("pos_error").mean()),
           "lifted_any": float(steps("lifted").max()), "lifted_last": last["lifted"],
           "airborne_any": float(steps("airborne").max()), "airborne_last": last["airborne"],
           "score": score, "steps": len(infos)}
    if task == "pro":
        out.update(pos_success=last["pos_success"], ori_success=last["ori_success"],
                   ori_error_deg=float(np.degrees(steps("ori_error")).mean()),
                   **tilt_split(steps("ori_error").mean(), steps("tilt_error").mean(), "error"))
    return out


class StuckHeuristic:
    """Real-robot stuck heuristic (paper "Real robot evaluation"; the reference evaluate_stage1.py).

    A counter c counts consecutive agent steps whose xy error (against the goal the action was chosen
    for) exceeds ``threshold`` (0.04 m in the reference code); a step within it resets c to 0. While
    c >= ``fails`` (50) the action is uniform random; once c > fails + 5 the counter restarts at 0 after
    that random action: 7 random steps (c = 50 ... 56) per stuck event.
    """

    def __init__(self, threshold=0.04, fails=50, rand_actions=5):
        self.threshold, self.fails, self.rand_actions, self.count = threshold, fails, rand_actions, 0

    def take_random(self):
        """True if this step's action must be random (call once per step, before acting)."""
        if self.count > self.fails + self.rand_actions:
            self.count = 0
            return True
        return self.count >= self.fails

    def update(self, xy_error):
        """Record the step's xy error (m)."""
        self.count = self.count + 1 if xy_error > self.threshold else 0


# == Policies, trajectories, many episodes in parallel =======================================
def checkpoint_spec(path, task=None, goal_only=False):
    """(task, spec) for checkpoint ``path`` on ``task`` (default: its own). The file is read once,
    here: spec = ("checkpoint", path, goal_only, weights, identity), and the episode workers act with
    those weights, so replacing or deleting the file during an evaluation changes nothing. A bad file
    or one of another task is refused (UsageError); ``goal_only`` allows a position checkpoint on Pro
    (it then sees only the goal's xyz: Table 4's TEACHER)."""
    accepted = ("pro", "position") if goal_only and task == "pro" else (task or ("position", "pro"))
    ckpt, sha = ddpg.load_checkpoint_sha256(path, task=accepted)
    identity = {"path": rel(path), "sha256": sha, **{k: ckpt.get(k) for k in ("task", "epoch", "env_steps")}}
    return task or ckpt["task"], ("checkpoint", str(path), goal_only, ddpg.slim_checkpoint(ckpt), identity)


def policy_id(spec):
    """What an evaluation evaluated: a checkpoint's path, sha256, task, epoch and env steps, or a baseline."""
    return spec[4] if spec[0] == "checkpoint" else {"policy": spec[0]}


def make_policy(spec, rng):
    """``policy(obs) -> action`` from a spec: ("zero",), ("random",), ("scripted",) (kt.ScriptedTeacher)
    or checkpoint_spec's ("checkpoint", path, goal_only, weights, identity)."""
    if spec[0] == "scripted":
        import kt  # the scripted lift-and-carry controller; it refuses a Pro goal in one sentence

        return kt.ScriptedTeacher()
    if spec[0] == "zero":
        return lambda obs: np.zeros(9, dtype=np.float32)
    if spec[0] == "random":
        high = np.float32(env.ACTION_MAX)  # the bound of the env's float32 action space
        return lambda obs: rng.uniform(-high, high, 9).astype(np.float32)
    policy = ddpg.Policy.from_checkpoint(spec[3])  # the weights read once by checkpoint_spec
    n = policy.dims["goal"]  # a position policy on Pro (TEACHER) sees the xyz part of the 7-D goals
    return lambda obs: policy({**obs, "desired_goal": obs["desired_goal"][:n]})


@dataclass
class EvalSettings:
    """Settings of one evaluation; each field is the CLI flag of that name, with this help."""

    episodes: int = arg(15, "goal trajectories (default 15, as the paper; its Table 1 uses 10)")
    seed: int = arg(0, "trajectory seed: the same seed gives the same trajectories (default 0)")
    task: str | None = arg(None, "default: the checkpoint's task (position for baselines)")
    dr: bool = arg(False, "domain-randomised simulation (stand-in for the real robot)")
    stuck: bool = arg(False, "real-robot stuck heuristic: 7 random actions after 50 steps > 4 cm off in xy")
    agent_steps: int = arg(RRC_AGENT_STEPS, "actions per episode (default 2400 = 120,000 simulator steps; "
                                            "fewer truncates)")
    workers: int = arg(0, "parallel episodes (default 0: the available cores)")
    goal_duration: int | None = arg(None, "simulator steps per goal instead of the RRC 2021 schedule (the "
                                          "reference Pro test script used 5000)")
    physics: str = arg("official", "collision geometry: official (default; the paper's protocol) or fast "
                                   "(train.py --physics fast; labelled as not comparable)")
    protocol: str = arg("rrc", "rrc (default: RRC 2021 episodes of 120,000 steps) or train (train.py's "
                               "90-step test episodes, a new goal every 30: success, xy success, lifting)")
    start: str = arg("train", "--protocol train: cube start 'train' (training's noisy start) or 'rrc' "
                              "(centre, yaw 0)")


CHOICES = {"task": env.TASKS, "physics": env.PHYSICS_CHOICES, "protocol": ("rrc", "train"),
           "start": TRAIN_STARTS}


_STEPS_DONE = None  # the multiprocessing.Value of agent steps done, shared with forked workers (bar)


def _count_steps(k):
    with _STEPS_DONE.get_lock():
        _STEPS_DONE.value += k


def _episode_job(i, spec, task, s, trajectory, render_steps, on_steps=_count_steps):
    """Episode i of an evaluation (in a worker process, or here with on_steps=bar.update)."""
    torch.set_num_threads(1)
    policy = make_policy(spec, np.random.default_rng([s.seed, i, 3]))
    seed = int(np.random.SeedSequence([s.seed, i]).generate_state(1)[0])
    if s.protocol == "train":
        return run_train_episode(policy, task, seed=seed, physics=s.physics, start=s.start, on_steps=on_steps)
    return run_episode(policy, trajectory, task, dr=s.dr, stuck=s.stuck, seed=seed, agent_steps=s.agent_steps,
                       physics=s.physics, render_steps=render_steps, on_steps=on_steps)


def evaluate(spec, task, s: EvalSettings, render_steps=0, progress=True, desc="steps", render_episode=0):
    """s.episodes seeded episodes of a policy spec, in parallel: episode dicts in order, with trajectories
    (episode render_episode, counted from 0, renders its first render_steps actions)."""
    trajs = ([None] * s.episodes if s.protocol == "train"  # train: episodes seeded (s.seed, i)
             else env.rrc_trajectories(task, s.episodes, s.seed, s.goal_duration))
    jobs = [(i, spec, task, s, traj, render_steps if i == render_episode else 0)
            for i, traj in enumerate(trajs)]
    workers = max(1, min(s.workers or len(os.sched_getaffinity(0)), len(jobs)))  # 0: the cores we may use
    bar = progress_bar(len(jobs) * s.agent_steps, desc, "step", file=sys.stderr, disable=not progress)
    if workers == 1:
        results = [_episode_job(*job, on_steps=bar.update) for job in jobs]
    else:
        global _STEPS_DONE
        ctx = mp.get_context("fork")
        _STEPS_DONE = ctx.Value("q", 0)  # before the fork: every worker inherits it
        with ctx.Pool(workers) as pool:
            pending = pool.starmap_async(_episode_job, jobs, chunksize=1)
            while not pending.ready():
                pending.wait(0.5)
                bar.update(_STEPS_DONE.value - bar.n)
            results = pending.get()
    bar.update(bar.total - bar.n)
    bar.close()
    for r, traj in zip(results, trajs):  # the goal trajectory as JSON lists [[t, [g...]], ...]
        r["trajectory"] = [[int(t), [float(x) for x in np.ravel(g)]] for t, g in traj or r["trajectory"]]
    return results


def summarize(results, task):
    """Mean and sample SD (ddof=1; 0 for one episode) of each reported quantity (that every episode has)."""
    keys = ["score"] + (["rrc2020_score", "pos_dev_m", "ori_dev_deg", "tilt_dev_deg", "yaw_dev_deg"]
                        if task == "pro" else [])
    keys = [k for k in keys if all(k in r for r in results)]
    v = {k: np.array([r[k] for r in results], dtype=float) for k in keys}
    return {k: (float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0) for k, x in v.items()}


# == One evaluation from the command line ====================================================
QUICK_NOTE = "NOTE: --quick numbers are NOT comparable with the paper's (tiny training runs, short episodes)."
TRUNC_NOTE = "NOTE: truncated episodes (--agent-steps < 2400): scores are NOT comparable with the paper's."
FAST_NOTE = ("NOTE: --physics fast (reduced collision geometry, the training physics) is NOT the official "
             "simulator: scores are NOT comparable with the paper's.")
SIM_NOTE = ("NOTE: the paper's 'Real robot' numbers are replaced by OUR DOMAIN-RANDOMISED SIMULATION "
            "(a stand-in, not a robot).")


def rel(path):
    """A path for messages: relative to the current folder when below it."""
    r = os.path.relpath(path)
    return r if not r.startswith("..") else str(path)


def describe(spec):
    return rel(spec[1]) if spec[0] == "checkpoint" else f"{spec[0]} baseline"


def print_evaluation(results, task, spec, s, quick=False):
    where = "DOMAIN-RANDOMISED SIMULATION (stand-in for the real robot)" if s.dr else "simulation"
    physics = "FAST PHYSICS (not the official simulator)" if s.physics == "fast" else "official physics"
    full, n = s.agent_steps == RRC_AGENT_STEPS, s.agent_steps * env.STEP_SIZE
    print(f"RRC 2021 evaluation of {describe(spec)}: task {task}, {where}, {physics}, {len(results)} "
          f"trajector{'y' if len(results) == 1 else 'ies'} (seed {s.seed}), {n} simulator steps each"
          f"{'' if full else ' (TRUNCATED)'}{', stuck heuristic on' if s.stuck else ''}")
    summ = summarize(results, task)
    print(f"score (sum of -cost over all steps): {summ['score'][0]:,.0f} +- {summ['score'][1]:,.0f} "
          "(mean +- SD)\nper episode: " + ", ".join(f"{r['score']:,.0f}" for r in results))
    if task == "pro":
        (pm, ps), (om, osd), (rm, rs) = summ["pos_dev_m"], summ["ori_dev_deg"], summ["rrc2020_score"]
        (tm, tsd), (ym, ysd) = (summ.get(k, (math.nan,) * 2) for k in ("tilt_dev_deg", "yaw_dev_deg"))
        print(f"mean position deviation dev_dis: {pm:.4f} m +- {ps:.4f}\n"
              f"mean orientation deviation dev_angle: {om:.1f} deg +- {osd:.1f} = tilt {tm:.1f} +- {tsd:.1f} "
              f"(no turn about the vertical removes it) + yaw {ym:.1f} +- {ysd:.1f}\n"
              f"RRC 2020 level-4 score: {rm:,.0f} +- {rs:,.0f}")
    if all("segments" in r for r in results):
        reached, total = sum(r["segments_reached"] for r in results), sum(r["segments"] for r in results)
        print(f"goal segments ending within {env.EnvSettings().success_threshold * 100:.0f} cm: {reached} of "
              f"{total}; drops (airborne cube down while its goal is up): "
              + ", ".join(str(r["drops"]) for r in results))
        if all("segments_oriented" in r for r in results):
            oriented, posed = (sum(r[k] for r in results) for k in ("segments_oriented", "segments_posed"))
            degrees = math.degrees(env.EnvSettings().ori_threshold)
            print(f"goal segments ending within {degrees:.0f} deg of the goal's orientation: {oriented} of "
                  f"{total}; within both: {posed} of {total}")
    if s.stuck:
        print("random steps taken by the stuck heuristic: "
              + ", ".join(str(r["random_steps"]) for r in results))
    notes = ((QUICK_NOTE, quick), (TRUNC_NOTE, not full and not quick), (FAST_NOTE, s.physics == "fast"))
    for note in (note for note, applies in notes if applies):
        print(note)


def cmd_evaluate(args):
    """Evaluate a checkpoint or a baseline; print the scores and write the JSON and video asked for."""
    s = EvalSettings(**{f.name: getattr(args, f.name) for f in fields(EvalSettings)})
    if args.ckpt is None and args.policy is None:  # the README's first command: the shipped policy
        shipped = PRETRAINED.is_file()
        args.ckpt, args.policy = (str(PRETRAINED), None) if shipped else (None, "zero")
        s.episodes = 1 if args.episodes == EvalSettings.episodes else args.episodes
        s.seed = MAIN_JOB_SEED if args.seed == EvalSettings.seed else args.seed
        args.video = args.video or "runs/evaluate/pretrained.gif"
        print("No checkpoint given: " + (f"evaluating the shipped policy {rel(PRETRAINED)}" if shipped else
              "no shipped policy yet (train one with `python train.py`), so the zero-torque baseline") +
              f" on {s.episodes} trajector{'y' if s.episodes == 1 else 'ies'} of seed {s.seed}, a video of "
              f"episode {args.video_episode} in {args.video}.")
    if args.quick:
        s.episodes, s.agent_steps = min(s.episodes, QUICK_EPISODES), min(s.agent_steps, QUICK_AGENT_STEPS)
    if args.ckpt is not None and args.policy is not None:
        raise UsageError("give either a checkpoint or --policy, not both.")
    if s.episodes < 1 or s.agent_steps < 1 or not args.video_seconds > 0:
        raise UsageError("--episodes and --agent-steps must be at least 1, --video-seconds above 0.")
    if args.video and Path(args.video).suffix.lower() not in env.VIDEO_SUFFIXES:
        raise UsageError(f"--video {args.video}: use a file name ending in {', '.join(env.VIDEO_SUFFIXES)}.")
    if not 1 <= args.video_episode <= s.episodes:
        raise UsageError(f"--video-episode {args.video_episode}: give 1 to --episodes ({s.episodes}).")
    task, spec = (checkpoint_spec(args.ckpt, s.task, goal_only=args.position_goal_only)
                  if args.ckpt is not None else (s.task or "position", (args.policy,)))
    if s.protocol == "train":
        return evaluate_train_protocol(spec, task, s, args)
    steps = min(s.agent_steps, max(1, round(args.video_seconds * env.VIDEO_FPS)) * env.VIDEO_EVERY)
    shown = args.video_episode - 1  # the episode --video records, counted from 0
    results = evaluate(spec, task, s, render_steps=steps if args.video else 0, render_episode=shown)
    print_evaluation(results, task, spec, s, quick=args.quick)
    if args.json:
        write_json(args.json, rrc_doc(spec, task, s, results))
    if args.video:
        print(f"wrote {args.video} ({env.save_video(results[shown]['frames'], args.video)} of episode "
              f"{args.video_episode})")


def rrc_doc(spec, task, s, results):
    """The --json document of an RRC evaluation: everything needed to replay it (each episode's goal
    trajectory (t, goal), score, deviations) and to pair it (--paired)."""
    return {"policy": describe(spec), "policy_id": policy_id(spec), "task": task, "seed": s.seed,
            "physics": s.physics, "simulation": "domain-randomised" if s.dr else "standard",
            "stuck_heuristic": s.stuck, "simulator_steps_per_episode": s.agent_steps * env.STEP_SIZE,
            "episodes": [{k: v for k, v in r.items() if k != "frames"} for r in results],
            "summary": {k: {"mean": m, "sd": sd} for k, (m, sd) in summarize(results, task).items()}}


def write_json(path, doc):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}")


def evaluate_train_protocol(spec, task, s, args):
    """--protocol train: N training-type test episodes; print each TRAIN_KEYS mean +- SE, write --json."""
    if s.dr or s.stuck or s.goal_duration is not None or args.video or args.quick:
        raise UsageError("--protocol train runs plain 90-step training episodes; drop --dr, --stuck, "
                         "--goal-duration, --video and --quick.")
    s.agent_steps = env.EnvSettings.episode_steps  # for the progress bar
    results = evaluate(spec, task, s)
    summary = {}
    for k in TRAIN_KEYS + (PRO_TRAIN_KEYS if task == "pro" else ()):
        x = np.array([r[k] for r in results], dtype=float)
        summary[k] = {"mean": float(x.mean()), "se": float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1
                      else 0.0}
    physics = "FAST PHYSICS (not the official simulator)" if s.physics == "fast" else "official physics"
    start = "training start (noisy xy and yaw)" if s.start == "train" else "RRC start (centre, yaw 0)"
    print(f"Training-type test episodes of {describe(spec)}: task {task}, {physics}, {start}, "
          f"{len(results)} episodes of {s.agent_steps} steps (seed {s.seed}); mean +- SE")
    lift = f"cube centre above {env.LIFT_HEIGHT * 100:.1f} cm"
    air = f"lowest corner above {env.AIRBORNE_CLEARANCE * 100:.1f} cm"
    labels = {"success": "3-D + orientation success at the last step" if task == "pro" else
              "3-D success at the last step", "xy_success": "xy success at the last step",
              "xy_error": "xy error (mean over steps)", "pos_error": "3-D error (mean over steps)",
              "lifted_any": f"{lift} at some step", "lifted_last": f"{lift} at the last step",
              "airborne_any": f"{air} at some step", "airborne_last": f"{air} at the last step"}
    if task == "pro":
        labels.update(pos_success="3-D success at the last step", ori_success=(
            f"orientation within {np.degrees(env.EnvSettings.ori_threshold):.0f} deg at the last step"),
            ori_error_deg="orientation error (mean over steps)",
            tilt_error_deg="  its tilt (no turn about the vertical removes)",
            yaw_error_deg="  its yaw (a turn about the vertical removes)")
    units = {"xy_error": " m", "pos_error": " m", "ori_error_deg": " deg", "tilt_error_deg": " deg",
             "yaw_error_deg": " deg"}  # the rest: shares of episodes
    for k, label in labels.items():
        print(f"  {label:44s} {summary[k]['mean']:.4f} +- {summary[k]['se']:.4f}{units.get(k, '')}")
    if args.json:
        write_json(args.json, {"policy": describe(spec), "policy_id": policy_id(spec), "task": task,
                               "protocol": "train", "start": s.start, "seed": s.seed, "physics": s.physics,
                               "episodes": results, **summary})


# == The paper's numbers and the runs behind each row of its tables and figures ==============
# The paper's numbers live once, in paper_data.json (copied from the paper's tables; its "about"
# entry says what each table holds and in which units). Seeds are its keys as strings: "0", "123", "200".
PAPER = json.loads((ROOT / "paper_data.json").read_text())
SEEDS = (0, 123, 200)
KT_SEED = 123  # train.py's default seed (the reference code's default)
TABLE3_TYPES = {"Scratch(DR)": "dr-scratch", "Scratch(NDR)": "position", "Scratch(NDR) + Tune(DR)": "dr-tune"}
RAW_KINDS = {"DR": ("dr-scratch", "trained with DR from scratch"),
             "NDR": ("position", "trained from scratch without DR"),
             "Tune": ("dr-tune", "trained without DR, then tuned with DR")}
TABLE4_METHODS = {"ACTOR-CRITIC": "pro-actor-critic", "ACTOR": "pro-actor", "COLLECT": "pro-collect",
                  "SCRATCH": "pro-scratch"}
KT_PRESETS = ("pro-actor-critic", "pro-actor", "pro-collect")  # the runs that need a teacher
KT_BUDGET = ("workers", "agents", "physics", "epochs")  # what a missing KT run copies from an existing one
FIGURES = {  # --figure: file, headline, the paper's stated outcome (no numbers), panels, runs, seeds
    "2": ("figure2", "Figure 2: success rate (final goal achieved) vs env steps, mean over seeds.",
          ("(i) converges fastest and most stably; (ii) and (iii) slower; (iv) r_dis with HER very slow; "
           "(v) r_dis and (vi) sparse without HER barely learn (avg of 3 seeds, ~1.7M steps)"),
          [("Success rate vs experience", "success rate", "success_rate", "{:.3f}")],
          {"(i) HER on r_xy, r_z not relabelled (ours)": "position", "(ii) HER on r_xy and r_z": "fig2-ii",
           "(iii) HER, standard sparse xyz": "fig2-iii", "(iv) HER, r_dis": "fig2-iv",
           "(v) r_dis, no HER": "fig2-v", "(vi) sparse, no HER": "fig2-vi"}, SEEDS),
    "dr": ("figure_dr", "Figure 'DR vs NDR': success rate vs env steps.",
           "training with DR from scratch learns slower / lower than without DR",
           [("Training with and without DR", "success rate", "success_rate", "{:.3f}")],
           {"Scratch(DR)": "dr-scratch", "Scratch(NDR)": "position"}, SEEDS),
    "kt": ("figure_kt", "Figure 'KT learning curves': test rewards vs env steps (Pro task).",
           ("SCRATCH fails on every component; ACTOR-CRITIC best (reaches positions from the start), "
            "COLLECT second, ACTOR worst of the KT modes"),
           [("(a) position reward r_xy + r_z per test episode", "reward (sum over 90 steps)", "reward_pos",
             "{:,.1f}"),
            ("(b) orientation reward r_ori per test episode", "reward (sum over 90 steps)", "reward_ori",
             "{:,.1f}"),
            ("(c) pose reward r_xy + r_z + r_ori per test episode", "reward (sum over 90 steps)",
             "reward_pose", "{:,.1f}"),
            ("(d) orientation error per test episode (ours; not in the paper)", "deg (mean over 90 steps)",
             "ori_error_deg", "{:.1f}")],
           TABLE4_METHODS, (KT_SEED,)),
}


# == Runs: where they live, how each is trained, their evaluations at table scale ============
def read_progress(path):
    """progress.csv -> dict of column name -> float array (empty or non-numeric cells become nan)."""
    data = np.genfromtxt(path, delimiter=",", names=True, ndmin=1)
    return {name: data[name].astype(float) for name in data.dtype.names}


class Tables:
    """Builds the paper's tables from the runs in ``runs_dir``; missing runs are listed (or trained)."""

    def __init__(self, runs_dir="runs", quick=False, train=False, workers=0, progress=True):
        self.runs_dir, self.quick, self.train = Path(runs_dir), quick, train
        self.workers, self.progress = workers, progress
        self.missing, self.notes = [], []

    def folder(self, preset, seed):
        """train.py's default run folder: runs/<preset>[-quick]-s<seed>."""
        return self.runs_dir / f"{preset}{'-quick' if self.quick else ''}-s{seed}"

    def train_command(self, preset, seed):
        """The train.py command that produces (or continues) the run folder(preset, seed)."""
        folder = self.folder(preset, seed)
        if (folder / "config.json").is_file():
            return ["python", "train.py", "--resume", str(folder)]
        cmd = ["python", "train.py", "--preset", preset, "--seed", str(seed), "--run-dir", str(self.runs_dir),
               "--name", folder.name] + (["--quick"] if self.quick else [])
        if preset == "dr-tune":
            cmd += ["--init-from", str(self.folder("position", seed) / "checkpoint.pt")]
        if preset not in TABLE4_METHODS.values():
            return cmd
        sibling = next(iter(self.kt_configs()), {})  # a KT run exists: the others get its budget
        sibling = {"agents": 0, **sibling} if sibling else {}  # runs before --agents: one agent per worker
        cmd += [f for k in KT_BUDGET if k in sibling for f in (f"--{k.replace('_', '-')}", str(sibling[k]))]
        teacher = self.kt_runs_teacher() or (PRETRAINED if PRETRAINED.is_file()
                                             else self.folder("position", KT_SEED) / "checkpoint.pt")
        return cmd + (["--teacher", rel(teacher)] if preset in KT_PRESETS else [])

    def kt_configs(self):
        """The config.json dicts of the existing Table 4 runs (seed KT_SEED), in Table 4's order: the
        four KT runs share one teacher and one budget (KT_BUDGET settings)."""
        cfgs = (self.folder(preset, KT_SEED) / "config.json" for preset in TABLE4_METHODS.values())
        return [json.loads(cfg.read_text()) for cfg in cfgs if cfg.is_file()]

    def kt_runs_teacher(self):
        """The teacher file the existing KT runs name (the first that still exists), else None."""
        paths = (Path(c["teacher"]) for c in self.kt_configs() if c.get("teacher"))
        return next((p for p in paths if p.is_file()), None)

    def need(self, preset, seed, file):
        """folder(preset, seed)/file, trained first with --train; None (and listed) if missing. Runs
        whose progress.csv has fewer epochs than their config.json asks for get a note."""
        path = self.folder(preset, seed) / file
        if not path.is_file() and self.train:
            if preset == "dr-tune" or (preset in KT_PRESETS and not PRETRAINED.is_file()):
                self.need("position", seed if preset == "dr-tune" else KT_SEED, "checkpoint.pt")
            cmd = shlex.join(self.train_command(preset, seed))
            print("running: " + cmd, flush=True)
            if subprocess.call(shlex.split(cmd)) != 0:
                raise UsageError(f"`{cmd}` failed; fix the training error above and rerun.")
        if not path.is_file():
            cmd = shlex.join(self.train_command(preset, seed))
            self.missing += [cmd] if cmd not in self.missing else []
            return None
        with contextlib.suppress(OSError, KeyError, ValueError):
            epochs = json.loads((path.parent / "config.json").read_text())["epochs"]
            done = len(read_progress(path.parent / "progress.csv").get("epoch", []))
            note = f"{path.parent} is incomplete ({done} of {epochs} epochs); its latest checkpoint is used."
            self.notes += [note] if done < epochs and note not in self.notes else []
        return path

    def run(self, spec, task, dr=False, n=15):
        """Episodes of a policy spec at the table's scale. Results of checkpoints inside runs_dir, and
        at full scale of those in pretrained/ (the KT teacher's Table 4 column), are cached beside them
        (eval-[<stem>-]<sim|dr>-<task>-seed0-n<N>-k<steps>.json, <stem> for files not named
        checkpoint.pt; a kept checkpoint-e<N>.pt on the 15 RRC trajectories: eval-e<N>-official.json,
        the file `evaluate.py CKPT --json` writes for it; keyed by the file's sha256)."""
        episodes, steps = (min(n, QUICK_EPISODES), QUICK_AGENT_STEPS) if self.quick else (n, RRC_AGENT_STEPS)
        s = EvalSettings(episodes=episodes, task=task, dr=dr, workers=self.workers, agent_steps=steps)
        desc = f"{describe(spec)}{' (DR)' if dr else ''}"
        if spec[0] != "checkpoint":
            return evaluate(spec, task, s, progress=self.progress, desc=desc)
        path = Path(spec[1])
        stem = "" if path.name == "checkpoint.pt" else f"{path.stem}-"
        name = f"eval-{stem}{'dr' if dr else 'sim'}-{task}-seed{s.seed}-n{episodes}-k{steps}.json"
        kept = re.fullmatch(r"checkpoint-e(\d+)", path.stem)
        if kept and not dr and (episodes, steps, s.seed) == (EvalSettings.episodes, RRC_AGENT_STEPS, 0):
            name = f"eval-e{kept[1]}-official.json"  # a kept epoch's RRC evaluation, as the runs name it
        cache = path.parent / name
        use_cache = (self.runs_dir.resolve() in path.resolve().parents
                     or (not self.quick and path.resolve().parent == PRETRAINED.resolve().parent))
        doc = json.loads(cache.read_text()) if use_cache and cache.is_file() else {}
        if doc.get("policy_id", {}).get("sha256") == policy_id(spec)["sha256"]:
            return doc["episodes"]
        res = evaluate(spec, task, s, progress=self.progress, desc=desc)
        if use_cache:  # an --json file: --paired reads it too
            write_json(cache, rrc_doc(spec, task, s, res))
        return res

    def episodes(self, preset, seed, task="position", dr=False, n=15):
        """Episode results of one run, or None if the run is missing."""
        path = self.need(preset, seed, "checkpoint.pt")
        return None if path is None else self.run(checkpoint_spec(path, task)[1], task, dr, n)

    def teacher(self):
        """The KT teacher: the one the KT runs used (their config.json 'teacher'), else the shipped
        position policy, else runs/position[-quick]-s123 (None and listed if missing)."""
        teacher = self.kt_runs_teacher() or (PRETRAINED if PRETRAINED.is_file() else None)
        return teacher or self.need("position", KT_SEED, "checkpoint.pt")

    def kt_results(self):
        """{Table 4 method: Pro episodes or None}; TEACHER = the position teacher fed the goal's xyz."""
        teacher = self.teacher()  # first: the KT runs need the teacher
        spec = None if teacher is None else checkpoint_spec(teacher, "pro", goal_only=True)[1]
        res = {"TEACHER": None if spec is None else self.run(spec, "pro")}
        epochs = {}
        for m, preset in TABLE4_METHODS.items():
            res[m], epochs[m] = self.kt_episodes(preset)
        out = {m: res[m] for m in PAPER["table4"]}
        ac = self.folder(TABLE4_METHODS["ACTOR-CRITIC"], KT_SEED)
        for n in sorted({e for m, e in epochs.items() if e is not None and e != epochs["ACTOR-CRITIC"]}):
            early = ac / f"checkpoint-e{n}.pt"  # ACTOR-CRITIC at another run's budget, beside its last epoch
            if early.is_file():
                out[f"AC e{n}"] = self.run(checkpoint_spec(early, "pro")[1], "pro")
        return out

    def kt_episodes(self, preset):
        """(A KT run's Pro episodes, its epoch), (None, None) if it is missing: of the kept
        checkpoint-e<N>.pt of its checkpoint.pt's epoch N where one exists (the slim copy of the same
        weights whose sitting wrote eval-e<N>-official.json), else of checkpoint.pt."""
        path = self.need(preset, KT_SEED, "checkpoint.pt")
        if path is None:
            return None, None
        spec = checkpoint_spec(path, "pro")[1]
        kept = path.with_name(f"checkpoint-e{spec[4]['epoch']}.pt")
        return self.run(checkpoint_spec(kept, "pro")[1] if kept.is_file() else spec, "pro"), spec[4]["epoch"]

    def scale(self, n):
        """How many episodes a table cell averages, in words."""
        return f"{QUICK_EPISODES} short trajectories ({QUICK_AGENT_STEPS} actions, --quick)" if self.quick \
            else f"{n} trajectories"

    def footer(self, lines):
        """The table's lines, then the notes, the commands of the missing runs and the --quick note."""
        lines += self.notes
        if self.missing:
            lines += ["", ("Missing runs (shown as '-' or absent curves); produce them with these commands "
                           "(or rerun this command with --train):")] + ["  " + c for c in self.missing]
        return "\n".join(lines + ([QUICK_NOTE] if self.quick else []))


# == Tables 1-4 and the Appendix's raw data, ours beside the paper's =========================
def _scores(res):
    return None if res is None else [r["score"] for r in res]


def _mean(res, key="score"):
    return None if res is None else float(np.mean([r[key] for r in res]))


def _ms(vals):
    """'mean +- SD' of a list of numbers (sample SD), '-' if None or incomplete."""
    if vals is None or len(vals) == 0 or None in vals:
        return "-"
    return f"{np.mean(vals):,.0f} +- {np.std(vals, ddof=1) if len(vals) > 1 else 0.0:,.0f}"


def _f(x, fmt="{:,.0f}"):
    return "-" if x is None else fmt.format(x)


def _row(label, cells, first, width):
    """One text-table row: the label left-aligned in `first` characters, then each cell right-aligned."""
    return f"{label:<{first}}" + "".join(f"{c:>{width}}" for c in cells)


def table1(t: Tables):
    """Table 1: scores of trained policies (10 episodes); our paper-method policy and baselines."""
    lines = [f"Table 1: RRC 2021 scores, mean +- SD over 10 trajectories (paper) | {t.scale(10)} (ours).",
             "Paper:", _row("", ("Pushing", "Cradling", "Pinching"), 28, 20)]
    lines += [_row(row, [f"{m:,} +- {sd:,}" for m, sd in cells.values()], 28, 20)
              for row, cells in PAPER["table1"].items()]
    lines += ["Ours (the strategy a policy learns is not chosen; we report our paper-method policy):",
              _row("policy", ("Simulation", "DR simulation*"), 44, 22)]
    if PRETRAINED.is_file():
        spec = checkpoint_spec(PRETRAINED, "position")[1]
        cells = [_ms(_scores(t.run(spec, "position", dr, 10))) for dr in (False, True)]
        lines.append(_row("shipped " + rel(PRETRAINED), cells, 44, 22))
    for seed in SEEDS:
        cells = [_ms(_scores(t.episodes("position", seed, "position", dr, 10))) for dr in (False, True)]
        lines.append(_row(rel(t.folder("position", seed)), cells, 44, 22))
    for base in ("zero", "random", "scripted"):
        lines.append(_row(f"{base} baseline", [_ms(_scores(t.run((base,), "position", False, 10)))], 44, 22))
    return t.footer(lines + ["* " + SIM_NOTE[6:]])


def table2(t: Tables):
    """Table 2: three seeds of the paper method, simulation column (real robots: paper only)."""
    p, robots = PAPER["table2"], ("Robch1", "Robch5", "Robch6", "Sim", "Avg")
    lines = [f"Table 2: mean score over 15 trajectories (paper) | {t.scale(15)} (ours, simulation only).",
             _row("Seed", robots + ("Sim (ours)",), 8, 12)]
    ours = [_mean(t.episodes("position", seed)) for seed in SEEDS]
    lines += [_row(s, [f"{p[str(s)][r]:,}" for r in robots] + [_f(o)], 8, 12) for s, o in zip(SEEDS, ours)]
    (rm, rs), (sm, ss) = p["average"]["Real robots"], p["average"]["Sim"]
    lines += [f"Average over seeds: real robots {rm:,} +- {rs:,} and Sim {sm:,} +- {ss:,} (paper); Sim "
              f"{_ms(ours)} (ours: mean +- SD, ddof=1, of the three seed means)."]
    return t.footer(lines)


def table3(t: Tables):
    """Table 3: Scratch(DR), Scratch(NDR), Scratch(NDR)+Tune(DR) in simulation and DR simulation."""
    p = PAPER["table3"]
    lines = [(f"Table 3: mean score over 15 trajectories (paper) | {t.scale(15)} (ours). Paper: Simulation | "
             "Real robot. Ours: Simulation | DR simulation (stand-in for the real robot)."),
             _row("Seed    Type", ("Sim (paper)", "Real (paper)", "Sim (ours)", "DR sim (ours)"), 33, 17)]
    ours = {typ: ([], []) for typ in TABLE3_TYPES}  # (simulation, DR simulation) means per seed
    for seed in SEEDS:
        for i, (typ, preset) in enumerate(TABLE3_TYPES.items()):
            for dr, column in enumerate(ours[typ]):
                column.append(_mean(t.episodes(preset, seed, dr=bool(dr))))
            cells = [f"{v:,}" for v in p[str(seed)][i]] + [_f(column[-1]) for column in ours[typ]]
            lines.append(_row(str(seed) if i == 0 else "", [], 8, 0) + _row(typ, cells, 25, 17))
    for i, typ in enumerate(TABLE3_TYPES):
        cells = [f"{m:,} +- {sd:,}" for m, sd in p["average"][i]] + [_ms(column) for column in ours[typ]]
        lines.append(_row("Average" if i == 0 else "", [], 8, 0) + _row(typ, cells, 25, 17))
    return t.footer(lines + [SIM_NOTE])


def _all_have(res, key):
    """Whether every episode of `res` (None: a missing run) holds `key` (older files may lack it)."""
    return bool(res) and all(key in e for e in res)


def table4(t: Tables):
    """Table 4: Pro-task mean deviations of the KT modes and of the teacher (15 episodes)."""
    res = t.kt_results()
    p = {m: PAPER["table4"].get(m) for m in res}  # AC e<N>: no paper number (the paper trains 500 epochs)
    rows = {"position dev_dis (m), paper": [f"{v[0]:.3f}" if v else "-" for v in p.values()],
            "position dev_dis (m), ours": [_f(_mean(r, "pos_dev_m"), "{:.3f}") for r in res.values()],
            "orientation dev_angle (deg), paper": [f"{v[1]:.1f}" if v else "-" for v in p.values()],
            "orientation dev_angle (deg), ours": [_f(_mean(r, "ori_dev_deg"), "{:.1f}")
                                                  for r in res.values()],
            "  of it tilt (deg), ours": [_f(_mean(r, "tilt_dev_deg") if _all_have(r, "tilt_dev_deg")
                                           else None, "{:.1f}") for r in res.values()],
            "RRC 2020 level-4 score, ours": [_f(_mean(r, "rrc2020_score")) for r in res.values()]}
    lines = [(f"Table 4: mean deviations in simulation over 15 Pro trajectories (paper) | {t.scale(15)} "
             "(ours)."),
             _row("", p, 40, 14), *(_row(label, cells, 40, 14) for label, cells in rows.items()),
             ("Goal schedule: RRC 2021 (t = 0, 30000, 40000, ...) with difficulty-4 poses (README deviations "
             f"table). TEACHER = {rel(t.teacher()) if t.teacher() else '(missing)'}, a position policy fed "
             "only the goal's xyz.")]
    return t.footer(lines)


def table_raw(t: Tables):
    """Appendix raw tables: per-trajectory simulation scores (ours beside the paper's Sim columns)
    and per-trajectory Pro deviations."""
    lines, paper = [], PAPER["raw"]
    for kind, (preset, title) in RAW_KINDS.items():
        cols = [(paper[f"{kind}-{seed}"], _scores(t.episodes(preset, seed)) or []) for seed in SEEDS]
        lines += [(f"Raw scores, agents {title} (paper Sim | ours Sim, same trajectory index, different "
                  "trajectories):"), _row("Num", [f"Seed {s} Sim{'ours':>9}" for s in SEEDS], 6, 23)]
        for j in range(max([15] + [len(ours) for _, ours in cols])):
            cells = [_f(pap[j] if j < 15 else None).rjust(14) + _f(o[j] if j < len(o) else None).rjust(9)
                     for pap, o in cols]
            lines.append(_row(j + 1, cells, 6, 0))
        lines += [_row("Avg", [_f(pap[-1]).rjust(14) + _f(np.mean(ours) if ours else None).rjust(9)
                               for pap, ours in cols], 6, 0), ""]
    res = {m: r for m, r in t.kt_results().items() if m in PAPER["table4"]}  # the paper's five columns
    lines += ["Raw Pro deviations: Pos (m) / Ori (rad) per trajectory, paper | ours:",
              _row("Num", [m + " (paper | ours)" for m in res], 6, 30)]
    for j in range(15):
        cells = []
        for m, r in zip(("AC", "A", "C", "S", "T"), res.values()):
            o = r[j] if r is not None and j < len(r) else None
            ours = "-" if o is None else f"{o['pos_dev_m']:.4f}/{o['ori_dev_rad']:.4f}"
            cells.append(f"{paper[m + '-pos'][j]:.4f}/{paper[m + '-ori'][j]:.4f}".rjust(15) + ours.rjust(15))
        lines.append(_row(j + 1, cells, 6, 0))
    lines.append("Real-robot columns are not reproduced (no robot); --table 3 has DR-simulation stand-ins.")
    return t.footer(lines)


TABLES = {"1": table1, "2": table2, "3": table3, "4": table4, "raw": table_raw}


# == Figures: learning curves from progress.csv ==============================================
def _column(cols, name, path):
    if name not in cols:
        raise UsageError(f"{path} has no column {name}; rerun it with the current train.py.")
    return cols[name]


def _plot(panels, path, per_row=3):
    """Panels (title, x label, y label, {label: (x, y, n seeds[, trend line])}), `per_row` side by side,
    to PNG; a curve with a trend line draws it solid over its raw data faded (Figure 2's caption)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = min(per_row, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (title, xlabel, ylabel, curves) in zip(axes.flat, panels):
        for label, (x, y, n, *smooth) in curves.items():
            line, = ax.plot(x, smooth[0] if smooth else y, label=f"{label} ({n} seed{'s' if n > 1 else ''})")
            if smooth:
                ax.plot(x, y, color=line.get_color(), alpha=0.25, lw=0.8)
        ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
        if curves:
            ax.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def figure(t: Tables, which, out_dir="figures"):
    """Figure 2 (success vs env steps, six variants), 'dr' (DR vs no DR), 'kt' (three Pro panels).
    Each curve is the mean over the seeds present, cut to the shortest run; 2 and dr as Figure 2's
    caption: x in env steps per agent (1 day: about 1.7 M), raw data faded under a trend line."""
    if which not in FIGURES:
        raise UsageError(f"--figure {which}: choose {', '.join(FIGURES)}.")
    name, headline, outcome, panel_specs, presets, seeds = FIGURES[which]
    kt = which == "kt"  # Figure 2 and dr: x per agent and trend lines; kt: x in epochs, raw curves, verdicts
    if kt:
        t.teacher()  # the KT runs need the teacher (listed or trained first)
    found = {label: [p for p in (t.need(preset, seed, "progress.csv") for seed in seeds) if p is not None]
             for label, preset in presets.items()}
    runs = {label: paths for label, paths in found.items() if paths}  # a variant with no run is not drawn
    progress = {p: read_progress(p) for paths in runs.values() for p in paths}
    for cols in progress.values():  # panel (d): the error in degrees (progress.csv logs radians)
        if "ori_error" in cols:
            cols["ori_error_deg"] = np.degrees(cols["ori_error"])
    lines, panels = [headline, "Paper: " + outcome, "Ours:"], []
    xlabel = "epoch (79,200 env steps with 8 agents)" if kt else "environment steps per agent"
    for title, ylabel, column, fmt in panel_specs:
        curves = {}
        for label, paths in runs.items():
            n = min(len(_column(progress[p], "env_steps", p)) for p in paths)
            y = np.mean([_column(progress[p], column, p)[:n] for p in paths], axis=0)
            x = progress[paths[0]]["epoch" if kt else "env_steps"][:n]
            curves[label] = (x, y, len(paths)) if kt else \
                (x / run_agents(paths[0].parent), y, len(paths), trend(x, y))
        panels.append((title, xlabel, ylabel, curves))
        lines += [f" {title}:"] if len(panel_specs) > 1 else []
        lines += [f"  {label:<48} final {fmt.format(c[1][-1])} at {'epoch ' * kt}{c[0][-1]:,.0f}"
                  + (f" per agent (trend {c[3][-1]:.3f})" if c[3:] else "") for label, c in curves.items()]
    if kt:
        cols = {label: progress[paths[0]] for label, paths in runs.items()}
        lines += kt_verdicts(cols) + kt_orientation(t, cols)
    path = Path(out_dir) / f"{name}{'-quick' if t.quick else ''}.png"
    _plot(panels, path, per_row=2 if kt else 3)
    return t.footer(lines + [f"wrote {path}"])


KT_WINDOW = 10  # epochs: the paper's KT claims are judged on the first and the last 10 epochs
KT_SE = 2.0  # a claim "A above B" holds when the gap of the window means exceeds this many standard errors


def _gap(a, b):
    """Mean and standard error of a - b, paired element by element: by epoch over the same window
    (runs of one seed draw the same test goals at an epoch, so their curves rise and fall together)
    or by episode (--paired); the pairing removes the goals' share of the spread."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return float(np.nanmean(d)), float(np.nanstd(d, ddof=1) / np.sqrt(np.sum(np.isfinite(d))))


def _verdict(d, se):
    """'holds' if the gap d exceeds KT_SE standard errors, 'does not hold' if -d does, else 'within noise'."""
    return "holds" if d > KT_SE * se else "does not hold" if -d > KT_SE * se else "within noise"


def _above(a, others):
    """'holds' if a is above every one of others by more than KT_SE standard errors, 'does not hold'
    if one of them is above a by that much, else 'within noise'."""
    verdicts = [_verdict(*_gap(a, b)) for b in others]
    if all(v == "holds" for v in verdicts):
        return "holds"
    return "does not hold" if "does not hold" in verdicts else "within noise"


def kt_verdicts(cols):
    """The paper's four KT claims, each 'holds' / 'does not hold' / 'within noise' (the gap is under
    KT_SE standard errors, paired by epoch), with the numbers it was judged on: means over the first
    / last KT_WINDOW of the epochs all four runs have (a longer run is cut to the common epochs) of
    the test episodes' xy success and rewards (reward_pos = r_xy + r_z, reward_ori = r_ori,
    reward_pose = both, per 90-step episode); orientation on the mean orientation error in degrees
    (ori_error_deg; r_ori is -89 to -90 of -90 for every run, too coarse to rank them)."""
    missing = [m for m in TABLE4_METHODS if m not in cols]
    if missing:
        return [" Verdicts on the paper's claims: need all four runs (missing: " + ", ".join(missing) + ")."]
    n = min(len(_column(cols[k], "reward_pose", k)) for k in TABLE4_METHODS)  # the common epochs

    def w(column, part):
        window = slice(None, min(KT_WINDOW, n)) if part == "first" else slice(max(0, n - KT_WINDOW), n)
        return {k: np.asarray(_column(cols[k], column, k), float)[window] for k in TABLE4_METHODS}

    def others(vals, k):
        return [v for j, v in vals.items() if j != k]

    def claim(text, verdict, numbers):
        return f"  {verdict:13s} {text}: {numbers}"

    def means(vals, fmt="{:,.1f}"):
        return ", ".join(f"{k} {fmt.format(np.nanmean(v))}" for k, v in vals.items())

    pose, pos, ori, xy = w("reward_pose", "last"), w("reward_pos", "first"), w("reward_ori", "last"), \
        w("xy_success", "first")
    ori_deg = w("ori_error_deg", "last")
    ori_low = {k: -v for k, v in ori_deg.items()}
    scratch_xy = float(np.nanmean(w("xy_success", "last")["SCRATCH"]))
    lowest = {k: -v for k, v in pose.items()}
    fails = _above(lowest["SCRATCH"], others(lowest, "SCRATCH"))
    fails = fails if scratch_xy < 0.05 else "does not hold"
    return [f" Verdicts on the paper's claims (means over the first / last {KT_WINDOW} of the {n} epochs "
            f"all four runs have; 'within noise': a gap under {KT_SE:g} standard errors, paired by epoch):",
            claim("SCRATCH completely fails (lowest last pose reward, last xy success < 0.05)", fails,
                  f"last pose reward {means(pose)}; SCRATCH last xy success {scratch_xy:.2f}"),
            claim("ACTOR-CRITIC reaches positions from the beginning (highest first position reward)",
                  _above(pos["ACTOR-CRITIC"], others(pos, "ACTOR-CRITIC")),
                  f"first position reward {means(pos)}; first xy success {means(xy, '{:.2f}')}"),
            claim("ACTOR-CRITIC learns orientation best (lowest last orientation error)",
                  _above(ori_low["ACTOR-CRITIC"], others(ori_low, "ACTOR-CRITIC")),
                  f"last orientation error {means(ori_deg)} deg; last r_ori {means(ori, '{:,.2f}')}"),
            claim("COLLECT beats SCRATCH (last pose reward)", _above(pose["COLLECT"], [pose["SCRATCH"]]),
                  f"last pose reward {means({k: pose[k] for k in ('COLLECT', 'SCRATCH')})}"),
            claim("ACTOR is the worst KT scheme (last pose reward below ACTOR-CRITIC's and COLLECT's)",
                  _above(lowest["ACTOR"], [lowest["ACTOR-CRITIC"], lowest["COLLECT"]]),
                  f"last pose reward {means({k: pose[k] for k in ('ACTOR', 'ACTOR-CRITIC', 'COLLECT')})}")]


def kt_orientation(t: Tables, cols):
    """ACTOR-CRITIC against COLLECT on orientation, beyond the four runs' common epochs: the test
    episodes' orientation error (deg) over the epochs both have (first / last KT_WINDOW, COLLECT
    minus ACTOR-CRITIC paired by epoch); dev_angle on the 15 RRC trajectories at each kept epoch N
    both sitting files exist for (eval-eN-official.json, COLLECT minus ACTOR-CRITIC paired by
    trajectory; its tilt part too where both hold it); and each run's orientation trend (ori_trend)."""
    trends = ["  " + ori_trend_line(k, c) for k, c in cols.items() if "ori_error" in c]
    if "ACTOR-CRITIC" not in cols or "COLLECT" not in cols:
        return [" Orientation, ACTOR-CRITIC vs COLLECT: needs both runs."] + trends
    lines = [" Orientation, ACTOR-CRITIC vs COLLECT ('holds': ACTOR-CRITIC lower by more than "
             f"{KT_SE:g} SE, paired):"]
    ac, co = (np.asarray(_column(cols[k], "ori_error_deg", k), float) for k in ("ACTOR-CRITIC", "COLLECT"))
    n = min(len(ac), len(co))
    for part, window in (("first", slice(0, min(KT_WINDOW, n))), ("last", slice(max(0, n - KT_WINDOW), n))):
        d, se = _gap(co[window], ac[window])
        lines.append(f"  {_verdict(d, se):13s} test episodes, {part} {KT_WINDOW} of the {n} common epochs: "
                     f"COLLECT minus ACTOR-CRITIC {d:+.1f} +- {se:.1f} deg (ACTOR-CRITIC "
                     f"{np.mean(ac[window]):.1f})")
    folders = {k: t.folder(TABLE4_METHODS[k], KT_SEED) for k in ("ACTOR-CRITIC", "COLLECT")}
    kept = sorted(int(m[1]) for f in folders["COLLECT"].glob("eval-e*-official.json")
                  if (m := re.fullmatch(r"eval-e(\d+)-official", f.stem))
                  and (folders["ACTOR-CRITIC"] / f.name).is_file())
    for epoch in kept:
        a, b = (json.loads((folders[k] / f"eval-e{epoch}-official.json").read_text())
                for k in ("ACTOR-CRITIC", "COLLECT"))
        _same_episodes("ACTOR-CRITIC", a, "COLLECT", b)
        for key in ("ori_dev_deg", "tilt_dev_deg"):
            if _all_have(a["episodes"] + b["episodes"], key):
                d, se = _gap([e[key] for e in b["episodes"]], [e[key] for e in a["episodes"]])
                lines.append(f"  {_verdict(d, se):13s} 15 RRC trajectories at epoch {epoch}: {key} COLLECT "
                             f"minus ACTOR-CRITIC {d:+.1f} +- {se:.1f} deg")
    return lines + trends


CURVE_COLUMNS = ("success_rate", "xy_success", "test_score", "xy_error", "pos_error", "ori_error")
"""--curve RUN: the progress.csv columns drawn for a position-task run (where logged)."""
PRO_CURVE_COLUMNS = ("success_rate", "pos_success", "ori_success", "xy_success", "reward_pos", "reward_ori",
                     "reward_pose", "ori_error", "tilt_error", "lifted_last", "q_mean", "critic_loss")
"""--curve RUN of a Pro run (one that logs reward_ori): pose, position and orientation success, the
three test rewards (the KT figure's panels), orientation error, lifting and the critic's scale."""


def learning_curve(run, out=None):
    """One run's learning curves (CURVE_COLUMNS, or PRO_CURVE_COLUMNS, where logged) vs env steps,
    drawn from its progress.csv into `out` (default <run>/learning_curve.png)."""
    path = Path(run) / "progress.csv"
    if not path.is_file():
        raise UsageError(f"{path} does not exist; pass a run folder written by train.py "
                         "(e.g. runs/position-s123).")
    cols = read_progress(path)
    x = _column(cols, "env_steps", path)
    panels = [(f"{c} vs experience", "environment steps (all workers)", c, {Path(run).name: (x, cols[c], 1)})
              for c in (PRO_CURVE_COLUMNS if "reward_ori" in cols else CURVE_COLUMNS)
              if c in cols and np.isfinite(cols[c]).any()]
    out = Path(out) if out else Path(run) / "learning_curve.png"
    _plot(panels, out)
    lines = [ori_trend_line(Path(run).name, cols)] if "reward_ori" in cols and "ori_error" in cols else []
    return "\n".join(lines + [f"wrote {out} ({len(x)} epochs, {x[-1]:,.0f} env steps)"])


TREND_STEPS = 500_000  # env steps in all: the window of the trend lines of compare_curves
COMPARE_COLUMNS = ("success_rate", "xy_success", "airborne_last", "test_score")  # compare_curves' rows


def run_agents(run):
    """The agents of a run (config.json: --agents, or one per worker for runs made before it)."""
    cfg = json.loads((Path(run) / "config.json").read_text())
    return int(cfg.get("agents") or cfg.get("workers") or 1)


ORI_TREND_EPOCHS = 50  # --curve / --figure kt: the orientation-error trend is fitted over the last 50 epochs
ORI_TARGET_DEG = PAPER["table4"]["ACTOR-CRITIC"][1]  # the paper's ACTOR-CRITIC dev_angle (75.8 deg)


def ori_trend(cols, window=ORI_TREND_EPOCHS, target=ORI_TARGET_DEG):
    """Least-squares line y = a + b e through the test episodes' mean orientation error (progress.csv
    ori_error, in degrees) over the last `window` epochs e: slope 10 b (deg per 10 epochs) +- its SE,
    sqrt(s^2 / sum (e - mean e)^2) with s^2 = sum of squared residuals / (n - 2), and the epoch at
    which the line reaches `target` ((target - a) / b; None unless the slope is negative). Returns
    None with fewer than 3 epochs."""
    e = np.asarray(cols["epoch"], float)[-window:]
    y = np.degrees(np.asarray(cols["ori_error"], float))[-window:]
    if len(e) < 3:
        return None
    b, a = np.polyfit(e, y, 1)
    s2 = np.sum((y - (a + b * e)) ** 2) / (len(e) - 2)
    se = math.sqrt(s2 / np.sum((e - e.mean()) ** 2))
    return {"first": int(e[0]), "last": int(e[-1]), "slope": 10 * b, "se": 10 * se,
            "fit_last": a + b * e[-1], "reach_epoch": (target - a) / b if b < 0 else None}


def ori_trend_line(name, cols):
    """One line of ori_trend's numbers for the run `name`, saying plainly when the slope is flat."""
    tr = ori_trend(cols)
    if tr is None:
        return f"{name}: fewer than 3 epochs, no orientation trend"
    flat = " (flat: within 1 SE of zero or rising)" if tr["slope"] > -tr["se"] else ""
    reach = (f"; the line reaches {ORI_TARGET_DEG} deg at epoch {tr['reach_epoch']:,.0f}" if tr["reach_epoch"]
             else f"; the line never reaches {ORI_TARGET_DEG} deg")
    return (f"{name}: orientation error over epochs {tr['first']}-{tr['last']}: slope {tr['slope']:+.2f} +- "
            f"{tr['se']:.2f} deg per 10 epochs{flat}, fit {tr['fit_last']:.1f} deg at epoch {tr['last']}"
            + reach)


def trend(x, y, window=TREND_STEPS):
    """Trend line as Figure 2 draws one over the raw data: mean of the points within +-window/2."""
    use = (np.abs(x[:, None] - x[None, :]) <= window / 2) & np.isfinite(y)[None, :]  # [point, neighbour]
    n = use.sum(1)
    return np.where(n > 0, (use * np.nan_to_num(y)[None, :]).sum(1) / np.maximum(n, 1), np.nan)


def compare_curves(runs, out):
    """Several runs' Figure 2 measures side by side: per column of COMPARE_COLUMNS a row of two
    panels, x = env steps in all and x = env steps per agent; raw data faded, trend line solid."""
    data = {}
    for run in runs:
        path = Path(run) / "progress.csv"
        if not path.is_file() or not (Path(run) / "config.json").is_file():
            raise UsageError(f"{run} has no progress.csv and config.json; pass run folders written by "
                             "train.py (e.g. runs/position-s123).")
        data[Path(run).name] = (read_progress(path), run_agents(run))
    columns = [c for c in COMPARE_COLUMNS if all(c in cols for cols, _ in data.values())]
    panels, lines = [], []
    for column in columns:
        both = ({}, {})  # the curves of its two panels: x in all, x per agent
        for name, (cols, agents) in data.items():
            x, y = cols["env_steps"], cols[column]
            smooth = trend(x, y)
            for curves, scale in zip(both, (1, agents)):
                curves[f"{name}, {agents} agents"] = (x / scale, y, 1, smooth)
            lines.append(f"{name}: {column} trend {smooth[-1]:.3f} at {x[-1]:,.0f} env steps "
                         f"({x[-1] / agents:,.0f} per agent)")
        panels += [(f"{column} vs env steps {what}", f"environment steps {what}", column, curves)
                   for what, curves in zip(("in all", "per agent"), both)]
    _plot(panels, out, per_row=2)
    return "\n".join(lines + [f"wrote {out}"])


PAIRED_KEYS = ("success", "xy_success", "airborne_last", "lifted_last", "xy_error", "score", "pos_success",
               "ori_success", "ori_error_deg", "tilt_error_deg", "yaw_error_deg", "pos_dev_m", "ori_dev_deg",
               "tilt_dev_deg", "yaw_dev_deg")
"""--paired: what two evaluations of the same episodes are compared on (where both files hold it)."""
LOWER_IS_BETTER = ("xy_error", "ori_error_deg", "tilt_error_deg", "yaw_error_deg", "pos_dev_m", "ori_dev_deg",
                   "tilt_dev_deg", "yaw_dev_deg")
PAIRED_SAME = ("task", "protocol", "start", "seed", "physics", "simulation", "simulator_steps_per_episode")
"""--paired: what must agree for two --json files to hold the same episodes."""


def paired(a_spec, b_spec):
    """B minus A over the same episodes: for each PAIRED_KEYS measure the mean +- SE of the
    per-episode differences d_i = b_i - a_i (_gap: SE = sd(d) / sqrt(n)), the gap in SE, and on how many
    episodes B is better (lower is better for LOWER_IS_BETTER). Both files are `--json` output of one
    protocol, task, seed and physics (RRC files: the same goal trajectories too). A side may list
    several files of one policy joined by commas (e.g. the seed-0 and seed-1 screens): the i-th file
    of A is paired with the i-th of B and their episodes are pooled."""
    sides = [_paired_side(spec) for spec in (a_spec, b_spec)]
    if len(sides[0]) != len(sides[1]):
        raise UsageError(f"{a_spec} lists {len(sides[0])} files and {b_spec} {len(sides[1])}; list as many "
                         "on each side, the i-th of A holding the same episodes as the i-th of B.")
    for (a_path, a), (b_path, b) in zip(*sides):
        _same_episodes(a_path, a, b_path, b)
    a_eps = [e for _, doc in sides[0] for e in doc["episodes"]]
    b_eps = [e for _, doc in sides[1] for e in doc["episodes"]]
    n = len(a_eps)
    if n < 2:
        raise UsageError(f"{a_spec} and {b_spec} hold {n} episode each, and a paired SE needs at least 2; "
                         "evaluate both with --episodes 2 or more.")
    a = sides[0][0][1]
    seeds = ("seeds " if len(sides[0]) > 1 else "seed ") + ", ".join(str(doc["seed"]) for _, doc in sides[0])
    how = f"{a.get('protocol', 'rrc')} protocol, {a['physics']} physics, {seeds}"
    lines = [f"{side} {spec}: {_named(docs[0][1])}" for side, spec, docs in (("A", a_spec, sides[0]),
                                                                             ("B", b_spec, sides[1]))]
    lines.append(f"B minus A, paired over the same {n} episodes ({how}): mean +- SE")
    for k in PAIRED_KEYS:
        if k not in a_eps[0] or k not in b_eps[0]:
            continue
        d = np.array([y[k] - x[k] for x, y in zip(a_eps, b_eps)], dtype=float)
        mean, se = _gap(d, 0.0)
        better = int(np.sum(-d > 0 if k in LOWER_IS_BETTER else d > 0))
        gap = f"{mean / se:+.1f} SE" if se > 0 else "no spread"
        lines.append(f"  {k:14s} {mean:+12.4f} +- {se:.4f}  ({gap}; B better on {better} of {n}, "
                     f"worse on {int(np.sum(d != 0)) - better})")
    return "\n".join(lines)


def _paired_side(spec):
    """--paired: the (path, doc) of each comma-joined file of one side, all of one policy."""
    docs = []
    for path in spec.split(","):
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError):
            doc = None
        if not isinstance(doc, dict) or not doc.get("episodes"):
            raise UsageError(f"{path} is not a readable evaluation; pass files written by "
                             "`evaluate.py ... --json FILE`.")
        docs.append((path, doc))
    if len({_named(doc) for _, doc in docs}) > 1:
        raise UsageError(f"the files of {spec} evaluate different policies; pool only one policy's files "
                         "on a side.")
    return docs


def _same_episodes(a_path, a, b_path, b):
    """--paired: refuse two files whose episodes are not the same (PAIRED_SAME, starts, trajectories)."""
    differ = [k for k in PAIRED_SAME if a.get(k) != b.get(k)]
    if len(a["episodes"]) != len(b["episodes"]):
        differ.append("number of episodes")
    for key, what in (("trajectory", "goal trajectories"), ("start", "cube starts")):
        if any(x.get(key) != y.get(key) for x, y in zip(a["episodes"], b["episodes"])
               if key in x and key in y):  # train-protocol files before 2026-12-21 recorded neither
            differ.append(what)
    if differ:
        raise UsageError(f"{a_path} and {b_path} differ in {', '.join(differ)}, so their episodes are not "
                         "the same; evaluate both with the same --protocol, --task, --seed, --physics and "
                         "--episodes.")


def _named(doc):
    """What an evaluation file evaluated: its policy_id (path, sha256, epoch, env steps) or policy."""
    i = doc.get("policy_id") or {}
    if "sha256" not in i:
        return f"{i.get('policy') or doc.get('policy')} (no sha256 recorded)"
    return (f"{i['path']} (sha256 {i['sha256'][:16]}, epoch {i.get('epoch')}, "
            f"{i.get('env_steps') or 0:,} env steps)")


def _segment_records(path):
    """--segments: the RRC evaluation file at `path` and its episodes' by_segment records."""
    (_, doc), = _paired_side(path)
    if doc.get("protocol", "rrc") != "rrc" or not all("by_segment" in e for e in doc["episodes"]):
        raise UsageError(f"{path} holds no goal-segment records (a --protocol train file, or written before "
                         "they were recorded); write one with `evaluate.py CKPT --json FILE`.")
    if len({len(e["by_segment"]) for e in doc["episodes"]}) > 1:
        raise UsageError(f"the episodes of {path} have different numbers of goal segments (some ended "
                         "early); --segments needs full episodes.")
    return doc, [e["by_segment"] for e in doc["episodes"]]


def _segment_measures(records):
    """{measure: array (episodes, segments)} of one file: dev_dis, dev_angle, within radius / threshold,
    and the RRC 2020 level-4 score split into its position part -sum_t c^t / 2 and its orientation part
    -sum_t angle^t / (2 pi) (the split of env.py's rrc2020_score; Pro files only), else the score.
    Files with the tilt split (tilt_split) also give dev_tilt (deg) and tilt_points, the orientation
    points lost to tilt alone, -sum_t tilt^t / (2 pi); ori_points - tilt_points is lost to yaw."""
    def col(key):
        return np.array([[seg[key] for seg in episode] for episode in records], dtype=float)
    if "ori_dev_deg" not in records[0][0]:
        return {"reached": col("reached"), "score": col("score")}
    def points(key):
        return -np.radians(col(key)) * col("sim_steps") / (2 * np.pi)
    ori_points = points("ori_dev_deg")
    out = {"dev_dis": col("pos_dev_m"), "dev_angle": col("ori_dev_deg"), "reached": col("reached"),
           "oriented": col("oriented"), "pos_points": col("rrc2020_score") - ori_points,
           "ori_points": ori_points}
    if all("tilt_dev_deg" in seg for episode in records for seg in episode):
        out.update(dev_tilt=col("tilt_dev_deg"), tilt_points=points("tilt_dev_deg"))
    return out


SEGMENT_FORMATS = {"dev_dis": "{:.4f}", "dev_angle": "{:.1f}", "reached": "{:.2f}", "oriented": "{:.2f}",
                   "pos_points": "{:,.0f}", "ori_points": "{:,.0f}", "score": "{:,.0f}", "dev_tilt": "{:.1f}",
                   "tilt_points": "{:,.0f}"}
"""--segments: the columns and how their means print (reached / oriented: a share of the episodes;
one file's table counts them instead)."""
SEGMENT_COUNTS = ("reached", "oriented")
SEGMENT_TOTALS = ("pos_points", "ori_points", "score", "tilt_points")  # --segments: also summed per episode


def segments(a_path, b_path=None):
    """Where a policy loses its points, goal segment by goal segment: segment i is goal g_i of the
    RRC trajectory, held from t_i to t_{i+1}. For each, over the file's episodes: the mean goal height,
    the segment's own dev_dis (m) and dev_angle (deg) (its Table 4 means), in how many episodes it ends
    within the success radius (reached) and the orientation threshold (oriented), and the mean RRC
    2020 level-4 points it loses to position and to orientation (_segment_measures; position files:
    reached and the RRC 2021 score). With B: B minus A per segment, paired over the same episodes."""
    a, rec_a = _segment_records(a_path)
    m_a, z = _segment_measures(rec_a), np.array([[s["goal_z"] for s in e] for e in rec_a])
    t0 = np.cumsum([0] + [s["sim_steps"] for s in rec_a[0]])[:-1]
    keys, n = list(m_a), len(rec_a)
    head = f"{'seg':>3} {'t_start':>8} {'goal z (cm)':>11} " + " ".join(f"{k:>11}" for k in keys)
    lines = [f"Goal segments of {a_path}: {_named(a)}, {n} episodes; reached / oriented: episodes out of "
             f"{n}, the others: means", head]
    for i in range(len(t0)):
        cells = [f"{m_a[k][:, i].sum():.0f}" if k in SEGMENT_COUNTS else SEGMENT_FORMATS[k].format(
            m_a[k][:, i].mean()) for k in keys]
        lines.append(f"{i:>3} {t0[i]:>8,} {100 * z[:, i].mean():>11.1f} "
                     + " ".join(f"{c:>11}" for c in cells))
    totals = [SEGMENT_FORMATS[k].format(m_a[k].sum(axis=1).mean()) if k in SEGMENT_TOTALS else ""
              for k in keys]
    lines.append(f"{'all':>3} {'':>8} {'':>11} " + " ".join(f"{c:>11}" for c in totals))
    if b_path is None:
        return "\n".join(lines)
    b, rec_b = _segment_records(b_path)
    _same_episodes(a_path, a, b_path, b)
    m_b = _segment_measures(rec_b)
    if ("dev_dis" in m_a) != ("dev_dis" in m_b) or m_a[keys[0]].shape != m_b[keys[0]].shape:
        raise UsageError(f"{a_path} and {b_path} hold different goal segments; pair files of one task.")
    keys = [k for k in keys if k in m_b]  # a file written before the tilt split pairs without it
    lines += ["", f"B {b_path}: {_named(b)}",
              "B minus A per segment, paired over the same episodes: mean +- SE",
              f"{'seg':>3} " + " ".join(f"{k:>21}" for k in keys)]
    for i in [*range(len(t0)), None]:  # None: the whole episode (sums over its segments)
        cells = [_segment_diff(m_a[k], m_b[k], i, SEGMENT_FORMATS[k])
                 if i is not None or k in SEGMENT_TOTALS else "" for k in keys]
        lines.append(f"{'all' if i is None else i:>3} " + " ".join(f"{c:>21}" for c in cells))
    return "\n".join(lines)


def _segment_diff(a, b, i, fmt):
    """--segments A B: 'mean +- SE' of b - a over the episodes at segment i (None: the episode sums)."""
    mean, se = _gap(b.sum(axis=1), a.sum(axis=1)) if i is None else _gap(b[:, i], a[:, i])
    return f"{fmt.format(mean)} +- {fmt.format(se)}"


# == Same behaviour, fast vs official physics (evaluate.py --compare-physics) =================

COMPARE_POLICIES = ("random", "push")
COMPARE_STEPS = 30  # agent steps per --compare-physics episode
PUSH_GAIN = 10.0  # N per m: the scripted push pulls every fingertip toward the cube centre
PUSH_NOISE = 0.05  # Nm, sd of the Gaussian noise added to the push torques
COMPARE_METRICS = ("cube_displacement", "contact_share", "tip_cube_distance", "tip_z", "tip_r")
SEED_B_OFFSET = 100_000  # official physics on seeds B = seed + SEED_B_OFFSET + i: its own spread


def _push_action(e, rng):
    """Jacobian-transpose push: tau = sum_i J_i(q)^T k (c - tip_i) + noise, clipped to the action space
    (J_i: linear Jacobian of fingertip i, pybullet calculateJacobian; c: the true cube centre)."""
    cid, fid = e._cid, e._fid
    q, zeros = e._q.tolist(), [0.0] * 9
    centre = e.cube_state()[0]
    tau = rng.normal(0.0, PUSH_NOISE, 9)
    for link, tip in zip(env.TIP_LINKS, _tip_positions(e)):
        jac = np.array(pybullet.calculateJacobian(fid, link, [0, 0, 0], q, zeros, zeros,
                                                  physicsClientId=cid)[0])
        tau += jac.T @ (PUSH_GAIN * (centre - tip))
    return np.clip(tau, -env.ACTION_MAX, env.ACTION_MAX).astype(np.float32)


def _tip_positions(e):
    return np.array([pybullet.getLinkState(e._fid, link, physicsClientId=e._cid)[4]
                     for link in env.TIP_LINKS])


def _compare_episode(e, seed, policy, steps, actions=None):
    """One episode from the noisy training start of `seed`; returns (actions, metrics). Metrics:
    cube displacement (m, start to end), share of agent steps ending with a finger-cube contact,
    and the fingertips' mean distance to the cube centre, height and radius (m)."""
    e.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = e.cube_state()[0]
    used, contact, tips, dist = [], [], [], []
    for k in range(steps):
        if actions is not None:
            a = actions[k]
        elif policy == "random":
            a = rng.uniform(-env.ACTION_MAX, env.ACTION_MAX, 9).astype(np.float32)
        else:
            a = _push_action(e, rng)
        e.step(a)
        used.append(a)
        tip = _tip_positions(e)
        tips.append(tip)
        dist.append(np.linalg.norm(tip - e.cube_state()[0], axis=1))
        contact.append(bool(pybullet.getContactPoints(bodyA=e._fid, bodyB=e._cube, physicsClientId=e._cid)))
    tips = np.array(tips)
    return np.array(used), {
        "cube_displacement": float(np.linalg.norm(e.cube_state()[0] - start)),
        "contact_share": float(np.mean(contact)),
        "tip_cube_distance": float(np.mean(dist)),
        "tip_z": float(np.mean(tips[..., 2])),
        "tip_r": float(np.mean(np.hypot(tips[..., 0], tips[..., 1]))),
    }


def _summary(values):
    v = np.asarray(values, dtype=np.float64)
    q10, q50, q90 = np.quantile(v, [0.1, 0.5, 0.9])
    return {"mean": round(float(v.mean()), 5), "sd": round(float(v.std(ddof=1)), 5),
            "q10": round(float(q10), 5), "q50": round(float(q50), 5), "q90": round(float(q90), 5)}


def _compare_metric(official, fast, official_b):
    """One metric's summaries on official (seeds A), fast and official (seeds B) and the two
    comparisons with official(A): difference of the means and Kolmogorov-Smirnov p-value."""
    res = {"official": _summary(official), "fast": _summary(fast), "official_seed_b": _summary(official_b)}
    res["mean_diff_fast_vs_official"] = round(float(fast.mean() - official.mean()), 5)
    res["mean_diff_seed_b_vs_official"] = round(float(official_b.mean() - official.mean()), 5)
    res["ks_p_fast_vs_official"] = round(float(stats.ks_2samp(fast, official).pvalue), 4)
    res["ks_p_seed_b_vs_official"] = round(float(stats.ks_2samp(official_b, official).pvalue), 4)
    return res


def compare_physics(episodes=100, steps=COMPARE_STEPS, seed=0, policies=COMPARE_POLICIES):
    """Distributions of per-episode behaviour on "fast" vs "official" physics, identical actions.

    Per policy: the official physics on seeds A = seed + i (the push is closed loop; its actions are
    recorded there), the same action sequences and starts replayed on "fast", and the official
    physics on seeds B = seed + SEED_B_OFFSET + i: the official-vs-official spread between two seeds.
    For each metric: mean, sd, 10/50/90 % quantiles, the mean difference fast - official(A) beside
    official(B) - official(A), and two-sample Kolmogorov-Smirnov p-values of both comparisons.
    """
    out = {"episodes": episodes, "steps": steps, "seed": seed}
    envs = {ph: env.make("position", episode_steps=steps, physics=ph) for ph in env.PHYSICS_CHOICES}
    for policy in policies:
        runs = {"official": [], "fast": [], "official_seed_b": []}
        for i in range(episodes):
            acts, m = _compare_episode(envs["official"], seed + i, policy, steps)
            runs["official"].append(m)
            runs["fast"].append(_compare_episode(envs["fast"], seed + i, policy, steps, acts)[1])
            seed_b = seed + SEED_B_OFFSET + i
            runs["official_seed_b"].append(_compare_episode(envs["official"], seed_b, policy, steps)[1])
        out[policy] = {metric: _compare_metric(*(np.array([m[metric] for m in v]) for v in runs.values()))
                       for metric in COMPARE_METRICS}
    for e in envs.values():
        e.close()
    return out


# == Command line ============================================================================
def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description="RRC 2021 evaluation of a policy, and one command per paper table/figure.",
        epilog="With no CKPT: evaluates pretrained/position.pt on 1 trajectory and writes a short video.")
    add = p.add_argument
    add("ckpt", nargs="?", help="checkpoint.pt written by train.py")
    add("--policy", choices=("zero", "random", "scripted"), help="evaluate a baseline instead of a "
        "checkpoint (scripted: kt.ScriptedTeacher, the lift-and-carry controller; position task only)")
    for f in fields(EvalSettings):
        kind = {"action": "store_true"} if f.type == "bool" else {"type": int if "int" in f.type else str,
                                                                  "choices": CHOICES.get(f.name)}
        add("--" + f.name.replace("_", "-"), default=f.default, help=f.metadata["help"], **kind)
    add("--json", help="write every episode (goal trajectory, score, deviations) to this file")
    add("--video", help="record an episode (env.render) to FILE.gif / .mp4, or FILE.png: 4 frames to its end")
    add("--video-seconds", type=float, default=10, help="seconds of that episode to record (10; 120: all)")
    add("--video-episode", type=int, default=1, help="which episode --video records, from 1 (default 1)")
    add("--position-goal-only", action="store_true",
        help="allow a position policy on --task pro, fed the goal's xyz only (Table 4 TEACHER)")
    add("--table", choices=tuple(TABLES), help="print a paper table beside ours")
    add("--figure", choices=tuple(FIGURES), help="draw a paper figure (PNG) from progress.csv")
    add("--curve", metavar="RUN", nargs="+", help="draw one run's learning curves (PNG) from its "
        "progress.csv; several runs: their Figure 2 measures side by side (OUT_DIR/curve-RUN1-vs-RUN2.png)")
    add("--paired", metavar=("A.json", "B.json"), nargs=2, help="B minus A over the same episodes "
        "(two --json files of one protocol, seed and physics; A1.json,A2.json pools several): mean +- SE")
    add("--segments", metavar="A.json", nargs="+", help="where an RRC evaluation (a --json file) loses its "
        "points, goal segment by goal segment; with B.json: B minus A per segment, paired")
    add("--compare-physics", action="store_true", help="fast vs official physics: behaviour of a random and "
        f"a scripted push policy on identical actions, --episodes of {COMPARE_STEPS} steps, one JSON line")
    add("--runs-dir", default="runs", help="where the runs live (default runs)")
    add("--out-dir", default="figures", help="where figures are written (default figures)")
    add("--quick", action="store_true", help="minutes-scale version (numbers not comparable)")
    add("--train", action="store_true", help="train missing runs with train.py first")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    try:
        if args.paired:
            print(paired(*args.paired))
        elif args.segments:
            if len(args.segments) > 2:
                raise UsageError("--segments takes one file, or two to pair (A.json B.json).")
            print(segments(*args.segments))
        elif args.compare_physics:
            print(json.dumps(compare_physics(args.episodes, seed=args.seed)))
        elif args.curve and len(args.curve) > 1:
            names = "-vs-".join(Path(r).name for r in args.curve)
            print(compare_curves(args.curve, Path(args.out_dir) / f"curve-{names}.png"))
        elif args.curve:
            print(learning_curve(args.curve[0]))
        elif args.table or args.figure:
            t = Tables(args.runs_dir, quick=args.quick, train=args.train, workers=args.workers)
            print(TABLES[args.table](t) if args.table else figure(t, args.figure, args.out_dir))
        else:
            cmd_evaluate(args)
    except UsageError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
