"""Evaluate policies with the RRC 2021 protocol and regenerate the paper's tables and figures.

Paper sections "Train, test, and evaluate" and "Results", appendix "Raw data"; FACTS.md 2.4 and 7.

RRC 2021 protocol (FACTS.md 7.1). One evaluation episode lasts n = 120,000 simulator steps
(2,400 actions of 50 steps at 20 Hz). A goal trajectory [(t_0 = 0, g_0), (30000, g_1), (40000, g_2),
..., (110000, g_9)] is sampled (difficulty 3 for the position task, difficulty-4 poses for Pro); the
goal g(t) active at step t is the last g_i with t_i <= t. The cube starts at (0, 0, 0.0325). The score
is the sum of the official per-step cost over all 1 kHz steps (paper Eq. 1, with d_r = 0.195 m the
arena radius and d_h = 0.1 m the goal-height range):

    s_pos = - sum_{t=0}^{n-1} 1/2 ( ||e_xy^t|| / (2 d_r) + |e_z^t| / d_h ),   e^t = p^t - g(t)

(the caption of the paper's Table 1 prints d_r without the factor 2; the official code and Eq. 1
use 2 d_r). For Pro policies we also report the paper's Table 4 deviations, the means over all n
steps of dev_dis = ||p^t - g_xyz(t)|| (m) and dev_angle = angle(R(q^t)^-1 R(q_g(t))) (deg), and the
RRC 2020 level-4 score  - sum_t 1/2 (pos_cost^t + dev_angle^t / pi)  (DECISIONS.md "Pro score").

The env (``env.make(task, mode="rrc")``) accumulates these per-substep terms into ``info``
(``rrc_score``, ``rrc2020_score``, ``pos_dev``, ``ori_dev`` per agent step); this file sums them,
runs episodes in parallel, and formats the results beside the paper's numbers in ``PAPER``.

Usage (``python evaluate.py --help``):
    python evaluate.py                                  # shipped policy, 1 trajectory + a short video
    python evaluate.py runs/position-seed0/checkpoint.pt --episodes 15 --seed 0 [--dr] [--stuck]
    python evaluate.py --policy zero|random [--task pro]
    python evaluate.py --table 1|2|3|4|raw [--quick] [--train]
    python evaluate.py --figure 2|dr|kt [--quick] [--train]

Run naming convention (train.py's default run name): ``runs/<preset>[-quick]-s<seed>``, each holding
``checkpoint.pt`` (evaluated) and ``progress.csv`` (figures). Table commands cache each run's
evaluation in ``runs/<name>/eval-<sim|dr>-seed<S>-n<N>-k<steps>.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import ddpg

# --------------------------------------------------------------------------------------------
# The paper's numbers (copied from paper.tex; the ONLY place they live).
# Scores are RRC 2021 episode scores (sum over 120,000 steps of -cost); deviations in m and rad
# (Table 4 prints degrees). Table 1 is over 10 episodes, everything else over 15.
# --------------------------------------------------------------------------------------------
SEED_ROBOT_COLUMNS = tuple(f"Seed {seed} {where}" for seed in (0, 123, 200)
                           for where in ("Rob1", "Rob5", "Rob6", "Sim"))
"""Columns of the appendix raw tables B.2 and B.3: three robots and the simulator per seed."""

PAPER = {
    "table1": {  # Table 1 "scores": mean, SD over 10 episodes
        "Simulation": {"Pushing": (-20399, 3799), "Cradling": (-6349, 1039), "Pinching": (-6198, 1840)},
        "Real robot": {"Pushing": (-22137, 3671), "Cradling": (-14207, 2160), "Pinching": (-11489, 3790)},
    },
    "table2": {  # Table 2 "real and sim eval different seeds" (15 trajectories each)
        0: {"Robch1": -12175, "Robch5": -11300, "Robch6": -9913, "Sim": -5447, "Avg": -11129},
        123: {"Robch1": -9308, "Robch5": -8926, "Robch6": -10017, "Sim": -6376, "Avg": -9417},
        200: {"Robch1": -16266, "Robch5": -13120, "Robch6": -15750, "Sim": -7277, "Avg": -15045},
        "average": {"Real robots": (-11864, 3181), "Sim": (-6367, 920)},
    },
    "table3": {  # Table 3 "dr-vs-ndr": (simulation, real robot)
        0: {"Scratch(DR)": (-8808, -16685), "Scratch(NDR)": (-5447, -11129),
            "Scratch(NDR) + Tune(DR)": (-5825, -8922)},
        123: {"Scratch(DR)": (-9873, -15726), "Scratch(NDR)": (-6376, -9417),
              "Scratch(NDR) + Tune(DR)": (-6253, -7030)},
        200: {"Scratch(DR)": (-11779, -15398), "Scratch(NDR)": (-7277, -15045),
              "Scratch(NDR) + Tune(DR)": (-6147, -8535)},
        "average": {"Scratch(DR)": ((-9913, 1866), (-15936, 749)),
                    "Scratch(NDR)": ((-6367, 920), (-11864, 3181)),
                    "Scratch(NDR) + Tune(DR)": ((-6075, 250), (-8162, 1132))},
    },
    "table4": {  # Table 4 "average deviation": (position m, orientation deg)
        "ACTOR-CRITIC": (0.023, 75.8), "ACTOR": (0.066, 98.6), "COLLECT": (0.031, 84.9),
        "SCRATCH": (0.134, 142.2), "TEACHER": (0.024, 126.2),
    },
    # Appendix "Raw data": 15 rows (one per goal trajectory) and the printed "Avg" row.
    "raw_dr": {  # trained with DR from scratch
        "columns": ("Seed 0 Rob1", "Seed 0 Sim", "Seed 123 Rob6", "Seed 123 Sim", "Seed 200 Rob5",
                    "Seed 200 Sim"),
        "rows": (
            (-12115, -8288, -15639, -9200, -10120, -8379),
            (-15167, -9430, -14262, -12781, -16159, -12284),
            (-23378, -8290, -8257, -10560, -21487, -9197),
            (-21338, -10045, -11242, -9759, -23810, -7111),
            (-25971, -7998, -11947, -8762, -10207, -9745),
            (-13497, -8878, -18063, -8536, -12042, -9183),
            (-17905, -9567, -13341, -10685, -12958, -9670),
            (-22253, -9332, -15494, -10022, -15986, -15520),
            (-11608, -7669, -12824, -7113, -18867, -10239),
            (-11805, -8351, -21261, -15298, -17593, -8557),
            (-10500, -8677, -20369, -9053, -16410, -16587),
            (-19996, -9367, -23302, -9123, -18469, -11242),
            (-20676, -8585, -18059, -8727, -11228, -13206),
            (-12666, -7764, -18087, -8337, -10918, -12380),
            (-11413, -9877, -13749, -10143, -14727, -23389),
        ),
        "avg": (-16686, -8808, -15726, -9873, -15399, -11779),
    },
    "raw_ndr": {  # trained from scratch without DR
        "columns": SEED_ROBOT_COLUMNS,
        "rows": (
            (-9970, -11190, -11512, -5635, -8789, -7328, -10030, -6579, -22824, -12436, -11927, -6965),
            (-11412, -9017, -11461, -5029, -8086, -10263, -13828, -6650, -12288, -10107, -19633, -7464),
            (-10746, -12084, -10900, -5175, -11328, -9908, -8270, -7180, -10859, -9501, -17123, -8839),
            (-7572, -15767, -11904, -5570, -9928, -8228, -9110, -6314, -19834, -11469, -15823, -5422),
            (-10883, -10430, -13682, -5430, -13106, -8263, -10662, -5746, -13174, -17859, -9643, -7505),
            (-7896, -11427, -10371, -5895, -11644, -10245, -6619, -5932, -18568, -14007, -17594, -7324),
            (-7942, -14505, -14028, -4977, -6447, -11307, -12355, -6106, -12754, -10631, -11542, -6473),
            (-8461, -11135, -13604, -5698, -9180, -7481, -11375, -6551, -21177, -11721, -14255, -6009),
            (-6441, -12871, -9460, -4921, -10841, -6781, -7524, -6560, -12986, -11987, -15043, -7716),
            (-11466, -11620, -10030, -5702, -4951, -8415, -10385, -6257, -10326, -12408, -17208, -8291),
            (-9513, -5192, -15004, -5259, -9020, -8248, -7751, -6055, -18069, -11129, -19162, -7405),
            (-11928, -10046, -11051, -6016, -6250, -9530, -11040, -6722, -19168, -19332, -18368, -6590),
            (-14798, -11213, -12311, -5027, -8987, -10205, -11442, -7148, -15011, -15671, -15546, -8015),
            (-10501, -12419, -16049, -5531, -8834, -9002, -9852, -6101, -23270, -17366, -19554, -6483),
            (-9178, -10589, -11256, -5847, -12243, -8691, -16036, -5732, -13678, -11187, -13829, -8657),
        ),
        "avg": (-9914, -11300, -12175, -5448, -9309, -8926, -10017, -6376, -16266, -13121, -15750, -7277),
    },
    "raw_tune": {  # trained without DR, then tuned with DR
        "columns": SEED_ROBOT_COLUMNS,
        "rows": (
            (-8787, -9647, -7396, -5257, -7579, -6335, -6700, -6461, -8000, -10161, -7614, -5413),
            (-11681, -6962, -10088, -6809, -6344, -6729, -7252, -5724, -8219, -9995, -8555, -6481),
            (-6013, -8187, -6318, -5442, -7376, -6124, -5388, -7291, -13052, -7443, -6707, -6812),
            (-10352, -6727, -4912, -5169, -5364, -8417, -7932, -6066, -12318, -8324, -7532, -7491),
            (-8789, -7936, -7370, -6081, -9498, -8711, -6013, -6474, -10980, -7155, -8574, -5620),
            (-10460, -11045, -7351, -5908, -8529, -7367, -5514, -5788, -11110, -6375, -7533, -8658),
            (-8279, -10296, -11356, -6426, -6393, -4906, -8937, -6458, -7776, -6660, -7679, -5728),
            (-10261, -9046, -6375, -6043, -4557, -7492, -7335, -5680, -8995, -9554, -6193, -6664),
            (-6371, -11219, -6704, -4671, -7729, -6269, -7673, -6544, -9650, -7126, -7821, -6263),
            (-10443, -11136, -11567, -6491, -8103, -9095, -9221, -7921, -10734, -9523, -5636, -6289),
            (-6236, -7585, -11795, -5751, -5496, -7470, -5685, -5299, -11455, -7360, -6246, -5608),
            (-8060, -6528, -10957, -3804, -6306, -9059, -8037, -5429, -8518, -5751, -9680, -4373),
            (-9808, -8811, -8557, -5418, -5114, -6558, -8175, -5993, -7719, -9358, -9330, -5051),
            (-10962, -11804, -11804, -7607, -6388, -6056, -6038, -6394, -10331, -7711, -8775, -5891),
            (-7681, -7249, -10592, -6500, -7062, -6800, -7225, -6278, -10197, -8043, -6610, -5868),
        ),
        "avg": (-8946, -8945, -8876, -5825, -6789, -7159, -7142, -6253, -9937, -8036, -7632, -6147),
    },
    "raw_dev": {  # Table 4 raw: per trajectory (Pos m, Ori rad) for each method
        "columns": ("ACTOR-CRITIC Pos (m)", "ACTOR-CRITIC Ori (rad)", "ACTOR Pos (m)", "ACTOR Ori (rad)",
                    "COLLECT Pos (m)", "COLLECT Ori (rad)", "SCRATCH Pos (m)", "SCRATCH Ori (rad)",
                    "TEACHER Pos (m)", "TEACHER Ori (rad)"),
        "rows": (
            (0.0201, 1.3000, 0.0698, 1.7481, 0.0248, 1.5535, 0.1654, 2.5957, 0.0215, 2.0159),
            (0.0253, 1.2571, 0.0643, 1.6544, 0.0304, 1.6287, 0.1143, 2.4134, 0.0243, 2.0639),
            (0.0185, 1.4060, 0.0579, 1.7415, 0.0301, 1.4512, 0.1512, 2.3510, 0.0178, 2.1255),
            (0.0227, 1.3226, 0.0797, 1.8560, 0.0276, 1.5742, 0.1127, 2.5419, 0.0304, 2.3097),
            (0.0221, 1.2786, 0.0651, 1.8221, 0.0341, 1.4510, 0.1208, 2.2099, 0.0242, 2.2001),
            (0.0262, 1.3984, 0.0664, 1.7988, 0.0271, 1.4512, 0.1310, 2.3118, 0.0274, 2.3187),
            (0.0243, 1.2020, 0.0691, 1.6806, 0.0349, 1.5679, 0.1049, 2.4833, 0.0204, 2.3480),
            (0.0198, 1.1144, 0.0619, 1.6527, 0.0226, 1.3843, 0.1732, 2.3918, 0.0277, 2.4137),
            (0.0308, 1.3189, 0.0639, 1.6251, 0.0297, 1.4060, 0.1406, 2.5777, 0.0326, 2.2128),
            (0.0219, 1.2269, 0.0611, 1.6519, 0.0340, 1.7080, 0.1248, 2.6528, 0.0264, 2.1901),
            (0.0225, 1.7139, 0.0601, 1.6495, 0.0339, 1.4148, 0.1215, 2.5674, 0.0226, 2.1884),
            (0.0206, 1.5068, 0.0738, 1.8200, 0.0320, 1.4506, 0.1141, 2.4648, 0.0238, 2.2346),
            (0.0216, 1.3547, 0.0694, 1.7752, 0.0331, 1.3885, 0.1280, 2.4678, 0.0200, 1.9490),
            (0.0255, 1.2386, 0.0626, 1.6965, 0.0357, 1.3612, 0.1348, 2.5125, 0.0242, 2.2067),
            (0.0227, 1.1980, 0.0666, 1.7335, 0.0287, 1.4212, 0.1604, 2.6438, 0.0179, 2.2718),
        ),
        "avg": (0.0230, 1.3225, 0.0661, 1.7270, 0.0306, 1.4808, 0.1332, 2.4790, 0.0241, 2.2033),
    },
    # Figures have no numbers in the paper; these are its stated outcomes, printed beside ours.
    "figure2": "(i) converges fastest and most stably; (ii) and (iii) slower; (iv) r_dis with HER very "
               "slow; (v) r_dis and (vi) sparse without HER barely learn (avg of 3 seeds, ~1.7M steps)",
    "figure_dr": "training with DR from scratch learns slower / lower than without DR",
    "figure_kt": "SCRATCH fails on every component; ACTOR-CRITIC best (reaches positions from the start), "
                 "COLLECT second, ACTOR worst of the KT modes",
}

# Rows of the paper's tables -> train.py presets (run name: run_name(preset, seed, quick)).
SEEDS = (0, 123, 200)
FIG2_VARIANTS = {  # label -> preset (paper Figure 2, FACTS.md 2.1)
    "(i) HER on r_xy, r_z not relabelled (ours)": "position",
    "(ii) HER on r_xy and r_z": "fig2-ii",
    "(iii) HER, standard sparse xyz": "fig2-iii",
    "(iv) HER, r_dis": "fig2-iv",
    "(v) r_dis, no HER": "fig2-v",
    "(vi) sparse, no HER": "fig2-vi",
}
TABLE3_TYPES = {"Scratch(DR)": "dr-scratch", "Scratch(NDR)": "position", "Scratch(NDR) + Tune(DR)": "dr-tune"}
TABLE4_METHODS = {"ACTOR-CRITIC": "pro-actor-critic", "ACTOR": "pro-actor", "COLLECT": "pro-collect",
                  "SCRATCH": "pro-scratch"}
KT_SEED = 123  # train.py's default seed (the reference code's default)
PRETRAINED = Path(__file__).resolve().parent / "pretrained" / "position.pt"
RRC_AGENT_STEPS = 2400
"""agent steps of one RRC 2021 episode: 120,000 simulator steps / 50"""
QUICK_NOTE = "NOTE: --quick numbers are NOT comparable with the paper's (tiny training runs, short episodes)."
TRUNC_NOTE = "NOTE: truncated episodes (--agent-steps < 2400): scores are NOT comparable with the paper's."
SIM_NOTE = ("NOTE: the paper's 'Real robot' numbers are replaced by OUR DOMAIN-RANDOMISED SIMULATION "
            "(a stand-in, not a robot).")


@dataclass
class EvalSettings:
    """Settings of one evaluation (CLI flags are these names with dashes)."""

    episodes: int = 15
    """number of goal trajectories (the paper uses 15; Table 1 uses 10)"""
    seed: int = 0
    """seed of the trajectory sampler: the same seed gives every policy the same trajectories"""
    task: str | None = None
    """'position' | 'pro'; default: the checkpoint's task (position for the baselines)"""
    dr: bool = False
    """domain-randomised simulation (FACTS.md 5), the stand-in for the real robot"""
    stuck: bool = False
    """the real-robot stuck heuristic (FACTS.md 7.2): 7 random steps after 50 steps > 4 cm off in xy"""
    agent_steps: int = RRC_AGENT_STEPS
    """actions per episode; fewer than 2400 truncates the episode (scores then not comparable)"""
    workers: int = 0
    """parallel episode processes (0 = number of available cores)"""
    goal_duration: int | None = None
    """simulator steps per goal instead of the RRC 2021 schedule (reference Pro test script: 5000)"""


