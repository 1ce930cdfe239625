"""episodes.py — seeded rollouts, the paper's evaluation metrics, temporal ensembling and the demo file format.

Owns: `rollout` (one episode, optionally keeping every observation), `evaluate` (the paper's protocol: episode i
starts from env.reset(seed=seed + i, options={"box_index": i % n_boxes}), so every policy sees the same starts),
the metrics of Sec. V / reference voxel-serl.md §11-§12 (`smoothness`, `summarize`), `TemporalEnsemble` (Eq. 4)
and the demonstration file (`save_demos` / `load_demos`, format "suction-serl-demos-v1").
It must not touch the env's internals: it only calls reset/step (and `render` through a caller's `record` hook).

A policy is any object with `reset(seed=None)` and `act(obs: dict) -> (7,) float32` (unbatched obs).
"""
from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np
from tqdm import tqdm

from backend import ACTION_DIM, HZ
from files import atomic_write, atomic_write_json

SUCCESS_REWARD = 50.0                     # an episode succeeded when its last reward > 50 (reference §12)
TE_WEIGHTS = (0.5, 0.3, 0.2, 0.1)         # temporal-ensemble weights, newest first (paper Eq. 4); sum 1.1
MOTION_DIMS = 6                           # smoothness uses the 6 motion dims, not suction (reference §11)
DEMO_FORMAT = "suction-serl-demos-v1"     # the `format` entry of every demo file


# ---------------------------------------------------------------------------------------------- metrics
def smoothness(actions: np.ndarray) -> float:
    """Action smoothness d of one trajectory, as the paper's results_calculation.py computes it (reference §11):
    for each of the 6 motion dims the L2 norm over time of the first differences, then the mean over dims.
    actions: (T, 7). Lower is smoother; 0 for T < 2."""
    a = np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM)[:, :MOTION_DIMS]
    if len(a) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(a, axis=0), axis=0).mean())   # (T-1, 6) -> (6,) -> scalar


def action_difference(actions: np.ndarray) -> float:
    """The paper's Sec. V-D text formula d = sum_t ||a_t - a_{t-1}||_2 over all 7 dims (reported alongside)."""
    a = np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM)
    if len(a) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum())


def _std(x) -> float:
    """Population std (numpy default, as the reference's np.std); NaN for an empty list."""
    return float(np.std(x)) if len(x) else float("nan")


def summarize(rows: list[dict]) -> dict:
    """Aggregate per-episode rows the way results_calculation.py builds Table III (reference §12):
    success = mean success; return_mean / time_mean over ALL episodes; return_std / time_std over the
    SUCCESSFUL episodes only (NaN when none succeeded); the *_std_all variants over all episodes."""
    ret = np.array([r["return"] for r in rows], dtype=np.float64)
    tim = np.array([r["time"] for r in rows], dtype=np.float64)
    ok = np.array([r["success"] for r in rows], dtype=bool)
    n = len(rows)
    return dict(
        success_rate=float(ok.mean()) if n else 0.0,
        return_mean=float(ret.mean()) if n else float("nan"),
        return_std=_std(ret[ok]),
        time_mean=float(tim.mean()) if n else float("nan"),
        time_std=_std(tim[ok]),
        return_std_all=_std(ret),
        time_std_all=_std(tim),
        smoothness=float(np.mean([r["smoothness"] for r in rows])) if n else float("nan"),
        action_difference=float(np.mean([r["action_difference"] for r in rows])) if n else float("nan"),
        episodes=n,
        rows=rows,
    )


# ---------------------------------------------------------------------------------- temporal ensembling
class TemporalEnsemble:
    """Wraps a policy: executes a_t = [a^s_t, a^s_{t-1}, a^s_{t-2}, a^s_{t-3}] . w (paper Eq. 4, reference §11).

    As in the reference: the weights (0.5, 0.3, 0.2, 0.1) sum to 1.1 and are NOT normalised (normalize=True
    divides by their sum), the buffer is zeroed at reset (step 0 executes 0.5 a_0), all 7 dims are ensembled,
    suction included. Evaluation only."""

    def __init__(self, policy, weights=TE_WEIGHTS, normalize: bool = False):
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 1 or len(w) == 0:
            raise ValueError(f"TemporalEnsemble: weights must be a non-empty 1-D sequence, got {weights!r}")
        self.policy = policy
        self.weights = w / w.sum() if normalize else w
        self.buffer = np.zeros((len(w), ACTION_DIM))   # (K, 7), newest first

    def reset(self, seed: int | None = None):
        self.buffer[:] = 0.0
        self.policy.reset(seed=seed)

    def act(self, obs: dict) -> np.ndarray:
        a = np.asarray(self.policy.act(obs), dtype=np.float64).reshape(ACTION_DIM)
        self.buffer = np.roll(self.buffer, 1, axis=0)
        self.buffer[0] = a
        return (self.weights @ self.buffer).astype(np.float32)   # (K,) . (K, 7) -> (7,)

    def __getattr__(self, name):                   # expose the wrapped policy's attributes (e.g. obs_keys)
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)


