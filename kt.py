"""Knowledge transfer (KT) from a position-task teacher to a Move Cube on Trajectory Pro student.

Paper section "Knowledge transfer"; the authors' reference code is ddpg_agent_rrc.py of the Pro
repository (``--teach-mode``), and the README's "Deviations from the reference code" table lists
where we differ (rows "KT teacher input size", "KT normalizer", "increase action noise early"). The
teacher is a DDPG + HER agent trained on the position task (goal g = (x, y, z), G = 3); the student
learns the Pro task (goal g = (x, y, z, qx, qy, qz, qw), G = 7) with the same 41-D observation and
9-D action.

Modes (``MODES``):

- ``actor-critic``: student actor and critic (and their targets) start from the teacher's weights.
- ``actor``: the actor (and its target) starts from the teacher; the critic stays freshly initialised.
- ``collect``: both networks fresh; a frozen teacher drives whole exploration episodes with
  probability p_teacher(epoch) (``teacher_probability``); its episodes are stored like any other.
- ``scratch``: nothing is transferred (the baseline).

Widening. The teacher's first layer computes h = W [o_n; g_n(xyz)] + b (actor) or
h = W [o_n; g_n(xyz); a / a_max] + b (critic). The student's first layer gets
W' = [W_o, W_xyz, 0_{256x4}, (W_a)] with the four zero columns at the goal's quaternion inputs, so
W' [o_n; g_n(xyz); q_n; (a)] + b = W [o_n; g_n(xyz); (a)] + b for every quaternion q: a fresh
ACTOR-CRITIC or ACTOR student computes the teacher's function exactly at step 0. (The reference
code instead needs a teacher that already has a 7-D goal input.)

Normalizers. The teacher's full running statistics (sums, sums of squares, per-dimension counts,
mean, std) are carried for the shared inputs: all 41 observation dims and the goal's xyz dims; the
quaternion dims start fresh. ``KTSettings.carry_normalizer=False`` gives the reference behaviour
(only mean/std copied, so the student's first ``recompute_stats`` replaces them).

"Increase action noise early" (paper, no values given; the reference code has no schedule, one of its
commits used 0.3 / 0.4 for teacher episodes): in every KT mode the exploration noise decays linearly
from noise_eps 0.3 / random_eps 0.4 at epoch 0 to the base values (0.2 / 0.3) at epoch 50.
"""

from __future__ import annotations

import argparse
import copy
import sys
from dataclasses import dataclass, fields

import numpy as np
import torch

import ddpg

MODES = ("actor-critic", "actor", "collect", "scratch")
TEACHER_TASK = "position"
TEACHER_GOAL_DIM = 3
STUDENT_DIMS = {"obs": 41, "goal": 7, "action": 9}  # the Pro task's observation, goal and action sizes


@dataclass
class KTSettings:
    """Knowledge-transfer settings (COLLECT defaults: the reference ddpg_agent_rrc.py schedule)."""

    carry_normalizer: bool = True
    """carry the teacher's full normalizer state (sums, counts); False = reference: mean/std only"""
    early_noise: bool = True
    """increase action noise early (paper): decay noise from the start values to the base values"""
    noise_eps_start: float = 0.3
    """Gaussian action noise (fraction of max_action) at epoch 0 when early_noise is on"""
    random_eps_start: float = 0.4
    """probability of a uniformly random action at epoch 0 when early_noise is on"""
    noise_decay_epochs: int = 50
    """epochs over which the early noise decays linearly to the base noise_eps / random_eps"""
    teacher_p_high: float = 0.9
    """COLLECT: p_teacher before decay_start (reference 0.9)"""
    teacher_p_low: float = 0.1
    """COLLECT: p_teacher between decay_end and teacher_stop (reference 0.1)"""
    teacher_decay_start: int = 50
    """COLLECT: first epoch of the linear decay of p_teacher (reference 50)"""
    teacher_decay_end: int = 100
    """COLLECT: epoch at which p_teacher reaches teacher_p_low (reference 100)"""
    teacher_stop: int = 200
    """COLLECT: from this epoch on the teacher never drives (reference 200)"""
    teacher_deterministic_p: float = 0.05
    """COLLECT: probability that a teacher episode is acted without exploration noise (reference)"""


def settings_from(cfg) -> KTSettings:
    """KTSettings from a run config: each field f is read from `cfg.kt_<f>` when cfg has it."""
    return KTSettings(**{f.name: getattr(cfg, "kt_" + f.name) for f in fields(KTSettings)
                         if hasattr(cfg, "kt_" + f.name)})