class UsageError(Exception):
    """A user-caused problem; its message is one sentence naming the problem and the fix."""


# --------------------------------------------------------------------------------------------
# Pure functions: the goal schedule and the official cost, vectorised over time steps.
# --------------------------------------------------------------------------------------------
def active_goal_index(trajectory, t):
    """Index i of the goal active at simulator step(s) t: the last i with t_i <= t (official
    ``move_cube_on_trajectory.get_active_goal``), vectorised over an array of t."""
    starts = np.asarray([ti for ti, _ in trajectory])
    return np.searchsorted(starts, np.asarray(t), side="right") - 1


def rrc_cost(trajectory, t, positions):
    """Per-step RRC 2021 cost (paper Eq. 1, difficulty 3), vectorised over steps.

    cost^t = 1/2 (||p_xy^t - g_xy(t)|| / (2 * 0.195) + |p_z^t - g_z(t)| / 0.1), with g(t) the goal
    active at step t. ``positions`` has shape (len(t), 3). The episode score is -sum_t cost^t.
    """
    goals = np.asarray([np.asarray(g, dtype=float)[:3] for _, g in trajectory])[active_goal_index(trajectory, t)]
    e = np.asarray(positions, dtype=float) - goals
    return 0.5 * (np.linalg.norm(e[..., :2], axis=-1) / (2 * 0.195) + np.abs(e[..., 2]) / 0.1)


