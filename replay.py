"""replay.py — the replay buffers and what feeds the learner from them.

Owns: `ReplayBuffer` (layout below), `buffer_from_demos` (demo files -> a buffer, symmetry-canonicalised where
asked), `Sampler` (RLPD's 50/50 demo/online batches, paper Sec. IV-D, or the public code's shared FIFO) and
`attach_trunk_cache` (the buffers keep the frozen encoder prefix's output per stored observation, an exact speed-up;
see encoders.py). Does NOT own the networks or the update (agents.py) nor the demo files (episodes.py).

ReplayBuffer layout: a ring of `capacity` slots that stores every observation ONCE. Slot i holds o_i; if valid[i],
slot (i+1) % capacity holds its next observation, and action[i], reward[i], terminated[i] are that transition's.
An episode end (terminated or truncated) leaves the final observation in its own slot (invalid as a transition
start) and the next episode starts in a fresh slot, so next-obs lookups never cross episodes and truncated episodes
keep their real final obs for bootstrapping. Voxels are bit-packed (np.packbits, 12.5 KB per grid), images uint8,
state float32. On disk (save/load): one uncompressed npz with obs.<key>, action, reward, terminated, valid for the
filled slots, meta (JSON: capacity, shapes, head, size, the open episode's slot) and rng (the sampling RNG's state).
Each transition also records who acted it: `source` (the Ray actor's index, fleet.py; -1: the single-process loop or
a demo file) and `policy_version` (the weight version it was acted with; -1: none); files without them load as -1.
`grow` enlarges a buffer that has not wrapped (the demo buffer, which interventions append to: interventions.py).
"""
from __future__ import annotations

import json
import os

import numpy as np
import torch

from agents import TRUNK_SUFFIX, FTFilter, Symmetry, to_torch
from backend import ACTION_DIM
from files import atomic_write


def bf16_bits(t: torch.Tensor) -> np.ndarray:
    """A bfloat16 tensor's 16 bits per value as uint16 (what the trunk cache stores: exact, half of float32)."""
    return t.view(torch.int16).numpy().view(np.uint16)


def float32_from_bf16_bits(v: np.ndarray) -> np.ndarray:
    """uint16 bfloat16 bits -> the same values as float32 (a bfloat16 is the upper half of a float32)."""
    return (v.astype(np.uint32) << 16).view(np.float32)


