"""agents.py — the learning side: one SAC that becomes SAC / RLPD / DrQ by config, BC, the 4-fold z-rotation
symmetry, and the policy files.

Owns: the state masks, the symmetry (SymmetryWrapper, and Symmetry inside loaded policies), the F/T low-pass the
agent may see the state through (FTFilter, FTFilterWrapper, agent_env), the networks (a batched
critic ensemble, the tanh-Gaussian actor, ObsEncoder: encoder + masked state), DrQ's augmentation of a batch,
LearnerConfig / AgentConfig, SACAgent, BCAgent, make_agent, and the policy files (policy_payload, load_policy).
Does NOT own the encoders (encoders.py), the replay buffers (replay.py), the env (env.py), rollouts/metrics
(episodes.py) or the training loop (train.py). The speed tricks the networks use (byte-mask dropout, the
shared-input ensemble matmul, foreach Polyak, fused Adam) are named functions in fast.py, each tested equal to the
plain operation.

Reference: paper Sec. III-IV, voxel-serl.md §2 (27-D state, masks), §8 (symmetry), §9 (agent), agents.md §1-§3.
Gradient rule (SERL / DrQ-v2): the observation encoder is ONE module shared by actor and critic and is trained by
the critic loss only; the actor always sees `features.detach()`. Frozen trunks (ResNets, the pretrained CNNs' convs)
run without grad inside encoders.py.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import encoders
import fast
from backend import ACTION_DIM, HZ, STATE_LAYOUT
from cli import doc
from fast import pick_device

# ---------------------------------------------------------------------------------------------------------------------
# state masks over the 27-D state (backend.STATE_LAYOUT, voxel-serl.md §2)
# ---------------------------------------------------------------------------------------------------------------------
# 3-vectors of the state that turn with the scene (action[:3], action[3:6], force, pos, mrp, torque, vels), §8
STATE_VEC3 = (0, 3, 9, 12, 15, 18, 21, 24)
STATE_MASKS = {  # name -> kept indices (reference common/encoding.py::create_state_mask)
    "all": list(range(27)),
    "none": [],
    "gripper": [7, 8],
    "no_force_torque": [i for i in range(27) if not (9 <= i < 12 or 18 <= i < 21)],
    # NOT in the reference: of the F/T only the normal force Fz (index 11) kept (docs/PRETRAINING.md, the mask)
    "normal_force": [i for i in range(27) if not (9 <= i < 11 or 18 <= i < 21)],
    # NOT in the reference: its ablation, of the F/T only Fx (a lateral force: one dim, mostly noise under ft_noise)
    "lateral_force": [i for i in range(27) if not (10 <= i < 12 or 18 <= i < 21)],
    # NOT in the reference: gripper 7:9, force 9:12, pos 12:15 only (BC on the scripted demos, docs/RESULTS.md, BC)
    "gripper_force_pos": list(range(7, 15)),
}
IMAGE_KEYS = ("rgb", "depth", "voxel")


def state_mask_indices(name: str) -> list[int]:
    if name not in STATE_MASKS:
        raise ValueError(f"state mask {name!r} unknown; choose from {list(STATE_MASKS)}")
    return STATE_MASKS[name]


# ---------------------------------------------------------------------------------------------------------------------
# 4-fold z-rotation symmetry (paper Sec. IV-E, voxel-serl.md §8)
# ---------------------------------------------------------------------------------------------------------------------
ROT90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=np.float32)  # +90 deg about start z
ROTS = [np.linalg.matrix_power(ROT90, k).astype(np.float32) for k in range(4)]  # R90^k; R90^3 = R90^T


def quadrant_k(state: np.ndarray) -> int | None:
    """Rotation index that maps the relative position (state[12:14]) into quadrant I: k = 2[x<0] + [x*y<0].
    Returns None at x = y = 0 (the reset pose), where the caller picks k from its own seeded RNG."""
    x, y = float(state[12]), float(state[13])
    if x == 0.0 and y == 0.0:
        return None
    return 2 * int(x < 0) + int(x * y < 0)


def rotate_state(state: np.ndarray, k: int) -> np.ndarray:
    """All 3-vectors of the 27-D state (batched on the leading axes) turned by R90^k; gripper and a[6] untouched."""
    out = np.array(state, dtype=np.float32, copy=True)
    if k % 4 == 0:
        return out
    r = ROTS[k % 4]
    for i in STATE_VEC3:
        out[..., i:i + 3] = out[..., i:i + 3] @ r.T
    return out


def rotate_action(action: np.ndarray, k: int) -> np.ndarray:
    """a[:3] and a[3:6] turned by R90^k (k may be negative: R90^-k turns back); a[6] untouched."""
    out = np.array(action, dtype=np.float32, copy=True)
    r = ROTS[k % 4]
    out[..., 0:3] = out[..., 0:3] @ r.T
    out[..., 3:6] = out[..., 3:6] @ r.T
    return out


def rotate_obs(obs: dict, k: int) -> dict:
    """Observation turned by +90deg*k about start z: state 3-vectors by R90^k, image-like arrays (rgb (H,W,3),
    voxel (50,50,40)) by np.rot90(., k, axes=(0, 1)); depth (2, H, W, 1) rotates its image axes (1, 2)."""
    out = {}
    for key, v in obs.items():
        if key == "state":
            out[key] = rotate_state(v, k)
        elif key == "depth":
            out[key] = np.ascontiguousarray(np.rot90(v, k, axes=(1, 2)))
        elif key in IMAGE_KEYS:
            out[key] = np.ascontiguousarray(np.rot90(v, k, axes=(0, 1)))
        else:
            out[key] = v
    return out


class Symmetry:
    """Stateful canonicaliser used by the wrapper, by demo conversion and by loaded policies: obs -> quadrant I
    (remembers k), policy action -> env frame with the k of the latest observation. At reset (x = y = 0) k comes
    from this object's own seeded RNG (the reference used time.time_ns() % 4)."""

    def __init__(self, seed: int | None = None):
        self.rng = np.random.default_rng(seed)
        self.k = 0

    def reset(self, seed: int | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.k = 0

    def obs(self, obs: dict) -> dict:
        k = quadrant_k(obs["state"]) if "state" in obs else None
        self.k = int(self.rng.integers(4)) if k is None else k
        return rotate_obs(obs, self.k)

    def action_to_env(self, action: np.ndarray) -> np.ndarray:
        return rotate_action(action, -self.k)

    def action_from_env(self, action: np.ndarray) -> np.ndarray:
        return rotate_action(action, self.k)


class SymmetryWrapper(gym.Wrapper):
    """Every observation into the first quadrant (octant 1/5), the policy's action rotated back (paper Sec. IV-E).
    Needs the 'state' key (the quadrant comes from the relative pose). info['symmetry_k'] is the k used."""

    def __init__(self, env: gym.Env, seed: int | None = None):
        super().__init__(env)
        if "state" not in env.observation_space.spaces:
            raise ValueError("SymmetryWrapper: the env must observe 'state' (the quadrant comes from the pose)")
        self.sym = Symmetry(seed)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self.sym.reset(seed + 7919)  # decorrelated from the env's own stream
        obs = self.sym.obs(obs)
        info["symmetry_k"] = self.sym.k
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(self.sym.action_to_env(np.asarray(action, np.float32)))
        obs = self.sym.obs(obs)
        info["symmetry_k"] = self.sym.k
        return obs, r, term, trunc, info


# ---------------------------------------------------------------------------------------------------------------------
# The F/T low-pass in the state (not in the paper): the agent's own filter of a noisy force/torque reading
# ---------------------------------------------------------------------------------------------------------------------
FT_DIMS = np.r_[STATE_LAYOUT["force"], STATE_LAYOUT["torque"]]   # the 6 state dims it filters


class FTFilter:
    """A first-order low-pass of the state's force and torque dims, time constant `tau` s at the env's HZ:
    lp <- lp + alpha (x - lp), alpha = 1 - exp(-1 / (HZ tau)), started at each episode's first observation (reset).
    White noise of sigma on the reading leaves sigma sqrt(alpha / (2 - alpha)) in the state (tau 0.3 s: 0.41 sigma),
    at the price of a lag. tau 0: the identity. One per episode stream: the training env's (FTFilterWrapper), the
    demo conversion's (replay.buffer_from_demos) and a loaded policy's (LoadedPolicy) do the same."""

    def __init__(self, tau: float = 0.0):
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"ft_filter must be a time constant >= 0 s, got {tau!r}")
        self.alpha = 1.0 - math.exp(-1.0 / (HZ * tau)) if tau > 0 else 1.0
        self.lp = None

    def reset(self):
        self.lp = None

    def obs(self, obs: dict) -> dict:
        """obs with its state's F/T dims low-passed (a new dict and state array; other keys as they are)."""
        if self.alpha == 1.0 or "state" not in obs:
            return obs
        x = np.asarray(obs["state"], np.float32)[FT_DIMS]
        self.lp = x if self.lp is None else (self.lp + self.alpha * (x - self.lp)).astype(np.float32)
        state = np.array(obs["state"], np.float32, copy=True)
        state[FT_DIMS] = self.lp
        return {**obs, "state": state}