class StuckHeuristic:
    """Real-robot stuck heuristic (paper "Real robot evaluation"; FACTS.md 7.2, reference code).

    A counter c counts consecutive agent steps whose xy error against the goal the action was
    chosen for exceeds ``threshold`` (0.04 m in the reference code; the paper says "not reached the
    goal's xy"); any step within it resets c to 0. While c >= ``fails`` (50) the action is replaced by a
    uniform random one; once c > fails + 5 the counter restarts at 0 after that random action. This
    gives 7 random steps (c = 50 ... 56) per stuck event.
    """

    def __init__(self, threshold=0.04, fails=50, rand_actions=5):
        self.threshold, self.fails, self.rand_actions, self.count = threshold, fails, rand_actions, 0

    def take_random(self):
        """True if this step's action must be random (call once per step, before acting)."""
        if self.count < self.fails:
            return False
        if self.count > self.fails + self.rand_actions:
            self.count = 0
        return True

    def update(self, xy_error):
        """Record the step's xy error (m)."""
        self.count = self.count + 1 if xy_error > self.threshold else 0


# --------------------------------------------------------------------------------------------
# Policies and episodes
# --------------------------------------------------------------------------------------------
def _env():
    """env.py, imported on first use (importing pybullet prints a banner; CLI errors come first)."""
    import env

    return env


def check_checkpoint(path, task=None, goal_only=False):
    """Load ``path`` with ddpg.load_checkpoint and check it fits ``task``; returns (ckpt, task).

    Raises UsageError (one sentence) for a missing/unreadable file or a checkpoint of another task.
    ``goal_only`` allows a position checkpoint on the Pro task (it then sees only the goal's xyz:
    the paper's orientation-agnostic TEACHER column of Table 4).
    """
    if not Path(path).is_file():
        raise UsageError(f"checkpoint {path} does not exist; pass the path of a checkpoint.pt written by train.py.")
    try:
        ckpt = ddpg.load_checkpoint(path)
    except ddpg.CheckpointError as e:
        raise UsageError(str(e)) from None
    ck_task = ckpt.get("task")
    if ck_task not in ("position", "pro"):
        raise UsageError(f"checkpoint {path} was trained on {ckpt.get('env_id') or 'an unknown env'}, not on a "
                         "TriFinger cube task; evaluate a checkpoint trained with --task position or pro.")
    goal_dim = int(ckpt.get("dims", {}).get("goal", 0))
    if goal_dim != {"position": 3, "pro": 7}[ck_task]:
        raise UsageError(f"checkpoint {path} says task {ck_task} but has a {goal_dim}-D goal input; "
                         "pass a checkpoint written by train.py.")
    task = task or ck_task
    if task != ck_task and not (goal_only and ck_task == "position" and task == "pro"):
        raise UsageError(f"checkpoint {path} is a {ck_task}-task policy but the {task} task was asked for; "
                         f"pass a {task}-task checkpoint or --task {ck_task}.")
    try:
        ddpg.Policy.from_checkpoint(ckpt)
    except ddpg.CheckpointError as e:
        raise UsageError(str(e)) from None
    except (KeyError, TypeError, ValueError) as e:
        raise UsageError(f"checkpoint {path} lacks a usable actor ({e!r}); pass a checkpoint.pt written by "
                         "train.py.") from None
    return ckpt, task


