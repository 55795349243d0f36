"""Hindsight Experience Replay: an episode replay buffer and the 'future' relabelling strategy.

Paper, section "Learning algorithm" (subsections "Hindsight Experience Replay", "Rewards and HER"
and "Goal trajectories"), as the authors' reference code her_modules/her.py and replay_buffer.py.

A transition (s_t, g_t, a_t, r_t, s_{t+1}, g_{t+1}) is drawn uniformly from the stored episodes.
With probability future_p = 1 - 1/(1 + replay_k) (= 0.8 for replay_k = 4) its goal is replaced by
an achieved goal from later in the same episode ('future' strategy):

    T_end    = window * ceil((t + 1) / window)        (end of the window in which g_t is active,
                                                       capped at T)
    future_t ~ U{t + 1, ..., T_end}                    (T_end included: ag[T_end] is the pose
                                                       right after the last action under g_t)
    g'_t     = ag[future_t]  on the components where relabel_mask is True, g_t elsewhere

so a relabelled goal never comes from another goal's window ("we only sample future achieved goals
g' from the period of time in which g was active"), and on the position task (mask [T, T, F]) the
hindsight goal is (g'_xy, g_z). The next goal is always the current one, g_{t+1} := g_t
("Goal trajectories"), and the rewards of the whole minibatch are recomputed in one vectorised call
r_t = reward_fn(ag_{t+1}, g'_t, None) (Eq. 3-6, whichever the env uses). future_p = 0 switches HER
off (the paper's "without HER" curves).

Works for any goal-conditioned Gymnasium env with the Dict observation and a vectorised
compute_reward (the gymnasium-robotics convention): envs without `relabel_mask` / `goal_window`
relabel every goal component within the whole episode (window = T).

Sampling reads only the sampled rows (fancy indexing with index arrays), so its cost does not
depend on how full the buffer is.

A worker's buffer can be kept on disk across runs (save_buffer / load_buffer): one chunk file per
epoch with the episodes stored in it, replayed in order on resume.

Run `python her.py --benchmark` to print the sampling speed for a few buffer fills.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

KEYS = ("obs", "ag", "g", "actions")
CHUNK, SNAPSHOT = "chunk-", "snapshot-"  # file name prefixes of a stored buffer (see save_buffer)


def future_p_from_replay_k(replay_k):
    """future_p = 1 - 1 / (1 + replay_k): replay_k = 4 -> 0.8 (HER paper, Andrychowicz et al. 2017)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


def env_her_params(env, T):
    """(relabel_mask, goal_window) of a goal-conditioned env; defaults relabel all, window = T.

    The cube env exposes `relabel_mask` (bool per goal component) and `goal_window` (agent steps
    per goal) on `env.unwrapped`; any other env relabels every component within the whole episode.
    """
    base = getattr(env, "unwrapped", env)
    mask = getattr(base, "relabel_mask", None)
    window = getattr(base, "goal_window", None)
    return (None if mask is None else np.asarray(mask, dtype=bool)), (T if window is None else int(window))