# ----------------------------------------------------------------------------------- schedules
def teacher_probability(epoch, s: KTSettings | None = None):
    """COLLECT: probability that the teacher drives an exploration episode (reference schedule).

    p(e) = 0.9 for e < 50;  0.9 - (e - 50) * 0.8 / 50 for 50 <= e < 100;  0.1 for 100 <= e < 200;
    0 for e >= 200 (epochs counted from 0). Works on a scalar (returns float) or an array.
    """
    s = s or KTSettings()
    e = np.asarray(epoch, dtype=np.float64)
    if np.any(e < 0):
        raise ValueError(f"epoch must be >= 0 for the teacher schedule, got {epoch}.")
    span = max(s.teacher_decay_end - s.teacher_decay_start, 1)
    slope = (s.teacher_p_high - s.teacher_p_low) / span
    p = np.select(
        [e < s.teacher_decay_start, e < s.teacher_decay_end, e < s.teacher_stop],
        [s.teacher_p_high, s.teacher_p_high - (e - s.teacher_decay_start) * slope, s.teacher_p_low],
        0.0,
    )
    return float(p) if p.ndim == 0 else p


def exploration_noise(epoch, cfg=None, s: KTSettings | None = None) -> tuple[float, float]:
    """(noise_eps, random_eps) for the exploration episodes of `epoch` in a KT run ("increase noise early").

    With f = min(epoch / noise_decay_epochs, 1):
    noise_eps(e) = 0.3 + f (base_noise - 0.3),  random_eps(e) = 0.4 + f (base_random - 0.4),
    where the base values are `cfg.noise_eps` / `cfg.random_eps` (DDPGConfig: 0.2 / 0.3). Returns the
    base values when `s.early_noise` is off or `cfg.kt` exists and is empty (not a KT run).
    s defaults to `settings_from(cfg)`.
    """
    s = s or settings_from(cfg)
    base_noise = float(getattr(cfg, "noise_eps", ddpg.DDPGConfig.noise_eps))
    base_random = float(getattr(cfg, "random_eps", ddpg.DDPGConfig.random_eps))
    is_kt = getattr(cfg, "kt", "scratch") not in (None, "", "none")
    if not s.early_noise or not is_kt:
        return base_noise, base_random
    if epoch < 0:
        raise ValueError(f"epoch must be >= 0 for the noise schedule, got {epoch}.")
    f = min(epoch / max(s.noise_decay_epochs, 1), 1.0)
    return (s.noise_eps_start + f * (base_noise - s.noise_eps_start),
            s.random_eps_start + f * (base_random - s.random_eps_start))


def teacher_episodes(epoch, n: int, rng: np.random.Generator, s: KTSettings | None = None):
    """COLLECT: which of `n` exploration episodes the teacher drives, and which of those greedily.

    Per episode draw u ~ U(0, 1): the teacher drives it iff u < p_teacher(epoch); a teacher episode
    is deterministic (no exploration noise) with probability 0.05 (as the reference code).
    Returns (teacher bool[n], deterministic bool[n]); deterministic implies teacher.
    """
    s = s or KTSettings()
    teacher = rng.random(n) < teacher_probability(epoch, s)
    deterministic = teacher & (rng.random(n) < s.teacher_deterministic_p)
    return teacher, deterministic


# ----------------------------------------------------------------------------------- widening
def widen_first_layer(linear_state: dict, insert_at: int, n_new: int) -> dict:
    """Insert `n_new` zero input columns into an nn.Linear state dict before input `insert_at`.

    W [out, in] -> W' [out, in + n_new] = [W[:, :insert_at], 0, W[:, insert_at:]]; the bias is kept,
    so W' x' + b = W x + b whenever x' is x with any values inserted at the new positions.
    """
    w = torch.as_tensor(linear_state["weight"])
    if not 0 <= insert_at <= w.shape[1]:
        raise ValueError(f"cannot insert inputs at {insert_at} into a layer with {w.shape[1]} inputs.")
    zeros = torch.zeros(w.shape[0], n_new, dtype=w.dtype)
    out = dict(linear_state)
    out["weight"] = torch.cat([w[:, :insert_at], zeros, w[:, insert_at:]], dim=1)
    return out