def make_policy(spec, task, rng):
    """Build ``policy(obs_dict) -> action`` from a spec: ("zero",), ("random",) or
    ("checkpoint", path, goal_only). Deterministic actor for checkpoints."""
    if spec[0] == "zero":
        return lambda obs: np.zeros(9, dtype=np.float32)
    if spec[0] == "random":
        return lambda obs: rng.uniform(-0.397, 0.397, 9).astype(np.float32)
    ckpt, _ = check_checkpoint(spec[1], task, goal_only=spec[2])
    policy = ddpg.Policy.from_checkpoint(ckpt)
    if ckpt["task"] == task:
        return policy
    # TEACHER on Pro: the position policy sees the xyz part of the 7-D goals only.
    return lambda obs: policy({**obs, "desired_goal": obs["desired_goal"][:3], "achieved_goal": obs["achieved_goal"][:3]})


def trajectories_for(task, n, seed, goal_duration=None):
    """The first n RRC goal trajectories of seed ``seed`` (env.sample_rrc_trajectory, one
    numpy Generator in sequence): the same seed gives the same list, and a longer list extends it."""
    rng = np.random.default_rng(seed)
    return [_env().sample_rrc_trajectory(task, rng, goal_duration) for _ in range(n)]


def run_episode(policy, trajectory, task, *, dr=False, stuck=False, seed=0, agent_steps=RRC_AGENT_STEPS,
                render_steps=0, render_every=2, env_kwargs=None):
    """Run one RRC 2021 episode (env mode="rrc") and return its results.

    Returns dict(score = sum of info["rrc_score"], steps, random_steps[, rrc2020_score, pos_dev_m,
    ori_dev_rad, ori_dev_deg for pro], frames (if render_steps)). Deviations are
    means over the 50 * steps simulator steps (Table 4).
    """
    e = _env().make(task, mode="rrc", domain_randomization=dr, **(env_kwargs or {}))
    rng = np.random.default_rng([seed, 7])
    heuristic = StuckHeuristic() if stuck else None
    obs, _ = e.reset(seed=seed, options={"trajectory": trajectory})
    totals = {"rrc_score": 0.0, "rrc2020_score": 0.0, "pos_dev": 0.0, "ori_dev": 0.0}
    frames, random_steps, steps = [], 0, 0
    for k in range(agent_steps):
        if render_steps and k < render_steps and k % render_every == 0:
            frames.append(e.render())
        if heuristic is not None and heuristic.take_random():
            action = rng.uniform(-0.397, 0.397, 9).astype(np.float32)
            random_steps += 1
        else:
            action = np.asarray(policy(obs), dtype=np.float32)
        obs, _, terminated, truncated, info = e.step(action)
        steps += 1
        for key in totals:
            totals[key] += float(info.get(key, 0.0))
        if heuristic is not None:
            heuristic.update(info["xy_error"])
        if terminated or truncated:
            break
    e.close()
    n = 50 * steps
    out = {"score": totals["rrc_score"], "steps": steps, "random_steps": random_steps}
    if task == "pro":
        out.update(rrc2020_score=totals["rrc2020_score"], pos_dev_m=totals["pos_dev"] / n,
                   ori_dev_rad=totals["ori_dev"] / n, ori_dev_deg=math.degrees(totals["ori_dev"] / n))
    if render_steps:
        out["frames"] = frames
    return out


def _episode_job(job):
    """Worker entry point: one episode from a picklable job dict."""
    torch.set_num_threads(1)
    rng = np.random.default_rng([job["seed"], job["index"], 3])
    policy = make_policy(job["spec"], job["task"], rng)
    res = run_episode(policy, job["trajectory"], job["task"], dr=job["dr"], stuck=job["stuck"],
                      seed=job["env_seed"], agent_steps=job["agent_steps"], render_steps=job["render_steps"])
    res["index"] = job["index"]
    return res


def evaluate(spec, task, s: EvalSettings, render_steps=0, progress=True, desc="episodes"):
    """Evaluate a policy spec on s.episodes seeded trajectories, in parallel; returns a list of
    episode dicts (sorted by index) with the trajectory added."""
    trajs = trajectories_for(task, s.episodes, s.seed, s.goal_duration)
    jobs = [{"index": i, "trajectory": trajs[i], "spec": spec, "task": task, "dr": s.dr, "stuck": s.stuck,
             "seed": s.seed, "env_seed": int(np.random.SeedSequence([s.seed, i]).generate_state(1)[0]),
             "agent_steps": s.agent_steps, "render_steps": render_steps if i == 0 else 0}
            for i in range(s.episodes)]
    workers = s.workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    workers = max(1, min(workers, len(jobs)))
    bar = tqdm(total=len(jobs), desc=desc, disable=not progress, file=sys.stderr)
    results = []
    if workers == 1:
        for job in jobs:
            results.append(_episode_job(job))
            bar.update()
    else:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(workers) as pool:
            for res in pool.imap_unordered(_episode_job, jobs):
                results.append(res)
                bar.update()
    bar.close()
    results.sort(key=lambda r: r["index"])
    for r in results:
        r["trajectory"] = [[int(t), [float(x) for x in np.asarray(g).ravel()]] for t, g in trajs[r["index"]]]
    return results


def summarize(results, task):
    """Mean and sample SD (ddof=1; 0 for one episode) of each reported quantity."""
    keys = ["score"] + (["rrc2020_score", "pos_dev_m", "ori_dev_deg"] if task == "pro" else [])
    out = {}
    for k in keys:
        v = np.array([r[k] for r in results], dtype=float)
        out[k] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
    return out