class FTFilterWrapper(gym.Wrapper):
    """The training env's observations through FTFilter (reset at every env reset)."""

    def __init__(self, env: gym.Env, tau: float):
        super().__init__(env)
        self.filt = FTFilter(tau)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.filt.reset()
        return self.filt.obs(obs), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return self.filt.obs(obs), r, term, trunc, info


def agent_env(env: gym.Env, ft_filter: float = 0.0, symmetry: bool = False, seed: int | None = None) -> gym.Env:
    """env as the agent sees it in training: the F/T low-pass first (ft_filter s, 0 = off), then the symmetry."""
    env = FTFilterWrapper(env, ft_filter) if ft_filter else env
    return SymmetryWrapper(env, seed=seed) if symmetry else env


# ---------------------------------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------------------------------
class EnsembleLinear(nn.Module):
    """E independent Linear layers as one batched op: (E, B, in) -> (E, B, out), y_e = x_e W_e + b_e. A (B, in) input
    is shared by all members."""

    def __init__(self, e: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(e, d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(e, 1, d_out))
        bound = math.sqrt(6.0 / (d_in + d_out))  # Xavier-uniform per member (reference init)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x):  # (E, B, in) or (B, in) -> (E, B, out)
        if x.dim() == 2:
            return fast.ensemble_linear_shared_input(x, self.weight, self.bias)
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with a separate scale/bias per ensemble member."""

    def __init__(self, e: int, d: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(e, 1, d))
        self.bias = nn.Parameter(torch.zeros(e, 1, d))

    def forward(self, x):  # (E, B, d)
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)  # bias + normed * weight


class EnsembleMLP(nn.Module):
    """E MLPs, each Dense -> Dropout -> LayerNorm -> tanh per hidden layer (reference networks/mlp.py,
    activate_final), then a Dense head. Input (B, in) shared by all members or (E, B, in); output (E, B, out)."""

    def __init__(self, e: int, d_in: int, hidden: tuple, d_out: int, layer_norm: bool, dropout: float):
        super().__init__()
        self.dropout, self.layer_norm = dropout, layer_norm
        dims = (d_in,) + tuple(hidden)
        self.linears = nn.ModuleList(EnsembleLinear(e, a, b) for a, b in itertools.pairwise(dims))
        self.norms = nn.ModuleList(EnsembleLayerNorm(e, b) if layer_norm else nn.Identity() for b in dims[1:])
        self.head = EnsembleLinear(e, dims[-1], d_out)

    def forward(self, x):
        for lin, norm in zip(self.linears, self.norms):
            x = lin(x)                                                         # (E, B, width)
            if self.dropout > 0 and self.training:
                # right before a LayerNorm the mask is left unscaled: LayerNorm removes the per-row 1/(1-p) factor,
                # so the output is the same (up to LayerNorm's eps) with one multiply less
                x = x * fast.dropout_mask(x, self.dropout, scale=not self.layer_norm)
            x = torch.tanh(norm(x))
        return self.head(x)


class Critic(nn.Module):
    """Q ensemble: one batched module of E members on cat(features, action) -> (E, B)."""

    def __init__(self, d_feat: int, hidden, e: int, layer_norm: bool, dropout: float):
        super().__init__()
        self.mlp = EnsembleMLP(e, d_feat + ACTION_DIM, hidden, 1, layer_norm, dropout)

    def forward(self, feat, action):  # (B, D), (B, 7) -> (E, B)
        return self.mlp(torch.cat([feat, action], -1)).squeeze(-1)


LOG_STD_MIN, LOG_STD_MAX = math.log(1e-5), math.log(5.0)  # std clipped to [1e-5, 5] (reference actor_critic_nets.py)


class Actor(nn.Module):
    """Diagonal Gaussian policy on features; `squash=True`: tanh-squashed (SAC), else plain Gaussian (BC, ref. §9).
    Mean and log-std come from one Dense head of 2 x 7 outputs (= separate Dense heads; "exp" std
    parameterisation)."""

    def __init__(self, d_feat: int, hidden, layer_norm: bool, dropout: float, squash: bool = True):
        super().__init__()
        self.squash = squash
        self.mlp = EnsembleMLP(1, d_feat, hidden, 2 * ACTION_DIM, layer_norm, dropout)

    def dist_params(self, feat):  # (B, D) -> mean (B, 7), std (B, 7)
        out = self.mlp(feat)[0]
        mean, log_std = out.chunk(2, -1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()

    def forward(self, feat, deterministic: bool = False):
        """-> action a (B, 7) in [-1, 1] (squashed) and log pi(a | feat) (B,). The sample is reparameterised
        (u = mean + std * noise), so gradients of the actor loss flow through it."""
        mean, std = self.dist_params(feat)
        u = mean if deterministic else mean + std * torch.randn_like(mean)
        logp = _normal_logp(u, mean, std)
        if not self.squash:
            return u, logp
        # a = tanh(u): log pi(a) = log N(u) - sum log(1 - tanh(u)^2), in the stable form
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), logp

    def log_prob(self, feat, action):
        """log pi(action | feat) of a given action (BC); squashed actions are clipped to +-0.999 before atanh."""
        return self.log_prob_given(*self.dist_params(feat), action)

    def log_prob_given(self, mean, std, action):
        """log pi(action) under this policy's distribution with pre-tanh mean / std (B, 7) -> (B,)."""
        if self.squash:
            a = action.clamp(-0.999, 0.999)
            u = torch.atanh(a)
            corr = torch.log1p(-a.pow(2)).sum(-1)
        else:
            u, corr = action, 0.0
        return _normal_logp(u, mean, std) - corr


def _normal_logp(u, mean, std):
    """log N(u; mean, diag std^2), summed over the action dims: (B, 7) -> (B,)."""
    return (-0.5 * ((u - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def action_mse(action, target):
    """Squared error of actions summed over the 7 dims, mean over the batch: (B, 7), (B, 7) -> ()."""
    return (action - target).pow(2).sum(-1).mean()


TRUNK_SUFFIX = "_trunk"  # obs key of a cached frozen-trunk output, e.g. "voxel_trunk" (replay.attach_trunk_cache)


class ObsEncoder(nn.Module):
    """Observation dict -> feature vector: [encoder(image-like key) (out_dim), masked state (n_state)].
    ONE instance per agent, shared by actor and critic (the agent detaches it for the actor)."""

    def __init__(self, obs_keys: tuple, encoder: str, state_mask: str, pretrained: str | None = None,
                 allow_random: bool = False, amp: bool | None = None, freeze_encoder: bool = False):
        super().__init__()
        self.obs_keys = tuple(obs_keys)
        idx = state_mask_indices(state_mask) if "state" in obs_keys else []
        if encoder == "none" and not idx:
            raise ValueError(f"obs {obs_keys} with encoder 'none' and state mask {state_mask!r} gives no input")
        self.register_buffer("state_idx", torch.tensor(idx, dtype=torch.long), persistent=False)
        self.net, self.image_key = None, None
        d = len(idx)
        if encoder != "none":  # bf16 autocast / channels_last live in encoders.py (amp=None: where native)
            if freeze_encoder and encoder not in ("voxnet-pretrained", "depth-pretrained"):
                raise ValueError(f"freeze_encoder freezes voxnet-pretrained's convs (depth-pretrained's are always "
                                 f"frozen); encoder {encoder!r} "
                                 f"{'is always frozen' if encoder.startswith('resnet') else 'trains from scratch'}")
            kw = {"freeze_trunk": True} if freeze_encoder and encoder == "voxnet-pretrained" else {}
            self.net = encoders.make_encoder(encoder, pretrained=pretrained, allow_random=allow_random, amp=amp, **kw)
            self.image_key = self.net.obs_key
            if self.image_key not in obs_keys:
                raise ValueError(f"encoder {encoder!r} reads obs key {self.image_key!r}, not among obs {obs_keys}")
            d += self.net.out_dim
        self.out_dim = d

    def forward(self, obs: dict):  # obs tensors (B, ...) -> (B, out_dim)
        parts = []
        if self.net is not None and self.image_key + TRUNK_SUFFIX in obs:  # cached frozen-trunk output (replay.py)
            parts.append(self.net.forward_from_trunk(obs[self.image_key + TRUNK_SUFFIX]))
        elif self.net is not None:
            parts.append(self.net(obs[self.image_key]))  # uint8 (B, ...) -> (B, out_dim) float32
        if len(self.state_idx):
            parts.append(obs["state"].index_select(-1, self.state_idx))
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]


def augment_obs(obs: dict, enabled: bool, trunk_shift: int = 0) -> dict:
    """DrQ random shifts (paper Sec. IV-D): 2-D pad 4 (replicate) for rgb/depth, 3-D pad 3 (zeros) for the voxel
    grid; a separate shift per sample. obs and next_obs call this separately, so their shifts are independent.
    trunk_shift (NOT in the paper): shift the cached VoxNet max-pool features (obs key voxel_trunk) by up to this many
    cells instead (encoders.random_shift_cells), the augmentation that keeps the trunk cache exact."""
    if trunk_shift:
        if "voxel" in obs:
            raise ValueError("trunk_shift shifts the cached VoxNet max-pool features, but this batch holds raw voxels "
                             "(no trunk cache attached: it needs voxnet-pretrained, augment off, freeze_encoder off)")
        key = "voxel" + TRUNK_SUFFIX
        if key in obs:
            obs = {**obs, key: encoders.random_shift_cells(obs[key], pad=trunk_shift)}
    if not enabled or not any(k in obs for k in IMAGE_KEYS):
        return obs
    out = dict(obs)
    if "voxel" in out:
        out["voxel"] = encoders.random_shift_3d(out["voxel"], pad=3)
    for k in ("rgb", "depth"):
        if k in out:
            out[k] = encoders.random_shift_2d(out[k], pad=4)
    return out


# ---------------------------------------------------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class LearnerConfig:
    """What the learner does, shared by AgentConfig and train.TrainConfig (one place for these fields). Defaults are
    the reference's values (voxel-serl.md §9) unless the help says "not in the paper"."""
    pretrained: str | None = doc(None, "encoder weights file (ResNet ImageNet .pth, VoxNet .pt/.npz, depth CNN .pt); "
                                       "default: the shipped file where there is one", "encoder")
    state_mask: str = doc("all", "which of the 27 state dims the nets see (no_force_torque: no F/T; normal_force: of "
                                 "the F/T only Fz, lateral_force only Fx;"
                                 " these and gripper_force_pos: not in the paper)",
                          "agent", choices=tuple(STATE_MASKS))
    hidden: tuple = doc((256, 256), "actor and critic MLP widths", "agent")
    ensemble: int = doc(10, "critic ensemble size E (REDQ / RLPD)", "agent")
    subsample: int = doc(2, "the TD target takes the min over this many of the E target critics, drawn without "
                            "replacement at every update", "agent")
    layer_norm: bool = doc(True, "LayerNorm in the actor and critic MLPs (Dense -> Dropout -> LayerNorm -> tanh)",
                           "agent")
    dropout: float = doc(0.1, "dropout rate in the actor and critic MLPs", "agent")
    discount: float = doc(0.99, "discount gamma", "agent")
    tau: float = doc(0.005, "Polyak rate of the target critic: target <- (1 - tau) target + tau critic", "agent")
    init_temperature: float = doc(0.01, "initial SAC temperature alpha (softplus-parameterised, SERL)", "agent")
    target_entropy: float = doc(-7.0, "target entropy of the policy (-|A|)", "agent")
    backup_entropy: bool = doc(True, "subtract discount * mask * alpha * log pi(a'|s') in the TD target (RLPD form)",
                               "agent")
    lr: float = doc(3e-4, "Adam learning rate of actor, critic (+ encoder) and temperature", "agent")
    utd: int = doc(8, "update-to-data ratio: critic updates per learner step (utd - 1 critic-only on fresh batches, "
                      "then one critic + actor + temperature update)", "agent")
    batch_size: int = doc(128, "batch size (half from the demos with symmetric sampling)", "agent")
    augment: bool = doc(True, "DrQ random shifts of image-like observations (2-D pad 4, 3-D pad 3)", "encoder")
    bf16: bool | None = doc(None, "bf16 autocast in the conv encoders (default: where the hardware runs bf16 "
                                  "natively, fast.bf16_supported)", "encoder")
    trunk_shift: int = doc(0, "voxnet-pretrained without augmentation: random-shift the cached max-pool features by up "
                              "to N cells (1 cell = 4 voxels); not in the paper", "encoder")
    freeze_encoder: bool = doc(False, "freeze ALL of the pretrained encoder's convs (the paper trains VoxNet's conv3); "
                                      "without augmentation the frozen part's output is cached per stored observation; "
                                      "not in the paper", "encoder")
    bc_feature_dropout: float = doc(0.0, "warm start: zero the encoder features of this share of samples (modality "
                                         "dropout); not in the paper", "agent")
    bc_nll_weight: float = doc(0.01, "warm start loss = MSE(tanh(mean), a_demo) + this * NLL; not in the paper",
                               "agent")
    bc_weight: float = doc(0.0, "TD3+BC-style actor term on the demo rows of each batch, actor loss += bc_weight * "
                                "max(mean|Q|, 10) * ||tanh(mean) - a_demo||^2 (0 = off); not in the paper", "agent")
    bc_min_std: float = doc(1e-5, "agent bc: the Gaussian's std floor inside -log pi(a_demo) (the reference: 1e-5)",
                            "agent")
    ft_filter: float = doc(0.0, "time constant [s] of a low-pass of the state's force/torque dims that the agent sees "
                                "in training and acting (FTFilter; 0 = off); not in the paper", "agent")


@dataclass
class AgentConfig(LearnerConfig):
    """SAC / RLPD / DrQ / BC in one (what a policy file stores): the learner's fields plus what it sees."""
    obs_keys: tuple = doc(("state",), "observation keys the agent reads (env.OBS_KEYS)", "agent")
    encoder: str = doc("none", "none | resnet18 | resnet10 | depth | depth-pretrained | voxnet | voxnet-pretrained | "
                               "pointnet (encoders.ENCODER_KINDS)", "encoder")
    allow_random: bool = doc(False, "go on with random encoder weights when no pretrained file is found", "encoder")
    squash: bool = doc(True, "tanh-squashed policy (SAC); BC uses False (reference bc_noimg)", "agent")

    def __post_init__(self):
        # trunk_shift needs the cached max-pool grid: voxnet-pretrained with conv3 training and no input augmentation
        if self.trunk_shift < 0:
            raise ValueError(f"trunk_shift must be >= 0 cells, got {self.trunk_shift}")
        if self.trunk_shift and (self.encoder != "voxnet-pretrained" or self.freeze_encoder or self.augment):
            raise ValueError(f"trunk_shift shifts voxnet-pretrained's cached max-pool features: it needs encoder "
                             f"voxnet-pretrained, augment off and freeze_encoder off (got encoder {self.encoder!r}, "
                             f"augment={self.augment}, freeze_encoder={self.freeze_encoder})")

    @classmethod
    def from_dict(cls, d: dict) -> AgentConfig:
        """The config as a policy file stores it (dataclasses.asdict, maybe through JSON: lists become tuples
        again); keys this version does not know are left out."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


# ---------------------------------------------------------------------------------------------------------------------
# What every agent shares: the policy's nets, features, one gradient step, acting
# ---------------------------------------------------------------------------------------------------------------------
def make_policy_nets(cfg: AgentConfig, device, seed: int | None = None) -> tuple[ObsEncoder, Actor]:
    """The observation encoder and the actor on it, as cfg says, on `device`. Their random initialisation draws
    from torch's global RNG, seeded here with `seed` where given, the encoder first."""
    if seed is not None:
        torch.manual_seed(seed)
    encoder = ObsEncoder(cfg.obs_keys, cfg.encoder, cfg.state_mask, cfg.pretrained, cfg.allow_random, cfg.bf16,
                         cfg.freeze_encoder).to(device)
    actor = Actor(encoder.out_dim, cfg.hidden, cfg.layer_norm, cfg.dropout, cfg.squash).to(device)
    return encoder, actor


def features(encoder: ObsEncoder, obs: dict, cfg: AgentConfig) -> torch.Tensor:
    """Features of a batch of observations, DrQ-augmented where cfg says so: obs tensors (B, ...) -> (B, D)."""
    return encoder(augment_obs(obs, cfg.augment, cfg.trunk_shift))


def gradient_step(opt: torch.optim.Optimizer, loss: torch.Tensor):
    """One optimizer step on loss: zero the grads, backpropagate, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def _inv_softplus(x: float) -> float:
    return float(math.log(math.expm1(x)))


def to_torch(batch_obs: dict, device) -> dict:
    """numpy obs dict (B, ...) -> torch: state float32, image-like keys uint8 (the encoders scale them)."""
    return {k: torch.as_tensor(v, device=device) for k, v in batch_obs.items()}


@torch.no_grad()
def act_once(encoder: nn.Module, actor: nn.Module, obs_keys, obs: dict, device, deterministic: bool) -> np.ndarray:
    """Unbatched numpy obs dict -> action (7,) float32 in [-1, 1]; both nets in eval mode (no dropout) for the
    call, then back in the mode they were in. The one acting path of SACAgent, BCAgent and loaded policies."""
    modes = encoder.training, actor.training
    encoder.eval()
    actor.eval()
    dt = next(actor.parameters()).dtype                 # float32, or float64 in an fp64 policy (LoadedPolicy)
    o = {k: torch.as_tensor(np.asarray(obs[k])[None], device=device) for k in obs_keys}
    o = {k: v.to(dt) if v.is_floating_point() else v for k, v in o.items()}   # the state; images stay uint8
    a, _ = actor(encoder(o), deterministic)
    encoder.train(modes[0])
    actor.train(modes[1])
    return np.clip(a[0].float().cpu().numpy(), -1, 1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------------
# Agents
# ---------------------------------------------------------------------------------------------------------------------
class SACAgent:
    """SAC (encoder 'none'), RLPD (ensemble 10 / subsample 2, LayerNorm + dropout, UTD; the 50/50 demo sampling is
    replay.Sampler's) and DrQ (+ an encoder and random-shift augmentation) from one AgentConfig.

    Nets: the encoder (shared; trained by the critic loss only), the actor, the critic ensemble and its target copy
    (MLPs only: next observations go through the online encoder under no_grad, DrQ-v2 style; the reference also kept
    a target copy of the encoder, one more encoder pass per update), and the temperature alpha = softplus(param)."""

    def __init__(self, cfg: AgentConfig, device=None, seed: int = 0):
        self.cfg = cfg
        self.device = pick_device(device)
        self.encoder, self.actor = make_policy_nets(cfg, self.device, seed)
        d = self.encoder.out_dim
        self.critic = Critic(d, cfg.hidden, cfg.ensemble, cfg.layer_norm, cfg.dropout).to(self.device)
        self.critic_target = Critic(d, cfg.hidden, cfg.ensemble, cfg.layer_norm, cfg.dropout).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)  # moves only by Polyak averaging
        self.temp_param = torch.tensor(_inv_softplus(cfg.init_temperature), device=self.device, requires_grad=True)
        enc_params = [p for p in self.encoder.parameters() if p.requires_grad]  # frozen trunks excluded
        self.critic_opt = fast.adam(list(self.critic.parameters()) + enc_params, cfg.lr)  # critic loss trains encoder
        self.actor_opt = fast.adam(self.actor.parameters(), cfg.lr)
        self.temp_opt = fast.adam([self.temp_param], cfg.lr)
        self.bc_opt = fast.adam(list(self.actor.parameters()) + enc_params, cfg.lr)  # warm start only
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.gen = torch.Generator().manual_seed(seed)  # ensemble subsample draws
        self.updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return F.softplus(self.temp_param)

    def act(self, obs: dict, deterministic: bool = False) -> np.ndarray:
        """Unbatched obs dict (numpy) -> action (7,) float32. Deterministic = tanh of the mean."""
        return act_once(self.encoder, self.actor, self.cfg.obs_keys, obs, self.device, deterministic)

    # -- losses -------------------------------------------------------------------------------------------------------
    def critic_loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Soft TD loss of the ensemble with a randomised clipped double-Q target (REDQ / RLPD):
            y   = r + gamma * mask * (min_{i in M} Q'_i(s', a') - alpha * log pi(a'|s')),   a' ~ pi(.|s')
            L_Q = mean over members e and batch of (Q_e(s, a) - y)^2
        M: cfg.subsample of the cfg.ensemble target members, drawn without replacement at every update; mask =
        1 - terminated (a truncated episode still bootstraps); without cfg.backup_entropy the alpha term is left out.
        batch: torch dict of obs, action (B, 7), reward (B,), mask (B,), next_obs.
        -> (L_Q, features of s (with grad: this loss is what trains the encoder), metrics)."""
        cfg, r, mask = self.cfg, batch["reward"], batch["mask"]
        feat = features(self.encoder, batch["obs"], cfg)                          # (B, D), grad -> encoder
        with torch.no_grad():
            next_feat = features(self.encoder, batch["next_obs"], cfg)            # own random shift, online encoder
            next_a, next_logp = self.actor(next_feat)                             # a' ~ pi(.|s'): (B, 7), (B,)
            # the target critic is never put in eval mode: its dropout is on here, as in the critic
            q_next = self.critic_target(next_feat, next_a)                        # (E, B)
            subset = torch.randperm(cfg.ensemble, generator=self.gen)[:cfg.subsample].to(self.device)
            q_next = q_next.index_select(0, subset).min(0).values                 # (B,) min over M
            y = r + cfg.discount * mask * q_next
            if cfg.backup_entropy:
                y = y - cfg.discount * mask * self.alpha * next_logp
        q = self.critic(feat, batch["action"])                                    # (E, B)
        loss = (q - y.unsqueeze(0)).pow(2).mean()
        return loss, feat, {"critic_loss": loss.detach(), "q": q.detach().mean()}

    def actor_loss(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Actor and temperature losses; feat must already be detached (the actor never trains the encoder):
            L_pi    = mean_b (alpha * log pi(a|s) - mean_e Q_e(s, a)),   a ~ pi(.|s) reparameterised
            L_alpha = alpha * (H - H_target),   H = -mean_b log pi(a|s)   (alpha grows while H < H_target)
        The mean over the ensemble, not the min, as SERL and RLPD. -> (L_pi, L_alpha, metrics)."""
        a, logp = self.actor(feat)                                                # (B, 7), (B,)
        q = self.critic(feat, a).mean(0)                                          # (B,)
        alpha = self.alpha
        loss = (alpha.detach() * logp - q).mean()
        entropy = -logp.detach().mean()
        temp_loss = alpha * (entropy - self.cfg.target_entropy)
        return loss, temp_loss, {"actor_loss": loss.detach(), "entropy": entropy, "alpha": alpha.detach(),
                                 "q_abs": q.detach().abs().mean()}

    # -- updates ------------------------------------------------------------------------------------------------------
    def update_critic(self, batch: dict) -> dict:
        """One critic step (the critic and the encoder's trainable parts) and the target's Polyak step -> metrics."""
        return self._critic_step(batch)[1]

    def _critic_step(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """update_critic, also returning the features of s it computed (update() hands them to the actor step)."""
        loss, feat, metrics = self.critic_loss(batch)
        gradient_step(self.critic_opt, loss)
        fast.polyak_update_(self._target_params, self._critic_params, self.cfg.tau)  # target <- lerp(target, Q, tau)
        self.updates += 1
        return feat, metrics

    def update_actor(self, batch: dict, feat: torch.Tensor) -> dict:
        """One actor step and one temperature step on the features of batch's obs (from its critic step). With
        cfg.bc_weight (not in the paper) the actor loss gets a TD3+BC term on the batch's demo rows."""
        cfg = self.cfg
        feat = feat.detach()  # the actor sees detached features: only the critic loss trains the encoder
        with fast.no_weight_grads(self._critic_params):  # the actor loss needs dQ/da only, not the critic's grads
            loss, temp_loss, metrics = self.actor_loss(feat)
            q_abs = metrics.pop("q_abs")
            if cfg.bc_weight > 0 and "is_demo" in batch and bool(batch["is_demo"].any()):
                demo = batch["is_demo"] > 0
                mean, _ = self.actor.dist_params(feat[demo])
                bc = action_mse(torch.tanh(mean), batch["action"][demo])
                loss = loss + cfg.bc_weight * max(float(q_abs), 10.0) * bc  # floor: early Q is ~0
                metrics["bc_mse"] = bc.detach()
            gradient_step(self.actor_opt, loss)
        gradient_step(self.temp_opt, temp_loss)
        return metrics

    def update(self, batches: list) -> dict:
        """One learner step at update-to-data ratio len(batches) (RLPD; reference: utd-1 update_critics + 1
        update_high_utd): a critic step on each batch (each a fresh sample), then the actor and temperature steps
        on the last batch with the features its critic step computed. -> metrics of the last batch (floats)."""
        for batch in batches[:-1]:
            self.update_critic(batch)
        feat, metrics = self._critic_step(batches[-1])
        metrics.update(self.update_actor(batches[-1], feat))
        return {k: float(v) for k, v in metrics.items()}

    def bc_pretrain_step(self, batch) -> float:
        """Warm start (NOT in the paper): one maximum-likelihood step of the tanh-Gaussian actor on demo actions.
        Here the BC loss also trains the trainable encoder (own Adam), so the actor starts from useful features;
        once RL starts, only the critic trains the encoder again."""
        cfg = self.cfg
        feat = features(self.encoder, batch["obs"], cfg)
        if self.encoder.net is not None and cfg.bc_feature_dropout > 0:
            # modality dropout: drop the image/voxel features of some samples so that 20 demos cannot be memorised
            # through them alone (the state part of the features is always kept)
            d = self.encoder.net.out_dim
            keep = (torch.rand(feat.shape[0], 1, device=feat.device) >= cfg.bc_feature_dropout).to(feat.dtype)
            feat = torch.cat([feat[:, :d] * keep, feat[:, d:]], -1)
        # NLL alone lets the std head absorb rare, sharp decisions (suction on at contact: ~12 % of demo steps);
        # the MSE of the deterministic action tanh(mean) makes the mean itself fit them
        mean, std = self.actor.dist_params(feat)
        loss = -self.actor.log_prob_given(mean, std, batch["action"]).mean() * cfg.bc_nll_weight + \
            action_mse(torch.tanh(mean), batch["action"])
        gradient_step(self.bc_opt, loss)
        return loss.item()

    # -- state --------------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"encoder": self.encoder.state_dict(), "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
                "temp_param": self.temp_param.detach().cpu(), "critic_opt": self.critic_opt.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "temp_opt": self.temp_opt.state_dict(),
                "gen": self.gen.get_state(), "updates": self.updates}

    def load_state_dict(self, sd: dict, policy_only: bool = False):
        self.encoder.load_state_dict(sd["encoder"])
        self.actor.load_state_dict(sd["actor"])
        if policy_only:
            return
        self.critic.load_state_dict(sd["critic"])
        self.critic_target.load_state_dict(sd["critic_target"])
        with torch.no_grad():
            self.temp_param.copy_(sd["temp_param"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.temp_opt.load_state_dict(sd["temp_opt"])
        self.gen.set_state(sd["gen"])
        self.updates = sd["updates"]


class BCAgent:
    """Behavioural cloning (paper Sec. III-B): a Gaussian policy on the same encoders trained by maximum likelihood
    of the demo actions. Reference (bc_noimg): MLP [256, 256] tanh, no LayerNorm, NON-squashed Gaussian; acting
    deterministically returns the mean clipped to [-1, 1]. The encoder is trained by the BC loss here.
    Not in the reference: cfg.bc_min_std, the std floor inside the loss (see loss())."""

    def __init__(self, cfg: AgentConfig, device=None, seed: int = 0):
        self.cfg = cfg
        self.device = pick_device(device)
        self.encoder, self.actor = make_policy_nets(cfg, self.device, seed)
        params = list(self.actor.parameters()) + [p for p in self.encoder.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(params, lr=cfg.lr)
        self.updates = 0

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """-log pi(a_demo | obs), mean over the batch, with the std clipped below at cfg.bc_min_std (non-squashed
        policy; a squashed one uses Actor.log_prob as is). Why the floor: on deterministic demos some action dims
        are fitted almost exactly (std -> 1e-5, weight 1/std^2 ~ 1e10 on the shared layers), while the rare, sharp
        suction decision (a[6] = 1 in ~12 % of steps) is cheaper to absorb in a large std than to fit with the mean:
        with the reference's 1e-5 the mean of a[6] stays ~0.25 at the demos' suction steps (docs/RESULTS.md, BC)."""
        feat = features(self.encoder, batch["obs"], self.cfg)                   # (B, D), grad -> encoder
        a = batch["action"]                                                       # (B, 7)
        mean, std = self.actor.dist_params(feat)                                  # (B, 7) each
        if not self.actor.squash:
            std = std.clamp_min(self.cfg.bc_min_std)
        nll = -self.actor.log_prob_given(mean, std, a).mean()
        if self.actor.squash:
            mean = torch.tanh(mean)                                               # the action it acts with
        with torch.no_grad():
            on = a[:, 6] > 0.5
            m = {"bc_loss": nll.detach(), "bc_mse": action_mse(mean, a),
                 "suction_on_mean": mean[on, 6].mean() if bool(on.any()) else torch.tensor(float("nan"))}
        return nll, m

    def update(self, batches: list) -> dict:
        """One BC step on the last batch -> metrics (floats)."""
        loss, m = self.loss(batches[-1])
        gradient_step(self.opt, loss)
        self.updates += 1
        return {k: float(v) for k, v in m.items()}

    def act(self, obs: dict, deterministic: bool = True) -> np.ndarray:
        return act_once(self.encoder, self.actor, self.cfg.obs_keys, obs, self.device, deterministic)

    def state_dict(self) -> dict:
        return {"encoder": self.encoder.state_dict(), "actor": self.actor.state_dict(), "opt": self.opt.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, sd: dict, policy_only: bool = False):
        self.encoder.load_state_dict(sd["encoder"])
        self.actor.load_state_dict(sd["actor"])
        if not policy_only:
            self.opt.load_state_dict(sd["opt"])
            self.updates = sd["updates"]


def make_agent(kind: str, cfg: AgentConfig, device=None, seed: int = 0):
    """Agent kind (train.py --agent) -> agent: sac and drq are the same SACAgent (DrQ = an encoder + augment)."""
    if kind in ("sac", "drq"):
        return SACAgent(cfg, device, seed)
    if kind == "bc":
        return BCAgent(cfg, device, seed)
    raise ValueError(f"agent {kind!r} unknown; choose from sac, drq, bc")


# ---------------------------------------------------------------------------------------------------------------------
# Policy files and loaded policies
# ---------------------------------------------------------------------------------------------------------------------
def policy_payload(kind: str, agent, symmetry: bool, extra: dict | None = None) -> dict:
    """What a loaded policy needs (small: no critic/optimizers): agent kind, AgentConfig, encoder + actor weights."""
    return {"format": "suction-serl-policy-v1", "agent": kind, "agent_config": dataclasses.asdict(agent.cfg),
            "symmetry": symmetry, "encoder": agent.encoder.state_dict(), "actor": agent.actor.state_dict(),
            **(extra or {})}


PRECISIONS = ("fp64", "fp32", "bf16", "run")   # how a loaded policy computes (LoadedPolicy.use_precision)


class LoadedPolicy:
    """policy contract: reset(seed), act(obs) -> (7,) float32, deterministic (tanh of the mean; BC: clipped mean),
    with the run's symmetry and state mask applied internally."""

    def __init__(self, kind: str, cfg: AgentConfig, encoder_sd, actor_sd, symmetry: bool, device=None,
                 ft_filter: bool = True):
        self.kind, self.cfg = kind, cfg
        self.device = pick_device(device)
        # the weights come from the file: no pretrained file is read, the random init is overwritten
        self.encoder, self.actor = make_policy_nets(dataclasses.replace(cfg, pretrained=encoders.RESTORED),
                                                    self.device)
        self.encoder.eval()
        self.actor.eval()
        self.load_weights(encoder_sd, actor_sd)
        self.sym = Symmetry(0) if symmetry else None
        # cfg.ft_filter applied here, unless the env this policy acts in applies it (agent_env: ft_filter=False)
        self.filt = FTFilter(cfg.ft_filter) if ft_filter and cfg.ft_filter else None
        self.deterministic = True  # the async actor process samples (False); evaluation uses the mode
        self.precision = "run"     # as built: fp32 weights, the run's cfg.bf16; load_policy sets fp64

    def use_precision(self, precision: str) -> "LoadedPolicy":
        """How the nets compute (PRECISIONS): fp64 = float64 weights and activations, the action rounded to float32:
        the same numbers on every CPU (the kernels differ between CPU kinds, oneDNN's AVX2 and AVX-512 convolutions
        sum in different orders, but in float64 that moves the 16th digit, which the float32 action drops); fp32 =
        faster, but one rounding in an fp32 sum can change a later step, so a 30-episode rate can move by an
        episode or two between CPU kinds (docs/RESULTS.md, "How a number is measured"); bf16 = bf16 autocast in the
        encoder where supported; run = the run's config (cfg.bf16; None there: wherever bf16 runs natively)."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        dtype = torch.float64 if precision == "fp64" else torch.float32
        self.encoder.to(dtype)
        self.actor.to(dtype)
        encoders.set_amp(self.encoder, {"fp64": False, "fp32": False, "bf16": True, "run": self.cfg.bf16}[precision])
        self.precision = precision
        return self

    def load_weights(self, encoder_sd, actor_sd):
        self.encoder.load_state_dict(encoder_sd)
        self.actor.load_state_dict(actor_sd)

    def reset(self, seed: int | None = None):
        if self.sym is not None:
            self.sym.reset(seed)
        if self.filt is not None:
            self.filt.reset()

    def act(self, obs: dict) -> np.ndarray:
        if self.filt is not None:
            obs = self.filt.obs(obs)
        if self.sym is not None:
            obs = self.sym.obs(obs)
        a = act_once(self.encoder, self.actor, self.cfg.obs_keys, obs, self.device, self.deterministic)
        return self.sym.action_to_env(a) if self.sym is not None else a


def snapshot_policy(kind: str, agent, precision: str = "fp64") -> LoadedPolicy:
    """The training agent's current encoder and actor as a deterministic LoadedPolicy in `precision` (copies: the
    agent trains on untouched), for an env that applies the symmetry and the F/T filter itself (agent_env):
    train.py's evaluations, in fp64 like evaluate.py's."""
    return LoadedPolicy(kind, agent.cfg, agent.encoder.state_dict(), agent.actor.state_dict(), False, agent.device,
                        ft_filter=False).use_precision(precision)


POLICY_KEYS = ("agent", "agent_config", "encoder", "actor", "symmetry")   # what a policy payload holds (format aside)


def load_policy(path: str, device=None, precision: str = "fp64") -> LoadedPolicy:
    """Run dir (uses its policy.pt, else checkpoint.pt) or a checkpoint/policy file -> deterministic policy object.
    precision (LoadedPolicy.use_precision): fp64 (default: the same numbers on every CPU), fp32, bf16 or run. A
    file that is not a policy, or one whose payload does not load (an odd dict, keys missing, weights of another
    shape), is one ValueError naming the file and what is wrong."""
    if os.path.isdir(path):
        for name in ("policy.pt", "checkpoint.pt"):
            if os.path.exists(os.path.join(path, name)):
                path = os.path.join(path, name)
                break
        else:
            raise FileNotFoundError(f"{path}: run dir holds neither policy.pt nor checkpoint.pt")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: policy file not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # corrupt / not a torch file
        raise ValueError(f"{path}: not a readable policy checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: not a suction-serl checkpoint (top level is {type(ck).__name__})")
    pol = ck.get("policy", ck)  # checkpoint.pt nests the policy payload under 'policy'
    if not isinstance(pol, dict):
        raise ValueError(f"{path}: not a suction-serl policy ('policy' is a {type(pol).__name__}, not a dict)")
    if pol.get("format") != "suction-serl-policy-v1":
        raise ValueError(f"{path}: not a suction-serl policy (format {pol.get('format')!r})")
    missing = [k for k in POLICY_KEYS if k not in pol]
    if missing:
        raise ValueError(f"{path}: policy payload lacks {', '.join(map(repr, missing))}")
    for k, t in (("agent", str), ("agent_config", dict), ("encoder", dict), ("actor", dict)):
        if not isinstance(pol[k], t):
            raise ValueError(f"{path}: policy payload's {k!r} is a {type(pol[k]).__name__}, not a {t.__name__}")
    try:
        loaded = LoadedPolicy(pol["agent"], AgentConfig.from_dict(pol["agent_config"]), pol["encoder"],
                              pol["actor"], bool(pol["symmetry"]), device)
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError) as e:
        what = " ".join(str(e).split())   # load_state_dict's report spans lines
        raise ValueError(f"{path}: policy does not load ({type(e).__name__}: "
                         f"{what[:300] + ' ...' if len(what) > 300 else what})") from None
    return loaded.use_precision(precision)