def widen_network(state: dict, insert_at: int, n_new: int, prefix: str = "net.0.") -> dict:
    """A copy of an Actor/Critic state dict whose first layer (`net.0`) is widened (zero columns)."""
    first = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    wide = widen_first_layer(first, insert_at, n_new)
    out = {k: v.clone() if torch.is_tensor(v) else copy.deepcopy(v) for k, v in state.items()}
    out.update({prefix + k: v for k, v in wide.items()})
    return out


def transfer_normalizer(norm: ddpg.Normalizer, teacher_state: dict, n_shared: int,
                        carry_full: bool = True) -> None:
    """Give the student normalizer `norm` the teacher's statistics for its first `n_shared` dims.

    carry_full (our default): total sum, sum of squares and per-dimension count of dims [:n_shared]
    come from the teacher, so mean = sum / count and std = sqrt(max(eps^2, sumsq / count - mean^2))
    equal the teacher's and later updates continue the teacher's running averages.
    Otherwise (reference behaviour, ddpg_agent_rrc.py): only mean and std are overwritten; the sums stay
    fresh (count 1), so the student's first recompute_stats() replaces them with its own data.
    Dimensions >= n_shared keep the student's fresh state (mean 0, std 1).
    """
    if carry_full:
        state = norm.state_dict()
        for k in ("sum", "sumsq", "count"):  # sizes checked by ddpg.load_checkpoint
            src = np.asarray(teacher_state[k], dtype=np.float64).reshape(-1)
            state[k] = np.array(state[k], dtype=np.float64)
            state[k][:n_shared] = src[:n_shared]
        norm.load_state_dict(state)
        return
    mean, std = norm.mean.copy(), norm.std.copy()
    mean[:n_shared] = np.asarray(teacher_state["mean"], dtype=np.float64).reshape(-1)[:n_shared]
    std[:n_shared] = np.asarray(teacher_state["std"], dtype=np.float64).reshape(-1)[:n_shared]
    norm.mean, norm.std = mean, std
    # ddpg.Normalizer.normalize() reads float32 copies of mean / std
    norm._mean32, norm._std32 = mean.astype(np.float32), std.astype(np.float32)


# ----------------------------------------------------------------------------------- teachers
def load_teacher(path_or_ckpt, student_dims: dict | None = None, student_max_action: float | None = None,
                 what: str = "teacher") -> dict:
    """Load a teacher checkpoint (path or dict) and refuse it (ddpg.UsageError) if it cannot teach.

    The teacher must be a checkpoint of the position task (3-D goal) whose observation and action
    sizes (and max_action) equal the student's (41 and 9 for the Pro task); `what` names it in messages.
    """
    sd = student_dims or STUDENT_DIMS
    return ddpg.load_checkpoint(path_or_ckpt, what=what, task=TEACHER_TASK, max_action=student_max_action,
                                dims={"obs": sd["obs"], "goal": TEACHER_GOAL_DIM, "action": sd["action"]})


class Teacher:
    """Frozen position-task teacher acting in the Pro task: a = pi_T(o, g[..., :3]).

    Uses its own fixed normalizers (never updated). `act` mirrors ``ddpg.DDPG.act``: with exploration,
    a = clip(pi_T + noise_eps a_max N(0, I), +-a_max), replaced by U(-a_max, a_max)^9 with probability
    random_eps (reference _select_actions); so train.py can let either the teacher or the student drive.
    """

    def __init__(self, ckpt: dict):
        self.policy = ddpg.Policy.from_checkpoint(ckpt)
        self.max_action = float(ckpt["max_action"])
        self.goal_dim = TEACHER_GOAL_DIM

    def deterministic(self, obs: np.ndarray, g: np.ndarray) -> np.ndarray:
        """pi_T(o, g[:3]) for a batch [B, 41], [B, 7] (or single) of Pro states."""
        return self.policy.act(obs, np.asarray(g)[..., :TEACHER_GOAL_DIM])

    def act(self, obs, g, explore=False, noise_eps=None, random_eps=None, rng=None) -> np.ndarray:
        """Teacher action for Pro states; Gaussian + random-action exploration when `explore`."""
        a = self.deterministic(obs, g)
        if not explore:
            return a
        rng = rng if rng is not None else np.random.default_rng()
        noise_eps = ddpg.DDPGConfig.noise_eps if noise_eps is None else noise_eps
        random_eps = ddpg.DDPGConfig.random_eps if random_eps is None else random_eps
        m = self.max_action
        a = np.clip(a + noise_eps * m * rng.standard_normal(a.shape), -m, m)
        rand = rng.uniform(-m, m, size=a.shape)
        use_rand = rng.random(a.shape[:-1] + (1,)) < random_eps
        return np.where(use_rand, rand, a).astype(np.float32)

    def __call__(self, obs_dict: dict) -> np.ndarray:
        """Deterministic teacher action for one Pro env observation dict."""
        return self.deterministic(obs_dict["observation"], obs_dict["desired_goal"])