def write_video(frames, path, fps=10):
    """Write RGB frames to .gif (pillow) or .mp4 (needs imageio-ffmpeg)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)


def _check_video_path(path):
    suffix = Path(path).suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise UsageError(f"--video {path}: use a file name ending in .gif or .mp4.")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise UsageError("writing .mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                             "or pass a .gif file name.") from None


# --------------------------------------------------------------------------------------------
# Single evaluation CLI
# --------------------------------------------------------------------------------------------
def rel(path):
    """A path for messages: relative to the current folder when below it."""
    r = os.path.relpath(path)
    return r if not r.startswith("..") else str(path)


def describe(spec):
    return rel(spec[1]) if spec[0] == "checkpoint" else f"{spec[0]} baseline"


def print_evaluation(results, task, spec, s, quick=False):
    where = "DOMAIN-RANDOMISED SIMULATION (stand-in for the real robot)" if s.dr else "simulation"
    full = s.agent_steps == RRC_AGENT_STEPS
    print(f"RRC 2021 evaluation of {describe(spec)}: task {task}, {where}, {len(results)} trajector{'y' if len(results) == 1 else 'ies'} "
          f"(seed {s.seed}), {s.agent_steps * 50} simulator steps each{'' if full else ' (TRUNCATED)'}"
          f"{', stuck heuristic on' if s.stuck else ''}")
    summ = summarize(results, task)
    m, sd = summ["score"]
    print(f"score (sum of -cost over all steps): {m:,.0f} +- {sd:,.0f} (mean +- SD)")
    print("per episode: " + ", ".join(f"{r['score']:,.0f}" for r in results))
    if task == "pro":
        print(f"mean position deviation dev_dis: {summ['pos_dev_m'][0]:.4f} m +- {summ['pos_dev_m'][1]:.4f}")
        print(f"mean orientation deviation dev_angle: {summ['ori_dev_deg'][0]:.1f} deg +- {summ['ori_dev_deg'][1]:.1f}")
        print(f"RRC 2020 level-4 score: {summ['rrc2020_score'][0]:,.0f} +- {summ['rrc2020_score'][1]:,.0f}")
    if s.stuck:
        print("random steps taken by the stuck heuristic: " + ", ".join(str(r["random_steps"]) for r in results))
    if quick:
        print(QUICK_NOTE)
    elif not full:
        print(TRUNC_NOTE)


def write_json(path, results, task, spec, s):
    """Everything needed to replay: each episode's goal trajectory (t, goal), score, deviations."""
    eps = [{k: v for k, v in r.items() if k != "frames"} for r in results]
    doc = {"policy": describe(spec), "task": task, "seed": s.seed, "episodes": eps,
           "simulation": "domain-randomised" if s.dr else "standard", "stuck_heuristic": s.stuck,
           "simulator_steps_per_episode": s.agent_steps * 50,
           "summary": {k: {"mean": m, "sd": sd} for k, (m, sd) in summarize(results, task).items()}}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1))


def cmd_evaluate(args):
    s = EvalSettings(episodes=args.episodes, seed=args.seed, task=args.task, dr=args.dr, stuck=args.stuck,
                     agent_steps=args.agent_steps, workers=args.workers, goal_duration=args.goal_duration)
    video = args.video
    if args.ckpt is None and args.policy is None:
        if PRETRAINED.is_file():
            print(f"No checkpoint given: evaluating the shipped policy {rel(PRETRAINED)} on 1 trajectory "
                  "and writing a short video to runs/evaluate/pretrained.gif.")
            args.ckpt = str(PRETRAINED)
        else:
            print(f"No checkpoint given and no shipped policy at {rel(PRETRAINED)} yet, so this evaluates the "
                  "zero-torque baseline on 1 trajectory instead (train one with `python train.py`).")
            args.policy = "zero"
        s.episodes = 1 if args.episodes == EvalSettings.episodes else args.episodes
        video = video or "runs/evaluate/pretrained.gif"
    if args.quick:
        s.episodes, s.agent_steps = min(s.episodes, 2), min(s.agent_steps, 400)
    if args.ckpt is not None and args.policy is not None:
        raise UsageError("give either a checkpoint or --policy, not both.")
    if s.episodes < 1 or s.agent_steps < 1:
        raise UsageError("--episodes and --agent-steps must be at least 1.")
    if video:
        _check_video_path(video)
    if args.ckpt is not None:
        _, task = check_checkpoint(args.ckpt, s.task, goal_only=args.position_goal_only)
        spec = ("checkpoint", args.ckpt, args.position_goal_only)
    else:
        task, spec = s.task or "position", (args.policy,)
    render_steps = min(s.agent_steps, args.video_seconds * 20) if video else 0
    results = evaluate(spec, task, s, render_steps=render_steps)
    print_evaluation(results, task, spec, s, quick=args.quick)
    if args.json:
        write_json(args.json, results, task, spec, s)
        print(f"wrote {args.json}")
    if video:
        write_video(results[0]["frames"], video)
        print(f"wrote {video} ({len(results[0]['frames'])} frames of episode 1, goal marker shown)")


# --------------------------------------------------------------------------------------------
# Tables and figures
# --------------------------------------------------------------------------------------------
def run_name(preset, seed, quick):
    """train.py's default run name: <preset>[-quick]-s<seed>."""
    return f"{preset}{'-quick' if quick else ''}-s{seed}"


def default_teacher(runs_dir, quick):
    """The KT teacher: the shipped position policy if present, else runs/position[-quick]-s123."""
    return PRETRAINED if PRETRAINED.is_file() else Path(runs_dir) / run_name("position", KT_SEED, quick) / "checkpoint.pt"


def train_command(preset, seed, quick, runs_dir):
    """The train.py command that produces runs/<preset>[-quick]-s<seed> (or continues it)."""
    folder = Path(runs_dir) / run_name(preset, seed, quick)
    if (folder / "config.json").is_file():
        return ["python", "train.py", "--resume", str(folder)]
    cmd = ["python", "train.py", "--preset", preset, "--seed", str(seed), "--run-dir", str(runs_dir),
           "--name", folder.name]
    if quick:
        cmd.append("--quick")
    if preset == "dr-tune":
        cmd += ["--init-from", str(Path(runs_dir) / run_name("position", seed, quick) / "checkpoint.pt")]
    if preset in ("pro-actor-critic", "pro-actor", "pro-collect"):
        cmd += ["--teacher", rel(default_teacher(runs_dir, quick))]
    return cmd