def sample_her_transitions(episodes, batch_size, future_p, relabel_mask, goal_window, reward_fn,
                           rng, n_episodes=None):
    """Sample `batch_size` transitions from `episodes` with HER 'future' relabelling.

    episodes: dict of arrays obs [N, T+1, obs], ag [N, T+1, G], g [N, T, G], actions [N, T, act]
        (only the first `n_episodes` rows are used, default all N; nothing is copied but the
        sampled rows).
    future_p: probability that a sampled transition's goal is relabelled (0 = no HER).
    relabel_mask: bool array [G], True where the goal component may be replaced (None = all).
    goal_window: agent steps during which one goal is active (None = T, the whole episode).
    reward_fn: vectorised reward, reward_fn(ag_next [B, G], g [B, G], None) -> [B].
    rng: np.random.Generator.

    Returns dict(obs, ag, g, actions, obs_next, ag_next, g_next, r) with leading dim batch_size,
    r of shape [batch_size] (float32), g_next == g, plus `her` (bool [B], which were relabelled)
    and the indices `ep`, `t`, `future_t` (for tests and diagnostics).
    """
    obs, ag, g, actions = (episodes[k] for k in KEYS)
    n = len(actions) if n_episodes is None else int(n_episodes)
    if n <= 0:
        raise ValueError("the replay buffer is empty; store at least one episode before sampling.")
    T = actions.shape[1]
    window = T if goal_window is None else int(goal_window)
    if window <= 0:
        raise ValueError(f"goal_window must be a positive number of steps, got {goal_window}; "
                         "fix the env's goal_window.")
    ep = rng.integers(0, n, size=batch_size)
    t = rng.integers(0, T, size=batch_size)
    out = {
        "obs": obs[ep, t],
        "ag": ag[ep, t],
        "g": g[ep, t],  # fancy indexing: a fresh [B, G] array, safe to modify in place
        "actions": actions[ep, t],
        "obs_next": obs[ep, t + 1],
        "ag_next": ag[ep, t + 1],
    }
    # 'future' strategy restricted to the window of the active goal (paper, "Goal trajectories").
    her = rng.random(batch_size) < future_p
    t_end = np.minimum(window * ((t + window) // window), T)  # = window * ceil((t+1)/window)
    future_t = t + 1 + np.floor(rng.random(batch_size) * (t_end - t)).astype(np.int64)
    future_t = np.minimum(future_t, t_end)  # guards against U rounding up to 1.0
    idx = np.flatnonzero(her)
    if idx.size:
        future_ag = ag[ep[idx], future_t[idx]]
        if relabel_mask is None:
            out["g"][idx] = future_ag
        else:
            mask = np.asarray(relabel_mask, dtype=bool)
            sub = out["g"][idx]
            sub[:, mask] = future_ag[:, mask]
            out["g"][idx] = sub
    out["g_next"] = out["g"].copy()  # g_{t+1} := g_t (paper, "Goal trajectories")
    out["r"] = np.asarray(reward_fn(out["ag_next"], out["g"], None), dtype=np.float32).reshape(batch_size)
    out["her"] = her
    out["ep"], out["t"], out["future_t"] = ep, t, np.where(her, future_t, -1)
    return out


class ReplayBuffer:
    """Episode replay buffer of one worker (reference replay_buffer.py): capacity size // T episodes.

    store() writes whole episodes; when the buffer is full each new episode overwrites a slot drawn
    uniformly at random (the reference's behaviour, not FIFO). Buffers are never shared between
    workers (paper, "Train, test, and evaluate").
    """

    def __init__(self, T, obs_dim, goal_dim, act_dim, size=1_000_000, rng=None, dtype=np.float32):
        self.T = int(T)
        self.capacity = max(1, int(size) // self.T)
        self.rng = np.random.default_rng() if rng is None else rng
        self.data = {
            "obs": np.zeros((self.capacity, self.T + 1, obs_dim), dtype),
            "ag": np.zeros((self.capacity, self.T + 1, goal_dim), dtype),
            "g": np.zeros((self.capacity, self.T, goal_dim), dtype),
            "actions": np.zeros((self.capacity, self.T, act_dim), dtype),
        }
        self.n_episodes = 0
        self.unsaved = []
        """slot indices written since the last save_buffer (each store() adds one array)"""

    @property
    def n_transitions(self):
        """Stored transitions: n_episodes * T."""
        return self.n_episodes * self.T

    def _slots(self, k):
        """Indices for k new episodes: free slots first, then uniformly random occupied ones."""
        free = min(k, self.capacity - self.n_episodes)
        slots = np.arange(self.n_episodes, self.n_episodes + free)
        if k > free:
            slots = np.concatenate([slots, self.rng.integers(0, self.capacity, size=k - free)])
        self.n_episodes += free
        return slots

    def store(self, episodes):
        """Store a batch of episodes: dict obs [B,T+1,obs], ag [B,T+1,G], g [B,T,G], actions [B,T,act]."""
        arrays = {k: np.asarray(episodes[k]) for k in KEYS}
        b = arrays["actions"].shape[0]
        for k in KEYS:
            want = (b,) + self.data[k].shape[1:]
            if arrays[k].shape != want:
                raise ValueError(f"episode array '{k}' has shape {arrays[k].shape} but the buffer "
                                 f"expects {want}; store dicts of [B, T(+1), dim] arrays.")
        slots = self._slots(b)
        for k in KEYS:
            self.data[k][slots] = arrays[k]
        self.unsaved.append(slots)

    def sample(self, batch_size, future_p=0.8, relabel_mask=None, goal_window=None, reward_fn=None,
               rng=None):
        """HER minibatch from the filled part of the buffer (see sample_her_transitions)."""
        if reward_fn is None:
            raise ValueError("sample() needs reward_fn, e.g. env.unwrapped.compute_reward.")
        return sample_her_transitions(self.data, batch_size, future_p, relabel_mask, goal_window,
                                      reward_fn, self.rng if rng is None else rng, self.n_episodes)


# ---------------------------------------------------------------------------------- persistence
# A worker's buffer lives on disk as a folder of chunk files, one per epoch: the slots written
# in that epoch and their episodes (float32, so the learner sees exactly the stored values).
# Replaying the chunks in order rebuilds the buffer. Each file is written to a temporary name and
# renamed, so a stop at any moment leaves only whole chunks. A snapshot of the whole buffer
# replaces the chunks once they hold more than twice its capacity (disk stays bounded).

def _atomic_savez(path, **arrays):
    """np.savez to `path` via a temporary file in the same folder and os.replace; a failed write
    (OSError: no space, permissions) leaves no file behind and is raised."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def _remove(path):
    """Delete a file if possible (a file that cannot be removed is skipped on load anyway)."""
    try:
        path.unlink()
    except OSError:
        pass


def _epoch_files(folder, prefix):
    """{epoch: path} of the chunk or snapshot files in `folder`."""
    return {int(f.name[len(prefix):-4]): f for f in folder.glob(f"{prefix}*.npz")}


def buffer_meta(buffer, **extra):
    """What a stored buffer must match to be reloaded: shapes, capacity and the caller's task."""
    return {"T": buffer.T, "capacity": buffer.capacity,
            **{f"{k}_shape": list(v.shape[1:]) for k, v in buffer.data.items()}, **extra}


def save_buffer(buffer, folder, epoch, meta):
    """Append the episodes stored since the last save as chunk `epoch`; returns MB written.

    Files of epoch >= `epoch` (left by a run stopped before its checkpoint) are replaced, and
    files made obsolete by a snapshot of an earlier epoch (whose checkpoint exists by now) removed.
    A failed write raises OSError and keeps the episodes as unsaved: the next save writes them.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "meta.json").write_text(json.dumps(meta))
    chunks, snaps = _epoch_files(folder, CHUNK), _epoch_files(folder, SNAPSHOT)
    for e, f in [*chunks.items(), *snaps.items()]:
        if e >= epoch:
            _remove(f)
    last = max((e for e in snaps if e < epoch), default=-1)
    for e, f in [*chunks.items(), *snaps.items()]:
        if e < last or (e == last and f.name.startswith(CHUNK)):
            _remove(f)
    slots = np.concatenate(buffer.unsaved) if buffer.unsaved else np.zeros(0, np.int64)
    slots = np.unique(slots)  # a slot written twice holds its last episode, read from the buffer
    pending = sum(_chunk_len(f) for e, f in chunks.items() if last < e < epoch)
    if pending + len(slots) > 2 * buffer.capacity:  # snapshot: the whole filled buffer
        slots, prefix = np.arange(buffer.n_episodes), SNAPSHOT
    else:
        prefix = CHUNK
    path = folder / f"{prefix}{epoch:05d}.npz"
    _atomic_savez(path, slots=slots, **{k: v[slots] for k, v in buffer.data.items()})
    buffer.unsaved = []
    return path.stat().st_size / 1e6


def _chunk_len(path):
    """Episodes in a stored file (0 for one that cannot be read)."""
    try:
        with np.load(path) as z:
            return len(z["slots"])
    except Exception:  # noqa: BLE001 - a damaged file holds no usable episodes
        return 0


def _read_file(path, buffer):
    """(slots, arrays) of one stored file, or (None, why) when it is damaged or does not fit."""
    try:
        with np.load(path) as z:
            missing = [k for k in ("slots", *KEYS) if k not in z.files]
            if missing:
                return None, f"no array '{missing[0]}'"
            slots, arrays = z["slots"], {k: z[k] for k in KEYS}
    except Exception:  # noqa: BLE001 - truncated, not a zip, unreadable: all mean a damaged file
        return None, "not a readable archive"
    if slots.ndim != 1 or not np.issubdtype(slots.dtype, np.integer) or (
            len(slots) and (slots.min() < 0 or slots.max() >= buffer.capacity)):
        return None, "slot indices outside this buffer"
    for k in KEYS:
        want = (len(slots),) + buffer.data[k].shape[1:]
        if arrays[k].shape != want:
            return None, f"'{k}' has shape {arrays[k].shape}, not {want}"
    return slots, arrays


def load_buffer(buffer, folder, epoch, meta):
    """Refill `buffer` from the files of epochs <= `epoch`; returns (episodes restored, message).

    Restores nothing (0 and a sentence saying why) when the folder is missing or was written for
    another buffer shape, capacity or task (`meta`, see buffer_meta). A damaged file (truncated, not
    an archive, wrong arrays or sizes, unreadable) is skipped and named in the message; the episodes
    kept move to the front of the buffer and one snapshot replaces the files, so the folder is
    whole again.
    """
    folder = Path(folder)
    try:
        saved = json.loads((folder / "meta.json").read_text())
    except FileNotFoundError:
        return 0, f"no stored replay buffer in {folder}; it refills from new episodes."
    except (OSError, ValueError):
        return 0, f"the stored replay buffer in {folder} has an unreadable meta.json; it refills."
    if saved != meta:
        diff = ", ".join(f"{k} {saved.get(k)} != {v}" for k, v in meta.items() if saved.get(k) != v)
        return 0, f"the stored replay buffer in {folder} does not fit this run ({diff}); it refills."
    snaps = {e: f for e, f in _epoch_files(folder, SNAPSHOT).items() if e <= epoch}
    start = max(snaps, default=-1)
    files = ([snaps[start]] if snaps else []) + [
        f for e, f in sorted(_epoch_files(folder, CHUNK).items()) if start < e <= epoch]
    filled, skipped = np.zeros(buffer.capacity, bool), []
    for f in files:
        slots, arrays = _read_file(f, buffer)
        if slots is None:
            skipped.append(f"{f} ({arrays})")
            continue
        for k in KEYS:
            buffer.data[k][slots] = arrays[k]
        filled[slots] = True
    n = int(filled.sum())
    if not filled[:n].all():  # holes left by a skipped file: the kept episodes move to the front
        keep = np.flatnonzero(filled)
        for k in KEYS:
            buffer.data[k][:n] = buffer.data[k][keep]
    buffer.n_episodes, buffer.unsaved = n, []
    if not skipped:
        return n, f"restored {n} episodes from {folder}."
    note = _rewrite(buffer, folder, epoch, files)
    kept = f"restored {n} episodes from the other files" if n else "nothing else was readable, so it refills"
    return n, f"skipped damaged {', '.join(skipped)}; {kept}{note}."


def _rewrite(buffer, folder, epoch, old_files):
    """Replace the stored files by one snapshot of the buffer at `epoch`; '' or why it could not."""
    path = folder / f"{SNAPSHOT}{epoch:05d}.npz"
    try:
        _atomic_savez(path, slots=np.arange(buffer.n_episodes),
                      **{k: v[: buffer.n_episodes] for k, v in buffer.data.items()})
    except OSError as e:
        return f" (the folder could not be rewritten: {e.strerror or e})"
    for f in old_files:
        if f != path:
            _remove(f)
    return ""


def _benchmark():
    """Sampling speed (batch 256, position-task shapes) at several buffer fills."""
    rng = np.random.default_rng(0)
    T, G = 90, 3
    buf = ReplayBuffer(T, 41, G, 9, size=1_000_000, rng=rng)
    mask = np.array([True, True, False])

    def reward_fn(ag, g, info):
        return -(np.linalg.norm(ag[..., :2] - g[..., :2], axis=-1) > 0.02).astype(np.float32)

    results = {}
    for fill in (100, 1000, buf.capacity):
        while buf.n_episodes < fill:  # fill in chunks of at most 1000 episodes (memory)
            k = min(1000, fill - buf.n_episodes)
            buf.store({"obs": rng.random((k, T + 1, 41), np.float32),
                       "ag": rng.random((k, T + 1, G), np.float32),
                       "g": rng.random((k, T, G), np.float32),
                       "actions": rng.random((k, T, 9), np.float32)})
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            buf.sample(256, 0.8, mask, 30, reward_fn)
        results[f"samples_per_s_{fill}_episodes"] = round(n / (time.perf_counter() - t0), 1)
    print(json.dumps(results))


def main(argv=None):
    p = argparse.ArgumentParser(description="HER replay buffer ('future' strategy). "
                                "Import it; run with --benchmark to time sampling.")
    p.add_argument("--benchmark", action="store_true", help="print sampling speed per buffer fill")
    args = p.parse_args(argv)
    if args.benchmark:
        _benchmark()
    else:
        p.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