# ----------------------------------------------------------------------------------- students
def build_student(mode: str, teacher_ckpt, agent, s: KTSettings | None = None):
    """Prepare a fresh Pro-task `ddpg.DDPG` student in place for KT `mode`; return the teacher or None.

    actor-critic: actor, critic <- widened teacher nets; targets <- copies; normalizers carried.
    actor:        actor <- widened teacher actor; actor target <- copy; critic fresh; normalizers
                  carried.
    collect:      networks and normalizers untouched; returns the frozen `Teacher` that drives whole
                  exploration episodes with probability `teacher_probability(epoch)`.
    scratch:      nothing (teacher_ckpt may be None).
    Optimizers stay fresh (Adam moments zero); parameters are copied in place so they remain valid.
    """
    s = s or KTSettings()
    if mode not in MODES:
        raise ddpg.UsageError(f"unknown KT mode {mode!r}; choose one of {', '.join(MODES)}.")
    if mode == "scratch":
        return None
    if teacher_ckpt is None:
        raise ddpg.UsageError(f"KT mode {mode!r} needs a teacher; pass --teacher CKPT (a position-task "
                              "checkpoint).")
    dims = agent.dims
    if dims["goal"] != STUDENT_DIMS["goal"]:
        raise ddpg.UsageError(f"the student has a {dims['goal']}-D goal but knowledge transfer builds a "
                              f"Pro-task student ({STUDENT_DIMS['goal']}-D goal); "
                              "make the agent with --task pro.")
    ckpt = load_teacher(teacher_ckpt, dims, agent.max_action)
    if mode == "collect":
        return Teacher(ckpt)
    obs, g_t, n_new = dims["obs"], TEACHER_GOAL_DIM, STUDENT_DIMS["goal"] - TEACHER_GOAL_DIM
    nets = [("actor", "actor_target")] + ([("critic", "critic_target")] if mode == "actor-critic"
                                          else [])
    for name, target in nets:
        wide = widen_network(ckpt[name], obs + g_t, n_new)
        try:
            getattr(agent, name).load_state_dict(wide)
        except RuntimeError:
            raise ddpg.UsageError(f"the teacher's {name} has a different architecture (hidden sizes) "
                                  "from the student's; both must be ddpg.py networks of the same "
                                  "size.") from None
        getattr(agent, target).load_state_dict(getattr(agent, name).state_dict())
    transfer_normalizer(agent.o_norm, ckpt["o_norm"], obs, s.carry_normalizer)
    transfer_normalizer(agent.g_norm, ckpt["g_norm"], g_t, s.carry_normalizer)
    return None


# ----------------------------------------------------------------------------------- inspection
def network_origin(agent, teacher_ckpt: dict) -> dict:
    """Which parts of `agent` equal the (widened) teacher's: {name: True if from the teacher}."""
    obs = agent.dims["obs"]
    n_new = STUDENT_DIMS["goal"] - TEACHER_GOAL_DIM
    out = {}
    for name, src in (("actor", "actor"), ("actor_target", "actor"), ("critic", "critic"),
                      ("critic_target", "critic")):
        wide = widen_network(teacher_ckpt[src], obs + TEACHER_GOAL_DIM, n_new)
        mine = getattr(agent, name).state_dict()
        out[name] = all(k in mine and mine[k].shape == v.shape and torch.equal(mine[k], v)
                        for k, v in wide.items())
    for name, n in (("o_norm", obs), ("g_norm", TEACHER_GOAL_DIM)):
        mine, theirs = getattr(agent, name).state_dict(), teacher_ckpt[name]
        out[name] = all(np.array_equal(np.asarray(mine[k], dtype=np.float64)[:n],
                                       np.asarray(theirs[k], dtype=np.float64)[:n])
                        for k in ("mean", "std"))
    return out