class Tables:
    """Builds the paper's tables from runs in ``runs_dir``; missing runs are listed (or trained)."""

    def __init__(self, runs_dir="runs", quick=False, train=False, workers=0, progress=True):
        self.runs_dir, self.quick, self.train, self.workers, self.progress = Path(runs_dir), quick, train, workers, progress
        self.missing, self.notes = [], []

    def ckpt(self, preset, seed):
        """runs/<preset>[-quick]-s<seed>/checkpoint.pt, trained first with --train; None if missing."""
        path = self.runs_dir / run_name(preset, seed, self.quick) / "checkpoint.pt"
        if not path.is_file() and self.train:
            if preset == "dr-tune":
                self.ckpt("position", seed)
            if preset in ("pro-actor-critic", "pro-actor", "pro-collect") and not PRETRAINED.is_file():
                self.ckpt("position", KT_SEED)
            cmd = train_command(preset, seed, self.quick, self.runs_dir)
            print("running: " + shlex.join(cmd), flush=True)
            if subprocess.call(cmd) != 0:
                raise UsageError(f"`{shlex.join(cmd)}` failed; fix the training error above and rerun.")
        if not path.is_file():
            cmd = shlex.join(train_command(preset, seed, self.quick, self.runs_dir))
            if cmd not in self.missing:
                self.missing.append(cmd)
            return None
        self._check_complete(path.parent)
        return path

    def _check_complete(self, folder):
        """Note runs whose progress.csv has fewer epochs than their config.json asks for."""
        try:
            epochs = json.loads((folder / "config.json").read_text())["epochs"]
            done = len(read_progress(folder / "progress.csv").get("epoch", []))
        except (OSError, KeyError, ValueError):
            return
        note = f"{folder} is incomplete ({done} of {epochs} epochs); its latest checkpoint is used."
        if done < epochs and note not in self.notes:
            self.notes.append(note)

    def episodes(self, preset, seed, task, dr=False, n=15, goal_only=False):
        """Episode results of one run, or None if the run is missing."""
        path = self.ckpt(preset, seed)
        return None if path is None else self.evaluate_path(path, task, dr, n, goal_only)

    def evaluate_path(self, path, task, dr=False, n=15, goal_only=False):
        """Evaluate a checkpoint at the table's scale; results of checkpoints inside runs_dir are
        cached beside them (eval-<sim|dr>-<task>-seed0-n<N>-k<steps>.json, keyed by file mtime/size)."""
        path = Path(path)
        s = EvalSettings(episodes=min(n, 2) if self.quick else n, seed=0, task=task, dr=dr,
                         agent_steps=400 if self.quick else RRC_AGENT_STEPS, workers=self.workers)
        cache = path.parent / f"eval-{'dr' if dr else 'sim'}-{task}-seed{s.seed}-n{s.episodes}-k{s.agent_steps}.json"
        use_cache = self.runs_dir.resolve() in path.resolve().parents
        stamp = [path.stat().st_mtime_ns, path.stat().st_size]
        if use_cache and cache.is_file():
            doc = json.loads(cache.read_text())
            if doc.get("checkpoint_stamp") == stamp:
                return doc["episodes"]
        check_checkpoint(path, task, goal_only=goal_only)
        res = evaluate(("checkpoint", str(path), goal_only), task, s, progress=self.progress,
                       desc=f"{path.parent.name}{' (DR)' if dr else ''}")
        if use_cache:
            cache.write_text(json.dumps({"checkpoint_stamp": stamp, "episodes": res}))
        return res

    def teacher(self):
        """The teacher the KT runs used (their config.json 'teacher'), else the default teacher."""
        for preset in ("pro-actor-critic", "pro-actor", "pro-collect"):
            cfg = self.runs_dir / run_name(preset, KT_SEED, self.quick) / "config.json"
            if cfg.is_file():
                path = json.loads(cfg.read_text()).get("teacher")
                if path and Path(path).is_file():
                    return Path(path)
        path = default_teacher(self.runs_dir, self.quick)
        if path.is_file():
            return path
        return self.ckpt("position", KT_SEED)

    def teacher_episodes(self):
        path = self.teacher()
        return None if path is None else self.evaluate_path(path, "pro", goal_only=True)

    def scale(self, n):
        """How many episodes a table cell averages, in words."""
        return "2 short trajectories (400 actions, --quick)" if self.quick else f"{n} trajectories"

    def footer(self, lines):
        lines += self.notes
        if self.missing:
            lines.append("")
            lines.append("Missing runs (shown as '-' or absent curves); produce them with these commands "
                         "(or rerun this command with --train):")
            lines += ["  " + c for c in self.missing]
        if self.quick:
            lines.append(QUICK_NOTE)
        return "\n".join(lines)


def _ms(vals):
    """'mean +- SD' of a list of numbers (sample SD), '-' if None."""
    if vals is None or len(vals) == 0:
        return "-"
    v = np.asarray(vals, dtype=float)
    sd = v.std(ddof=1) if len(v) > 1 else 0.0
    return f"{v.mean():,.0f} +- {sd:,.0f}"


def _mean(res, key="score"):
    return None if res is None else float(np.mean([r[key] for r in res]))


def _f(x, fmt="{:,.0f}"):
    return "-" if x is None else fmt.format(x)


def table1(t: Tables):
    """Table 1: scores of trained policies (10 episodes); our paper-method policy and baselines."""
    lines = [f"Table 1: RRC 2021 scores, mean +- SD over 10 trajectories (paper) | {t.scale(10)} (ours).",
             "Paper:", f"{'':<28}{'Pushing':>20}{'Cradling':>20}{'Pinching':>20}"]
    for row, cells in PAPER["table1"].items():
        lines.append(f"{row:<28}" + "".join(f"{m:>12,} +- {sd:<5,}" for m, sd in cells.values()))
    lines += ["Ours (the strategy a policy learns is not chosen; we report our paper-method policy):",
              f"{'policy':<44}{'Simulation':>22}{'DR simulation*':>22}"]
    rows = []
    if PRETRAINED.is_file():
        rows.append((f"shipped {rel(PRETRAINED)}", ("checkpoint", str(PRETRAINED), False)))
    for name, spec in rows:
        sim = [r["score"] for r in t_eval(t, spec, "position", False, 10)]
        dr = [r["score"] for r in t_eval(t, spec, "position", True, 10)]
        lines.append(f"{name:<44}{_ms(sim):>22}{_ms(dr):>22}")
    for seed in SEEDS:
        sim = t.episodes("position", seed, "position", False, 10)
        dr = t.episodes("position", seed, "position", True, 10) if sim is not None else None
        lines.append(f"{rel(t.runs_dir / run_name('position', seed, t.quick)):<44}"
                     f"{_ms(None if sim is None else [r['score'] for r in sim]):>22}"
                     f"{_ms(None if dr is None else [r['score'] for r in dr]):>22}")
    for base in ("zero", "random"):
        sim = [r["score"] for r in t_eval(t, (base,), "position", False, 10)]
        lines.append(f"{base + ' baseline':<44}{_ms(sim):>22}{'':>22}")
    lines.append("* " + SIM_NOTE[6:])
    return t.footer(lines)


def t_eval(t: Tables, spec, task, dr, n):
    """Evaluation of a non-run policy (shipped checkpoint or baseline) at the table's scale."""
    s = EvalSettings(episodes=min(n, 2) if t.quick else n, seed=0, task=task, dr=dr,
                     agent_steps=400 if t.quick else RRC_AGENT_STEPS, workers=t.workers)
    return evaluate(spec, task, s, progress=t.progress, desc=describe(spec))


def table2(t: Tables):
    """Table 2: three seeds of the paper method, simulation column (real robots: paper only)."""
    p = PAPER["table2"]
    res = {seed: t.episodes("position", seed, "position") for seed in SEEDS}
    ours = {seed: _mean(res[seed]) for seed in SEEDS}
    w = 9 * 4 + 12  # one seed block: 4 paper columns, ours, ' |'
    lines = [(f"Table 2: seeds 0, 123, 200; mean score over 15 trajectories (paper) | {t.scale(15)} (ours, "
             "simulation only)."),
             f"{'':<8}" + "".join(f"{'Seed ' + str(s):^{w}}|" for s in SEEDS) + f"{'Average over seeds':^48}",
             f"{'Robot':<8}" + "".join(f"{'Robch1':>9}{'Robch5':>9}{'Robch6':>9}{'Sim':>9}{'Sim (ours)':>11} |"
                                       for _ in SEEDS) + f"{'Real robots':>16}{'Sim':>14}{'Sim (ours)':>18}"]
    row = f"{'Reward':<8}"
    for seed in SEEDS:
        q = p[seed]
        row += f"{q['Robch1']:>9,}{q['Robch5']:>9,}{q['Robch6']:>9,}{q['Sim']:>9,}{_f(ours[seed]):>11} |"
    have = [v for v in ours.values() if v is not None]
    avg_ours = _ms(have) if len(have) == len(SEEDS) else "-"
    (rm, rs), (sm, ss) = p["average"]["Real robots"], p["average"]["Sim"]
    row += f"{f'{rm:,} +- {rs:,}':>16}{f'{sm:,} +- {ss:,}':>14}{avg_ours:>18}"
    lines.append(row)
    lines.append(f"{'Avg':<8}" + "".join(f"{p[s]['Avg']:>22,}{'':>26}|" for s in SEEDS))
    lines.append(f"Ours: mean over {t.scale(15)} in standard simulation; average over seeds = mean +- SD "
                 "(ddof=1) of the three seed means.")
    return t.footer(lines)