class ReplayBuffer:
    """Ring buffer of transitions that stores every observation once (layout: the module docstring); uniform
    sampling over the valid transition starts with its own seeded RNG."""

    def __init__(self, obs_shapes: dict, capacity: int, seed: int = 0):
        self.capacity = int(capacity)
        self.shapes = {k: tuple(s) for k, s in obs_shapes.items()}
        self.obs = {}
        for k, s in self.shapes.items():
            if k == "voxel":
                self.obs[k] = np.zeros((self.capacity, (int(np.prod(s)) + 7) // 8), np.uint8)
            elif k == "state":
                self.obs[k] = np.zeros((self.capacity,) + s, np.float32)
            else:
                self.obs[k] = np.zeros((self.capacity,) + s, np.uint8)
        self.action = np.zeros((self.capacity, ACTION_DIM), np.float32)
        self.reward = np.zeros(self.capacity, np.float32)
        self.terminated = np.zeros(self.capacity, bool)
        self.valid = np.zeros(self.capacity, bool)
        self.source = np.full(self.capacity, -1, np.int16)
        self.policy_version = np.full(self.capacity, -1, np.int32)
        self.head, self.size, self._open = 0, 0, None
        self.rng = np.random.default_rng(seed)
        self._trunk_key, self._trunk_fn, self._trunk, self._trunk_ok = None, None, None, None

    def __len__(self):  # number of sampleable transitions
        return int(self.valid.sum())

    def bytes_per_transition(self) -> float:
        per_slot = sum(a.itemsize * int(np.prod(a.shape[1:])) for a in self.obs.values())
        per_slot += self.action.itemsize * ACTION_DIM + 4 + 1 + 1
        if self._trunk is not None:  # the in-memory trunk cache (not saved: it is recomputed after a resume)
            per_slot += self._trunk.itemsize * int(np.prod(self._trunk.shape[1:])) + 1
        return float(per_slot)

    # -- frozen-trunk cache -------------------------------------------------------------------------------------------
    def attach_trunk_cache(self, key: str, fn):
        """Cache fn(obs[key] batch) -> torch tensor (n, ...) per slot: computed the first time a slot is sampled,
        dropped when the slot is overwritten. Batches then carry key + TRUNK_SUFFIX (float32) instead of key. Only
        valid while fn never changes (a frozen trunk, no augmentation): replay.attach_trunk_cache checks that. bf16
        outputs are stored as their 16 bits, so the cached values are exactly what the trunk gave."""
        if key not in self.shapes:
            raise ValueError(f"attach_trunk_cache: the buffer holds no obs key {key!r} (has {sorted(self.shapes)})")
        self._trunk_key, self._trunk_fn, self._trunk = key, fn, None
        self._trunk_ok = np.zeros(self.capacity, bool)

    def _trunk_values(self, idx: np.ndarray) -> np.ndarray:
        miss = np.unique(idx[~self._trunk_ok[idx]])
        for c in range(0, len(miss), 256):  # encode the slots seen for the first time, 256 at a time
            j = miss[c:c + 256]
            t = self._trunk_fn(self._gather_raw(self._trunk_key, j)).detach().cpu().contiguous()
            bf16 = t.dtype == torch.bfloat16
            if self._trunk is None:
                self._trunk = np.zeros((self.capacity,) + tuple(t.shape[1:]), np.uint16 if bf16 else np.float32)
            self._trunk[j] = bf16_bits(t) if bf16 else t.float().numpy()
            self._trunk_ok[j] = True
        v = self._trunk[idx]
        return float32_from_bf16_bits(v) if v.dtype == np.uint16 else v

    def _write_obs(self, obs: dict) -> int:
        i = self.head
        for k in self.shapes:
            v = np.asarray(obs[k])
            if k == "voxel":
                self.obs[k][i] = np.packbits(v.reshape(-1).astype(bool))
            else:
                self.obs[k][i] = v
        self.valid[i] = False
        if self._trunk_ok is not None:
            self._trunk_ok[i] = False  # the slot's cached trunk output belonged to the old observation
        self.head = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def add(self, obs: dict, action, reward, next_obs: dict, terminated: bool, truncated: bool, source: int = -1,
            policy_version: int = -1):
        """Add one transition; obs is written only at the start of an episode (later it is the previous next_obs)."""
        if self._open is None:
            self._open = self._write_obs(obs)
        i = self._open
        self.action[i], self.reward[i], self.terminated[i] = action, reward, terminated
        self.source[i], self.policy_version[i] = source, policy_version
        self._write_obs(next_obs)  # slot (i+1) % capacity
        self.valid[i] = True
        self._open = None if (terminated or truncated) else (i + 1) % self.capacity

    def end_episode(self):
        """Close an episode that stopped without a terminal flag (e.g. a run killed mid-episode)."""
        self._open = None

    def grow(self, capacity: int):
        """Enlarge to `capacity` slots, keeping every stored slot (only a buffer that has not wrapped: head == size,
        such as the demo buffer that interventions append to); a smaller capacity does nothing."""
        if capacity <= self.capacity:
            return
        if self.head != self.size % self.capacity or self._open is not None:
            raise ValueError("ReplayBuffer.grow: only between episodes of a buffer whose slots are in order (head == "
                             "size)")

        def bigger(a: np.ndarray, fill=0) -> np.ndarray:
            out = np.full((capacity,) + a.shape[1:], fill, a.dtype)
            out[:len(a)] = a
            return out
        self.obs = {k: bigger(v) for k, v in self.obs.items()}
        self.action, self.reward = bigger(self.action), bigger(self.reward)
        self.terminated, self.valid = bigger(self.terminated), bigger(self.valid)
        self.source, self.policy_version = bigger(self.source, -1), bigger(self.policy_version, -1)
        if self._trunk_ok is not None:
            self._trunk_ok = bigger(self._trunk_ok)
            if self._trunk is not None:
                self._trunk = bigger(self._trunk)
        self.head = self.size  # a full, unwrapped buffer's head was 0 (= size % capacity): the next slot is `size`
        self.capacity = int(capacity)

    def _gather_raw(self, k: str, idx) -> np.ndarray:
        a = self.obs[k][idx]
        if k == "voxel":
            s = self.shapes[k]
            a = np.unpackbits(a, axis=-1, count=int(np.prod(s))).reshape((len(idx),) + s)
        return a

    def _gather(self, idx) -> dict:
        out = {}
        for k in self.shapes:
            if k == self._trunk_key:
                out[k + TRUNK_SUFFIX] = self._trunk_values(idx)  # cached trunk output instead of the raw observation
            else:
                out[k] = self._gather_raw(k, idx)
        return out

    def sample_idx(self, n: int) -> np.ndarray:
        valid = np.flatnonzero(self.valid)
        if len(valid) == 0:
            raise ValueError("ReplayBuffer.sample: the buffer holds no transitions")
        return valid[self.rng.integers(len(valid), size=n)]

    def sample(self, n: int) -> dict:
        """-> numpy batch: obs, action (n,7), reward (n,), mask (n,) = 1 - terminated, next_obs."""
        idx = self.sample_idx(n)
        nxt = (idx + 1) % self.capacity
        return {"obs": self._gather(idx), "action": self.action[idx], "reward": self.reward[idx],
                "mask": (~self.terminated[idx]).astype(np.float32), "next_obs": self._gather(nxt)}

    # -- persistence --------------------------------------------------------------------------------------------------
    def save(self, path: str):
        """Atomic npz (uncompressed: voxels are already bit-packed)."""
        n = self.size  # slots 0..size-1 are the filled ones (writes start at 0 and wrap only when full)
        arrays = {f"obs.{k}": v[:n] for k, v in self.obs.items()}
        meta = {"capacity": self.capacity, "shapes": self.shapes, "head": self.head, "size": self.size,
                "open": self._open}
        arrays.update(action=self.action[:n], reward=self.reward[:n], terminated=self.terminated[:n],
                      valid=self.valid[:n], source=self.source[:n], policy_version=self.policy_version[:n],
                meta=np.array(json.dumps(meta)))
        arrays["rng"] = np.array(json.dumps(self.rng.bit_generator.state))
        atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: str) -> ReplayBuffer:
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: replay buffer file not found")
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            buf = cls({k: tuple(v) for k, v in meta["shapes"].items()}, meta["capacity"])
            n = meta["size"]
            for k in buf.obs:
                buf.obs[k][:n] = z[f"obs.{k}"]
            buf.action[:n], buf.reward[:n] = z["action"], z["reward"]
            buf.terminated[:n], buf.valid[:n] = z["terminated"], z["valid"]
            if "source" in z:  # files written before the Ray actors have neither: -1
                buf.source[:n], buf.policy_version[:n] = z["source"], z["policy_version"]
            buf.rng.bit_generator.state = json.loads(str(z["rng"]))
        buf.head, buf.size, buf._open = meta["head"], meta["size"], meta["open"]
        return buf


def demo_arrays(demos: dict) -> dict:
    """episodes.load_demos' dict -> {obs key: array}; accepts a nested 'obs' dict or flat 'obs.<key>' entries."""
    if isinstance(demos.get("obs"), dict):
        return demos["obs"]
    return {k[4:]: v for k, v in demos.items() if k.startswith("obs.")}


def buffer_from_demos(demos: dict, obs_keys: tuple, capacity: int | None = None, symmetry_seed: int | None = None,
                      seed: int = 0, ft_filter: float = 0.0) -> ReplayBuffer:
    """Fill a ReplayBuffer from a demo dict (contract format: o_0..o_T per episode stored once). With symmetry_seed
    given, every observation is canonicalised and every action turned into that frame, like SymmetryWrapper does;
    with ft_filter (s), each episode's states go through the agent's F/T low-pass first, like agents.agent_env."""
    obs_all = demo_arrays(demos)
    missing = [k for k in obs_keys if k not in obs_all]
    if missing:
        raise ValueError(f"demos lack obs key(s) {missing}; they hold {sorted(obs_all)}")
    lengths = np.asarray(demos["episode_lengths"], np.int64)
    n_obs = int((lengths + 1).sum())
    buf = ReplayBuffer({k: obs_all[k].shape[1:] for k in obs_keys}, capacity or n_obs, seed)
    sym = Symmetry(symmetry_seed) if symmetry_seed is not None else None
    o_off = t_off = 0
    for T in lengths:
        T = int(T)
        obs_seq = [{k: obs_all[k][o_off + t] for k in obs_keys} for t in range(T + 1)]
        if ft_filter and "state" in obs_keys:
            filt = FTFilter(ft_filter)
            obs_seq = [filt.obs(o) for o in obs_seq]
        acts = np.asarray(demos["actions"][t_off:t_off + T], np.float32)
        if sym is not None:
            canon = []
            for t, o in enumerate(obs_seq):
                full = dict(o)
                if "state" not in full:
                    full["state"] = obs_all["state"][o_off + t]
                canon.append({k: v for k, v in sym.obs(full).items() if k in obs_keys})
                if t < T:
                    acts[t] = sym.action_from_env(acts[t])
            obs_seq = canon
        for t in range(T):
            buf.add(obs_seq[t], acts[t], float(demos["rewards"][t_off + t]), obs_seq[t + 1],
                    bool(demos["terminated"][t_off + t]), bool(demos["truncated"][t_off + t]) or t == T - 1)
        o_off += T + 1
        t_off += T
    return buf


def attach_trunk_cache(agent, *buffers) -> bool:
    """Let the buffers cache the output of the agent encoder's frozen prefix per slot when that is exact: a frozen
    trunk (the ResNets; voxnet-pretrained's conv1..max-pool, the paper's stop-gradient point, or all its convs with
    freeze_encoder; depth-pretrained's convs + SLE readout) and no augmentation (the trunk sees each stored
    observation unchanged). A learner update then runs only the trainable rest on the cached features
    (voxnet-pretrained, B=128, per critic update here: ~40 ms with all convs frozen, ~1.2-1.6 s without the cache).
    -> whether it attached."""
    net = agent.encoder.net
    if net is None or agent.cfg.augment or not net.trunk_frozen:
        return False
    dev = agent.device

    def fn(raw: np.ndarray) -> torch.Tensor:  # trunk layers are frozen, so always in eval mode (_Encoder.freeze)
        return net.encode_trunk(torch.as_tensor(raw, device=dev))
    for b in buffers:
        if b is not None:
            b.attach_trunk_cache(net.obs_key, fn)
    return True


class Sampler:
    """Batches for the learner. 'symmetric' (RLPD, the paper): half of each batch from the demo buffer, half from
    online data (all online when there are no demos, all demo until online data exists). 'shared' (the public
    code): demos were inserted into the online FIFO buffer, one uniform sample."""

    def __init__(self, online: ReplayBuffer, demo: ReplayBuffer | None, batch_size: int, mode: str = "symmetric",
                 device="cpu"):
        if mode not in ("symmetric", "shared"):
            raise ValueError(f"demo sampling {mode!r} unknown; choose symmetric or shared")
        self.online, self.demo, self.batch_size, self.mode, self.device = online, demo, batch_size, mode, device

    def ready(self, min_size: int) -> bool:
        """Whether the buffers it samples from hold min_size transitions (the demo buffer counts when symmetric)."""
        demo = len(self.demo) if self.demo is not None and self.mode == "symmetric" else 0
        return len(self.online) + demo >= min_size

    def sample_numpy(self) -> dict:
        n = self.batch_size
        use_demo = self.mode == "symmetric" and self.demo is not None and len(self.demo) > 0
        if not use_demo:
            out = self.online.sample(n)
            out["is_demo"] = np.zeros(n, np.float32)
            return out
        if len(self.online) == 0:
            out = self.demo.sample(n)
            out["is_demo"] = np.ones(n, np.float32)
            return out
        a, b = self.online.sample(n - n // 2), self.demo.sample(n // 2)
        out = _concat(a, b)
        out["is_demo"] = np.r_[np.zeros(n - n // 2, np.float32), np.ones(n // 2, np.float32)]
        return out

    def sample(self) -> dict:
        b = self.sample_numpy()
        dev = self.device
        return {"obs": to_torch(b["obs"], dev), "next_obs": to_torch(b["next_obs"], dev),
                "action": torch.as_tensor(b["action"], device=dev), "reward": torch.as_tensor(b["reward"], device=dev),
                "mask": torch.as_tensor(b["mask"], device=dev), "is_demo": torch.as_tensor(b["is_demo"], device=dev)}


def _concat(a, b):
    if isinstance(a, dict):
        return {k: _concat(a[k], b[k]) for k in a}
    return np.concatenate([a, b], 0)