def sample_states(n: int, source: str, rng: np.random.Generator, teacher_ckpt: dict | None = None):
    """`n` Pro training states (obs [n, 41], g [n, 7]).

    source 'env': observations and goals of exploration episodes (uniform random actions) in the
    real Pro env (env.make('pro')); 'random': o ~ mean_T + 2 std_T N(0, I) around the teacher's
    normalizer statistics, g_xyz likewise, quaternion uniform on S^3.
    """
    if source == "env":
        import env as env_mod

        e = env_mod.make("pro")
        obs, goals = [], []
        while len(obs) < n:
            o, _ = e.reset(seed=int(rng.integers(2**31)))
            done = False
            while not done and len(obs) < n:
                obs.append(o["observation"])
                goals.append(o["desired_goal"])
                o, _, term, trunc, _ = e.step(e.action_space.sample())
                done = term or trunc
        e.close()
        return np.asarray(obs, dtype=np.float64), np.asarray(goals, dtype=np.float64)
    mean_o = np.asarray(teacher_ckpt["o_norm"]["mean"], dtype=np.float64)
    std_o = np.asarray(teacher_ckpt["o_norm"]["std"], dtype=np.float64)
    mean_g = np.asarray(teacher_ckpt["g_norm"]["mean"], dtype=np.float64)
    std_g = np.asarray(teacher_ckpt["g_norm"]["std"], dtype=np.float64)
    obs = mean_o + 2.0 * std_o * rng.standard_normal((n, mean_o.size))
    xyz = mean_g + 2.0 * std_g * rng.standard_normal((n, TEACHER_GOAL_DIM))
    q = rng.standard_normal((n, 4))
    return obs, np.concatenate([xyz, q / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)


def fresh_student(teacher_ckpt: dict, seed: int = 0):
    """A freshly initialised Pro-task DDPG student (41-D obs, 7-D goal, 9-D action) for inspection."""
    torch.manual_seed(seed)
    dims = teacher_ckpt["dims"]
    return ddpg.DDPG(dims["obs"], STUDENT_DIMS["goal"], dims["action"], float(teacher_ckpt["max_action"]),
                     ddpg.DDPGConfig())  # reward_bounds only clamp updates, never run here


def main(argv=None) -> int:
    """CLI: build a student in each mode; print max |a_student - a_teacher| and network origins."""
    p = argparse.ArgumentParser(description="Build a Pro-task student from a position-task teacher in "
                                "each KT mode and compare its first actions with the teacher's.")
    p.add_argument("teacher", help="position-task teacher checkpoint (train.py --task position)")
    p.add_argument("--states", type=int, default=1000, help="number of sampled training states")
    p.add_argument("--source", choices=("env", "random"), default="env",
                   help="states from Pro env exploration episodes, or random around the teacher's "
                        "normalizer statistics")
    p.add_argument("--seed", type=int, default=0, help="seed for states and student initialisation")
    p.add_argument("--discard-normalizer", action="store_true",
                   help="reference behaviour: copy only the teacher's normalizer mean/std")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.states < 1:
        p.error("--states must be >= 1.")
    try:
        ckpt = load_teacher(args.teacher)
    except ddpg.UsageError as e:
        p.error(str(e))
    rng = np.random.default_rng(args.seed)
    obs, g = sample_states(args.states, args.source, rng, ckpt)
    a_teacher = Teacher(ckpt).deterministic(obs, g)
    s = KTSettings(carry_normalizer=not args.discard_normalizer)
    print(f"teacher {args.teacher} (epoch {ckpt.get('epoch')}), {args.states} {args.source} states")
    for mode in MODES:
        agent = fresh_student(ckpt, args.seed)
        teacher = build_student(mode, ckpt, agent, s)
        a_student = np.asarray(agent.act(obs, g, explore=False), dtype=np.float64)
        diff = float(np.max(np.abs(a_student - a_teacher)))
        origin = network_origin(agent, ckpt)
        parts = " ".join(f"{k}={'teacher' if v else 'fresh'}" for k, v in origin.items())
        extra = " driver=teacher(p=teacher_probability(epoch))" if teacher is not None else ""
        print(f"{mode:13s} max|a_student - a_teacher| = {diff if diff == 0 else f'{diff:.3g}'}  "
              f"{parts}{extra}")
    ps = ", ".join(f"{e}: {teacher_probability(e, s):.3g}" for e in (0, 49, 50, 75, 99, 100, 199, 200))
    ns = ", ".join("{}: {:.3g}/{:.3g}".format(e, *exploration_noise(e, None, s)) for e in (0, 25, 50))
    print(f"schedules: collect p_teacher(epoch) {ps}; KT noise_eps/random_eps(epoch) {ns}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