def table3(t: Tables):
    """Table 3: Scratch(DR), Scratch(NDR), Scratch(NDR)+Tune(DR) in simulation and DR simulation."""
    p = PAPER["table3"]
    lines = [(f"Table 3: mean score over 15 trajectories (paper) | {t.scale(15)} (ours). Paper: Simulation | "
              "Real robot. Ours: Simulation | DR simulation (stand-in for the real robot)."),
             f"{'Seed':<8}{'Type':<26}{'Sim (paper)':>16}{'Real (paper)':>17}{'Sim (ours)':>17}{'DR sim (ours)':>17}"]
    per = {typ: {"sim": [], "dr": []} for typ in TABLE3_TYPES}
    for seed in SEEDS:
        for i, (typ, preset) in enumerate(TABLE3_TYPES.items()):
            sim = _mean(t.episodes(preset, seed, "position"))
            dr = _mean(t.episodes(preset, seed, "position", dr=True)) if sim is not None else None
            per[typ]["sim"].append(sim)
            per[typ]["dr"].append(dr)
            ps, pr = p[seed][typ]
            lines.append(f"{str(seed) if i == 0 else '':<8}{typ:<26}{ps:>16,}{pr:>17,}{_f(sim):>17}{_f(dr):>17}")
    for i, typ in enumerate(TABLE3_TYPES):
        (ps, pss), (pr, prs) = p["average"][typ]
        sims, drs = per[typ]["sim"], per[typ]["dr"]
        sim = _ms(sims) if None not in sims else "-"
        dr = _ms(drs) if None not in drs else "-"
        lines.append(f"{'Average' if i == 0 else '':<8}{typ:<26}{f'{ps:,} +- {pss:,}':>16}{f'{pr:,} +- {prs:,}':>17}"
                     f"{sim:>17}{dr:>17}")
    lines.append(SIM_NOTE)
    return t.footer(lines)


def table4(t: Tables):
    """Table 4: Pro-task mean deviations of the KT modes and of the teacher (15 episodes)."""
    p = PAPER["table4"]
    teacher = t.teacher_episodes()  # first: the KT runs need the teacher
    res = {m: t.episodes(preset, KT_SEED, "pro") for m, preset in TABLE4_METHODS.items()}
    res["TEACHER"] = teacher
    cols = list(p)
    lines = [f"Table 4: mean deviations in simulation over 15 Pro trajectories (paper) | {t.scale(15)} (ours).",
             f"{'':<40}" + "".join(f"{c:>14}" for c in cols)]
    lines.append(f"{'position dev_dis (m), paper':<40}" + "".join(f"{p[c][0]:>14.3f}" for c in cols))
    lines.append(f"{'position dev_dis (m), ours':<40}" +
                 "".join(f"{_f(_mean(res[c], 'pos_dev_m'), '{:.3f}'):>14}" for c in cols))
    lines.append(f"{'orientation dev_angle (deg), paper':<40}" + "".join(f"{p[c][1]:>14.1f}" for c in cols))
    lines.append(f"{'orientation dev_angle (deg), ours':<40}" +
                 "".join(f"{_f(_mean(res[c], 'ori_dev_deg'), '{:.1f}'):>14}" for c in cols))
    lines.append(f"{'RRC 2020 level-4 score, ours':<40}" +
                 "".join(f"{_f(_mean(res[c], 'rrc2020_score')):>14}" for c in cols))
    lines.append("Goal schedule: RRC 2021 (t = 0, 30000, 40000, ...) with difficulty-4 poses (DECISIONS.md). "
                 f"TEACHER = {rel(t.teacher()) if t.teacher() else '(missing)'}, a position policy fed only the goal's xyz.")
    return t.footer(lines)


def table_raw(t: Tables):
    """Appendix raw tables: per-trajectory simulation scores (ours beside the paper's Sim columns)
    and per-trajectory Pro deviations."""
    lines = []
    for key, preset, title in (("raw_dr", "dr-scratch", "trained with DR from scratch"),
                               ("raw_ndr", "position", "trained from scratch without DR"),
                               ("raw_tune", "dr-tune", "trained without DR, then tuned with DR")):
        p = PAPER[key]
        sim_idx = [i for i, c in enumerate(p["columns"]) if c.endswith("Sim")]
        ours = [t.episodes(preset, seed, "position") for seed in SEEDS]
        lines.append(f"Raw scores, agents {title} (paper Sim | ours Sim, same trajectory index, "
                     "different trajectories):")
        lines.append(f"{'Num':<6}" + "".join(f"{'Seed ' + str(s) + ' Sim':>14}{'ours':>9}" for s in SEEDS))
        n = max([15] + [len(o) for o in ours if o is not None])
        for j in range(n):
            cells = ""
            for k, seed in enumerate(SEEDS):
                pv = p["rows"][j][sim_idx[k]] if j < 15 else None
                ov = ours[k][j]["score"] if ours[k] is not None and j < len(ours[k]) else None
                cells += f"{_f(pv):>14}{_f(ov):>9}"
            lines.append(f"{j + 1:<6}" + cells)
        lines.append(f"{'Avg':<6}" + "".join(f"{p['avg'][sim_idx[k]]:>14,}{_f(_mean(ours[k])):>9}"
                                             for k in range(len(SEEDS))))
        lines.append("")
    p = PAPER["raw_dev"]
    teacher = t.teacher_episodes()
    res = {m: t.episodes(preset, KT_SEED, "pro") for m, preset in TABLE4_METHODS.items()}
    res["TEACHER"] = teacher
    methods = list(PAPER["table4"])
    lines.append("Raw Pro deviations: Pos (m) / Ori (rad) per trajectory, paper | ours:")
    lines.append(f"{'Num':<6}" + "".join(f"{m + ' (paper | ours)':>30}" for m in methods))
    for j in range(15):
        cells = ""
        for k, m in enumerate(methods):
            pp, po = p["rows"][j][2 * k], p["rows"][j][2 * k + 1]
            o = res[m][j] if res[m] is not None and j < len(res[m]) else None
            ours = "-" if o is None else f"{o['pos_dev_m']:.4f}/{o['ori_dev_rad']:.4f}"
            cells += f"{f'{pp:.4f}/{po:.4f}':>15}{ours:>15}"
        lines.append(f"{j + 1:<6}" + cells)
    lines.append("Real-robot columns are not reproduced (no robot); see --table 3 for DR-simulation stand-ins.")
    return t.footer(lines)


# ---- figures from progress.csv ----
SUCCESS_COLS = ("success_rate",)
STEPS_COLS = ("env_steps",)
KT_PANELS = (  # train.py's Pro progress.csv columns standing in for the paper's three reward panels
    ("(a) position: test RRC score per 90-step episode", "test_score", ("test_score",)),
    ("(b) orientation: mean orientation error (rad)", "rad", ("ori_error",)),
    ("(c) pose: success rate (position and orientation)", "success rate", ("success",)))