# ------------------------------------------------------------------------------------------------ rollout
def n_boxes(env) -> int:
    """How many boxes the env cycles through (env.unwrapped.n_boxes, or its backend's)."""
    u = env.unwrapped
    n = getattr(u, "n_boxes", None)
    if n is None and getattr(u, "backend", None) is not None:
        n = getattr(u.backend, "n_boxes", None)
    if n is None:
        raise ValueError(f"{type(u).__name__}: env has no n_boxes (needed for the seeded box cycle)")
    return int(n)


def _copy_obs(obs: dict) -> dict:
    return {k: np.array(v, copy=True) for k, v in obs.items()}


def rollout(policy, env, seed: int | None = None, options: dict | None = None, keep_obs: bool = False,
            record=None, episode: int = 0, max_steps: int | None = None) -> dict:
    """Run one episode. Returns a dict with actions (T, 7) float32 (clipped to [-1, 1], as the env executes
    them), rewards (T,), terminated/truncated (T,) bool, success, return, steps, time (sim s), box, last info,
    and obs {key: (T+1, ...)} if keep_obs. `record(episode, t, obs, action, reward, info)` is called after
    reset (t=0, action=None, reward=None) and after every step (t = step count). `policy.reset(seed=seed)`
    is called first so a stochastic policy is reproducible per episode."""
    policy.reset(seed=seed)
    obs, info = env.reset(seed=seed, options=options)
    obs_log = {k: [np.array(v, copy=True)] for k, v in obs.items()} if keep_obs else None
    if record is not None:
        record(episode, 0, obs, None, None, info)
    actions, rewards, terms, truncs = [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        a = np.clip(np.asarray(policy.act(obs), dtype=np.float32).reshape(ACTION_DIM), -1.0, 1.0)
        obs, r, terminated, truncated, info = env.step(a)
        if max_steps is not None and len(actions) + 1 >= max_steps:
            truncated = True
        actions.append(a)
        rewards.append(float(r))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if keep_obs:
            for k, v in obs.items():
                obs_log[k].append(np.array(v, copy=True))
        if record is not None:
            record(episode, len(actions), obs, a, float(r), info)
    acts = np.asarray(actions, dtype=np.float32).reshape(-1, ACTION_DIM)
    success = bool(info.get("success", False)) or (len(rewards) > 0 and rewards[-1] > SUCCESS_REWARD)
    out = dict(actions=acts, rewards=np.asarray(rewards, dtype=np.float32),
               terminated=np.asarray(terms, dtype=bool), truncated=np.asarray(truncs, dtype=bool),
               success=success, steps=len(actions), time=len(actions) / HZ,
               box=str(info.get("box", "")), info=info)
    out["return"] = float(np.sum(out["rewards"], dtype=np.float64))
    if keep_obs:
        out["obs"] = {k: np.stack(v) for k, v in obs_log.items()}
    return out


def episode_row(i: int, seed: int, ep: dict) -> dict:
    """The per-episode row evaluate() reports (JSON-friendly)."""
    info = ep["info"]
    return dict(episode=i, seed=seed, box=ep["box"], success=ep["success"], **{"return": ep["return"]},
                steps=ep["steps"], time=ep["time"], smoothness=smoothness(ep["actions"]),
                action_difference=action_difference(ep["actions"]),
                force_truncated=bool(info.get("force_truncated", False)),
                seal_fail=str(info.get("seal_fail", "")))


def evaluate(policy, env, episodes: int = 30, seed: int = 0, temporal_ensemble: bool = False,
             progress: bool = True, record=None) -> dict:
    """The paper's evaluation protocol (Sec. V, reference §12): `episodes` episodes, episode i from
    env.reset(seed=seed + i, options={"box_index": i % n_boxes}) and policy.reset(seed=seed + i).
    Returns summarize(rows): success_rate (0..1), return_mean, return_std, time_mean, time_std (sim s),
    smoothness (mean d), episodes, rows. `record` is passed to rollout (video / plots)."""
    if episodes < 1:
        raise ValueError(f"evaluate: episodes must be >= 1, got {episodes}")
    pol = TemporalEnsemble(policy) if temporal_ensemble else policy
    n_box = n_boxes(env)
    rows = []
    it = range(episodes)
    bar = None
    if progress:
        bar = tqdm(it, desc="evaluate", unit="ep", leave=False)
        it = bar
    for i in it:
        ep = rollout(pol, env, seed=seed + i, options={"box_index": i % n_box}, record=record, episode=i)
        rows.append(episode_row(i, seed + i, ep))
        if bar is not None:
            bar.set_postfix(success=f"{np.mean([r['success'] for r in rows]):.2f}")
    return summarize(rows)


# ---------------------------------------------------------------------------------------------- demo I/O
_TRANSITION_KEYS = {  # key -> (dtype, trailing shape)
    "actions": (np.float32, (ACTION_DIM,)),
    "rewards": (np.float32, ()),
    "terminated": (np.bool_, ()),
    "truncated": (np.bool_, ()),
}
_EPISODE_KEYS = {"episode_lengths": (np.int64, ()), "success": (np.bool_, ())}


def save_demos(path: str, episodes: list[dict], meta: dict) -> str:
    """Write episodes (each as rollout(..., keep_obs=True) returns: obs {key: (T+1, ...)}, actions (T, 7),
    rewards, terminated, truncated (T,), success) to `path` as the "suction-serl-demos-v1" .npz, atomically
    (temp file in the same directory + os.replace). meta (JSON-able) gets "obs" (the keys) filled in.
    Returns the path."""
    if not episodes:
        raise ValueError(f"{path}: no episodes to save")
    keys = sorted(episodes[0]["obs"])
    arrays: dict[str, np.ndarray] = {}
    for k in keys:
        parts = []
        for j, ep in enumerate(episodes):
            if sorted(ep["obs"]) != keys:
                raise ValueError(f"{path}: episode {j} has obs keys {sorted(ep['obs'])}, episode 0 has {keys}")
            parts.append(np.asarray(ep["obs"][k]))
        arrays["obs." + k] = np.concatenate(parts)                       # (sum_i (T_i + 1), ...)
    for k, (dt, shape) in _TRANSITION_KEYS.items():
        arrays[k] = np.concatenate([np.asarray(ep[k], dtype=dt).reshape((-1,) + shape) for ep in episodes])
    lengths = np.array([len(ep["actions"]) for ep in episodes], dtype=np.int64)
    for j, ep in enumerate(episodes):
        for k in keys:
            if len(ep["obs"][k]) != lengths[j] + 1:
                raise ValueError(f"{path}: episode {j} has {len(ep['obs'][k])} '{k}' observations "
                                 f"for {lengths[j]} actions (need T + 1)")
    arrays["episode_lengths"] = lengths
    arrays["success"] = np.array([bool(ep["success"]) for ep in episodes], dtype=bool)
    meta = dict(meta, obs=keys)
    arrays["format"] = np.array(DEMO_FORMAT)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def _space_items(obs_space) -> dict:
    """{key: (shape, dtype)} of a gymnasium Dict space (or a plain dict of Box spaces)."""
    spaces = getattr(obs_space, "spaces", obs_space)
    return {k: (tuple(s.shape), np.dtype(s.dtype)) for k, s in spaces.items()}


def load_demos(path: str, obs_space=None) -> dict:
    """Read and validate a demo file. Returns dict(meta, obs {key: (N_obs, ...)}, actions (N, 7), rewards,
    terminated, truncated (N,), episode_lengths (E,), success (E,), obs_index (N,) and next_obs_index (N,)
    int64: transition j is (obs[obs_index[j]], actions[j], rewards[j], obs[next_obs_index[j]], ...)).
    With obs_space (the env's gymnasium Dict), every key of the space must be in the file with the same shape
    and dtype; extra keys in the file are dropped. Any problem -> ValueError("<file>: <what is wrong>"),
    one line; a missing file -> FileNotFoundError."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such demo file")

    def bad(msg):
        return ValueError(f"{path}: {msg}".replace("\n", " "))

    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":
        raise bad(f"not a demo file (not an .npz archive; expected format '{DEMO_FORMAT}')")
    if not zipfile.is_zipfile(path):
        raise bad("truncated or corrupt .npz (zip archive without its central directory)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}                 # read everything now: a truncated member fails here
    except Exception as e:  # zipfile.BadZipFile, zlib.error, EOFError, ValueError (pickled object arrays), ...
        raise bad(f"truncated or corrupt .npz ({type(e).__name__}: {e})") from None
    if "format" not in data:
        raise bad(f"not a suction-serl demo file (no 'format' entry; keys {sorted(data)[:8]})")
    fmt = str(data["format"])
    if fmt != DEMO_FORMAT:
        raise bad(f"format '{fmt}', expected '{DEMO_FORMAT}'")
    try:
        meta = json.loads(str(data["meta"]))
        obs_keys = list(meta["obs"])
    except Exception as e:
        raise bad(f"'meta' is not the JSON this format needs ({type(e).__name__}: {e})") from None
    for k in list(_TRANSITION_KEYS) + list(_EPISODE_KEYS) + ["obs." + k for k in obs_keys]:
        if k not in data:
            raise bad(f"missing key '{k}'")
    file_obs = sorted(k[4:] for k in data if k.startswith("obs."))
    if file_obs != sorted(obs_keys):
        raise bad(f"meta lists obs {sorted(obs_keys)} but the file holds {file_obs}")
    lengths = data["episode_lengths"]
    for k, (dt, shape) in _EPISODE_KEYS.items():
        if data[k].dtype != dt or data[k].ndim != 1 or len(data[k]) != len(lengths):
            raise bad(f"'{k}' is {data[k].dtype}{data[k].shape}, expected {np.dtype(dt)}({len(lengths)},)")
    if len(lengths) == 0 or (lengths < 1).any():
        raise bad("no episodes, or an episode of length 0")
    n, n_obs = int(lengths.sum()), int(lengths.sum()) + len(lengths)
    for k, (dt, shape) in _TRANSITION_KEYS.items():
        if data[k].dtype != dt or data[k].shape != (n,) + shape:
            raise bad(f"'{k}' is {data[k].dtype}{data[k].shape}, expected {np.dtype(dt)}{(n,) + shape} "
                      f"(episode_lengths sum to {n})")
    if not np.isfinite(data["actions"]).all() or not np.isfinite(data["rewards"]).all():
        raise bad("non-finite actions or rewards")
    obs = {k: data["obs." + k] for k in obs_keys}
    for k, v in obs.items():
        if len(v) != n_obs:
            raise bad(f"'obs.{k}' has {len(v)} rows, expected {n_obs} (sum of T_i + 1)")
    if obs_space is not None:
        for k, (shape, dt) in _space_items(obs_space).items():
            if k not in obs:
                raise bad(f"recorded with obs {sorted(obs)}, the env wants '{k}' (another observation layout)")
            if obs[k].shape[1:] != shape or obs[k].dtype != dt:
                raise bad(f"'obs.{k}' is {obs[k].dtype}{obs[k].shape[1:]}, the env's space is {dt}{shape} "
                          f"(another observation layout)")
        obs = {k: obs[k] for k in _space_items(obs_space)}
    starts = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])           # (E,) first obs row of each episode
    obs_index = np.concatenate([s + np.arange(t) for s, t in zip(starts, lengths)]).astype(np.int64)
    return dict(meta=meta, obs=obs, actions=data["actions"], rewards=data["rewards"],
                terminated=data["terminated"], truncated=data["truncated"], episode_lengths=lengths,
                success=data["success"], obs_index=obs_index, next_obs_index=obs_index + 1)


def json_safe(x):
    """Replace NaN/inf by None (strict JSON) recursively; numpy scalars -> Python."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(path: str, obj) -> None:
    """Atomic JSON write (temp file in the same directory + os.replace); NaN -> null."""
    atomic_write_json(path, json_safe(obj))