def read_progress(path):
    """progress.csv -> dict of column name -> float array (non-numeric cells become nan)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {}
    for k in (rows[0].keys() if rows else []):
        vals = []
        for r in rows:
            try:
                vals.append(float(r[k]))
            except (TypeError, ValueError):
                vals.append(float("nan"))
        cols[k] = np.asarray(vals)
    return cols


def _column(cols, candidates, path):
    for c in candidates:
        if c in cols:
            return cols[c]
    raise UsageError(f"{path} has none of the columns {', '.join(candidates)}; rerun it with the current train.py.")


def _curves(t: Tables, presets, ycols, seeds):
    """{label: (x, y mean over the seeds present)} from runs' progress.csv (truncated to the
    shortest run), plus the list of missing-run commands."""
    out = {}
    for label, preset in presets.items():
        xs, ys = [], []
        for seed in seeds:
            path = t.runs_dir / run_name(preset, seed, t.quick) / "progress.csv"
            if not path.is_file() and t.train:
                t.ckpt(preset, seed)
            if not path.is_file():
                cmd = shlex.join(train_command(preset, seed, t.quick, t.runs_dir))
                if cmd not in t.missing:
                    t.missing.append(cmd)
                continue
            cols = read_progress(path)
            xs.append(_column(cols, STEPS_COLS, path))
            ys.append(_column(cols, ycols, path))
        if xs:
            n = min(len(x) for x in xs)
            out[label] = (xs[0][:n], np.mean([y[:n] for y in ys], axis=0), len(xs))
    return out


def _plot(panels, path, xlabel):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(panels))  # at most three panels per row
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (title, ylabel, curves) in zip(axes.flat, panels):
        for label, (x, y, n) in curves.items():
            ax.plot(x, y, label=f"{label} ({n} seed{'s' if n > 1 else ''})")
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if curves:
            ax.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _final_lines(curves, fmt="{:.3f}"):
    return [f"  {label:<48} final {fmt.format(y[-1])} at {x[-1]:,.0f}" for label, (x, y, _) in curves.items()]


def figure(t: Tables, which, out_dir="figures"):
    """Figure 2 (success vs env steps, six variants), 'dr' (DR vs no DR), 'kt' (three Pro panels)."""
    suffix = "-quick" if t.quick else ""
    if which == "2":
        curves = _curves(t, FIG2_VARIANTS, SUCCESS_COLS, SEEDS)
        path = Path(out_dir) / f"figure2{suffix}.png"
        _plot([("Success rate vs experience", "success rate", curves)], path, "environment steps")
        lines = ["Figure 2: success rate (final goal achieved) vs env steps, mean over seeds.",
                 "Paper: " + PAPER["figure2"], "Ours:"] + _final_lines(curves)
    elif which == "dr":
        curves = _curves(t, {"Scratch(DR)": "dr-scratch", "Scratch(NDR)": "position"}, SUCCESS_COLS, SEEDS)
        path = Path(out_dir) / f"figure_dr{suffix}.png"
        _plot([("Training with and without DR", "success rate", curves)], path, "environment steps")
        lines = ["Figure 'DR vs NDR': success rate vs env steps.", "Paper: " + PAPER["figure_dr"], "Ours:"] + \
            _final_lines(curves)
    elif which == "kt":
        panels, lines = [], ["Figure 'KT learning curves': test rewards vs env steps (Pro task).",
                             "Paper: " + PAPER["figure_kt"], "Ours:"]
        t.teacher()  # the KT runs need the teacher (listed or trained first)
        for title, ylabel, cols in KT_PANELS:
            curves = _curves(t, TABLE4_METHODS, cols, (KT_SEED,))
            panels.append((title, ylabel, curves))
            lines += [f" {title}:"] + _final_lines(curves, "{:,.1f}")
        path = Path(out_dir) / f"figure_kt{suffix}.png"
        _plot(panels, path, "environment steps")
    else:
        raise UsageError(f"--figure {which}: choose 2, dr or kt.")
    lines.append(f"wrote {path}")
    return t.footer(lines)


def learning_curve(run, out=None):
    """One run's learning curves (success rates, test score, pose errors where logged) vs env steps,
    drawn from its progress.csv into `out` (default <run>/learning_curve.png)."""
    path = Path(run) / "progress.csv"
    if not path.is_file():
        raise UsageError(f"{path} does not exist; pass a run folder written by train.py (e.g. runs/position-s123).")
    cols = read_progress(path)
    x = _column(cols, STEPS_COLS, path)
    panels = [(f"{c} vs experience", c, {Path(run).name: (x, cols[c], 1)})
              for c in ("success_rate", "xy_success", "test_score", "xy_error", "pos_error", "ori_error")
              if c in cols and np.isfinite(cols[c]).any()]
    out = Path(out) if out else Path(run) / "learning_curve.png"
    _plot(panels, out, "environment steps (all workers)")
    return f"wrote {out} ({len(x)} epochs, {x[-1]:,.0f} env steps)"


TABLES = {"1": table1, "2": table2, "3": table3, "4": table4, "raw": table_raw}


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description="RRC 2021 evaluation of a policy, and one command per paper table/figure.",
        epilog="With no CKPT: evaluates pretrained/position.pt on 1 trajectory and writes a short video.")
    p.add_argument("ckpt", nargs="?", help="checkpoint.pt written by train.py")
    p.add_argument("--episodes", type=int, default=EvalSettings.episodes, help="goal trajectories (default 15)")
    p.add_argument("--seed", type=int, default=EvalSettings.seed, help="trajectory seed (default 0)")
    p.add_argument("--task", choices=("position", "pro"), help="default: the checkpoint's task")
    p.add_argument("--policy", choices=("zero", "random"), help="evaluate a baseline instead of a checkpoint")
    p.add_argument("--dr", action="store_true", help="domain-randomised simulation (stand-in for the real robot)")
    p.add_argument("--stuck", action="store_true", help="real-robot stuck heuristic (FACTS.md 7.2)")
    p.add_argument("--json", help="write every episode (goal trajectory, score, deviations) to this file")
    p.add_argument("--video", help="record episode 1 to FILE.gif or FILE.mp4 (CPU renderer, goal shown)")
    p.add_argument("--video-seconds", type=int, default=10, help="length of the video clip (default 10)")
    p.add_argument("--agent-steps", type=int, default=RRC_AGENT_STEPS,
                   help="actions per episode (default 2400 = 120,000 steps; fewer truncates)")
    p.add_argument("--workers", type=int, default=0, help="parallel episodes (default: available cores)")
    p.add_argument("--goal-duration", type=int, help="simulator steps per goal instead of the RRC 2021 "
                   "schedule (the reference Pro test script used 5000)")
    p.add_argument("--position-goal-only", action="store_true",
                   help="allow a position policy on --task pro, fed the goal's xyz only (Table 4 TEACHER)")
    p.add_argument("--table", choices=tuple(TABLES), help="print a paper table beside ours")
    p.add_argument("--figure", choices=("2", "dr", "kt"), help="draw a paper figure (PNG) from progress.csv")
    p.add_argument("--curve", metavar="RUN", help="draw one run's learning curves (PNG) from its progress.csv")
    p.add_argument("--runs-dir", default="runs", help="where the runs live (default runs)")
    p.add_argument("--out-dir", default="figures", help="where figures are written (default figures)")
    p.add_argument("--quick", action="store_true", help="minutes-scale version (numbers not comparable)")
    p.add_argument("--train", action="store_true", help="train missing runs with train.py first")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    try:
        if args.curve:
            print(learning_curve(args.curve))
        elif args.table or args.figure:
            t = Tables(args.runs_dir, quick=args.quick, train=args.train, workers=args.workers)
            print(TABLES[args.table](t) if args.table else figure(t, args.figure, args.out_dir))
        else:
            cmd_evaluate(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
