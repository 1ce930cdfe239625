"""train.py — training script: SAC / RLPD-style DrQ / BC on state, RGB, depth or voxel observations of the sim.

`python train.py` runs the CPU default (DrQ on voxels, short protocol, ends with an evaluation);
`python train.py --preset paper ...` the paper's protocol (UTD 8, batch 128, 20k env steps). `--help` lists every field.
Run dir layout (runs/<name>/): config.json, checkpoint.pt (networks, optimizers, temperature, step, RNG states;
atomic), online.npz + demo.npz (replay buffers, atomic), policy.pt (small: encoder + actor, what load_policy needs),
progress.csv, eval.json, TensorBoard events. `--resume RUN_DIR [--steps N]` continues a killed run.
Owns the loop only; algorithms and buffers live in agents.py, rollouts/metrics in episodes.py.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import random
import time
import types
import typing
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

import agents
import fast
from files import atomic_torch_save, atomic_write, atomic_write_json

OBS_ENCODER = {"state": "none", "rgb": "resnet18", "depth": "depth", "voxel": "voxnet"}  # --encoder auto


def F(default, help: str, **kw):
    """A dataclass field whose doc string becomes its --help line."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: default, metadata={"help": help, **kw})
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    """Every knob of a training run. Defaults = the CPU protocol (README agents section); --preset paper sets the
    paper's values for the fields you do not give explicitly."""
    agent: Literal["sac", "drq", "bc"] = F("drq", "algorithm: sac (state), drq (RLPD + DrQ augmentation, any obs), bc")
    obs: Literal["state", "rgb", "depth", "voxel"] = F("voxel", "observation besides the 27-D state")
    encoder: Literal["auto", "none", "resnet18", "resnet10", "depth", "depth-pretrained", "voxnet", "voxnet-pretrained",
                     "pointnet"] = F(
        "auto", "encoder (auto: state->none, rgb->resnet18, depth->depth, voxel->voxnet)")
    pretrained: str | None = F(None, "encoder weights file (ResNet ImageNet .pth / VoxNet .pt or .npz / depth .pt)")
    allow_random_weights: bool = F(False, "go on with random encoder weights when no pretrained file is found")
    symmetry: bool = F(False, "4-fold z-rotation symmetry wrapper (paper Sec. IV-E, the 'sym.' policies)")
    state_mask: Literal["all", "none", "gripper", "no_force_torque", "gripper_force_pos"] = F(
        "all", "which of the 27 state dims the nets see (agent bc: gripper_force_pos, see BC_DEFAULTS)")
    preset: Literal["cpu", "paper"] = F("cpu", "cpu: the short protocol that fits a 2-core CPU; paper: UTD 8, batch 128, 20k steps")
    demos: str | None = F(None, "demo .npz (contract format); default demos/<obs>_20.npz, recorded with the scripted expert if missing")
    n_demos: int = F(20, "successful scripted-expert demos to record when the demo file is missing")
    boxes: str = F("seen", "box set for training (seen | unseen | JSON path)")
    eval_boxes: str = F("seen", "box set for the periodic and final evaluation")
    backend: Literal["pybullet", "real"] = F("pybullet", "pybullet (the sim) | real (UR5e + EPick + 2 D405s: needs --env-kw "
                                             "and --demos; no in-run evaluation, use evaluate.py --backend real)")
    env_kw: str = F("", "JSON object of extra BoxPickEnv / backend kwargs, e.g. "
                        "'{\"robot_ip\": \"192.168.1.10\", \"camera_serials\": [\"...\", \"...\"]}'")
    steps: int = F(1000, "env steps (agent bc: gradient steps)")
    seed: int = F(1, "seed of networks, env starts and sampling")
    # --- agent (reference voxel-serl.md §9) ---
    ensemble: int = F(10, "critic ensemble size")
    subsample: int = F(2, "target = min over this many ensemble members (without replacement)")
    hidden: tuple[int, ...] = F((256, 256), "actor and critic MLP widths")
    layer_norm: bool = F(True, "LayerNorm in actor and critic MLPs")
    dropout: float = F(0.1, "dropout in actor and critic MLPs")
    discount: float = F(0.99, "discount")
    tau: float = F(0.005, "Polyak rate of the target critic")
    init_temperature: float = F(0.01, "initial SAC temperature (softplus-parameterised)")
    target_entropy: float = F(-7.0, "target entropy")
    backup_entropy: bool = F(True, "subtract discount*mask*alpha*logp in the TD target")
    lr: float = F(3e-4, "Adam lr for actor, critic(+encoder) and temperature (the reference ran 3e-3)")
    utd: int = F(2, "critic updates per learner step (utd-1 critic-only + 1 critic+actor+temperature)")
    batch_size: int = F(32, "batch size (half from demos with symmetric sampling)")
    augment: bool = F(True, "DrQ random shifts (2-D pad 4, 3-D pad 3)")
    bf16: bool | None = F(None, "bf16 autocast in conv encoders (default: encoders.py's auto choice)")
    trunk_shift: int = F(0, "voxnet-pretrained with --no-augment: random-shift the cached max-pool features by up to N "
                            "cells (1 cell = 4 voxels), augmentation that keeps the trunk cache (not in the paper)")
    freeze_encoder: bool = F(False, "voxnet-pretrained with ALL its convs frozen (the paper trains conv3 on; not in the "
                             "paper); without augmentation each stored observation's frozen-prefix output is computed once "
                             "and cached (also the ResNets, and voxnet-pretrained up to its max-pool without this flag), "
                             "here ~30x cheaper learner steps. --obs voxel: also sets "
                             "FROZEN_DEFAULTS (voxnet-pretrained, no augmentation, batch 128, UTD 4, 10k steps); "
                             "--obs depth: the same with depth-pretrained (sim-pretrained depth CNN, convs + SLE frozen)")
    # --- data ---
    demo_sampling: Literal["symmetric", "shared"] = F("symmetric", "symmetric: 50/50 demo/online batches (paper, RLPD); shared: demos in the online FIFO (public code)")
    buffer_capacity: int = F(100_000, "online replay capacity in observations (shared mode: the reference used 10000)")
    training_starts: int = F(300, "learning starts when the buffers hold this many transitions (demos count)")
    random_steps: int = F(0, "uniform random actions for the first N env steps")
    updates_per_step: float = F(0.5, "learner steps per env step (each = utd critic updates + 1 actor update)")
    bc_warmstart: int = F(500, "actor maximum-likelihood steps on the demos before RL (0 = off; not in the paper)")
    bc_feature_dropout: float = F(0.5, "warm start: zero the encoder features of this share of samples (modality dropout; not in the paper)")
    critic_warmup: int = F(0, "critic-only learner steps on the demos before RL (0 = off; not in the paper)")
    bc_nll_weight: float = F(0.01, "warm start: weight of the NLL next to the MSE of tanh(mean) (fits the exploration std; not in the paper)")
    bc_weight: float = F(4.0, "TD3+BC-style actor term on the demo half of each batch (0 = off; not in the paper)")
    bc_min_std: float = F(0.1, "agent bc: std floor inside -log pi(a_demo) (the reference: 1e-5, = --preset paper)")
    # --- logging / eval / checkpoints ---
    eval_every: int = F(250, "evaluate every N env steps (0 = only at the end)")
    eval_episodes: int = F(10, "episodes per periodic evaluation")
    final_eval_episodes: int = F(30, "episodes of the final evaluation (the paper: 30)")
    checkpoint_every: int = F(250, "checkpoint every N env steps")
    run_name: str | None = F(None, "run dir name under runs_dir (default: <agent>-<obs>-<encoder>[-sym]-s<seed>)")
    runs_dir: str = F("runs", "where run dirs go")
    resume: str | None = F(None, "continue the run in this dir (its config; --steps may raise the budget; --threads, "
                                 "--device and --progress may change too)")
    device: str = F("auto", "auto (CUDA if available) | cpu | cuda")
    threads: int = F(0, "torch CPU threads (0 = half the cores, at least 1: on 2 shared cores 2 threads oversubscribe)")
    progress: bool = F(True, "tqdm progress bar")
    async_: bool = F(False, "actor and learner in two processes (torch.multiprocessing)", flag="--async")
    weights_every: int = F(10, "async: learner steps between weight pushes to the actor")
    plot: str | None = F(None, "only plot this run dir's progress.csv (learning curve PNG) and exit")
    plot_out: str | None = F(None, "PNG path for --plot (default RUN_DIR/curve.png)")
    baseline: float | None = F(None, "--plot: draw this success rate (e.g. the behaviour tree's) as a line")


PAPER_PRESET = dict(utd=8, batch_size=128, steps=20_000, eval_every=2000, eval_episodes=10, training_starts=500,
                    bc_warmstart=0, critic_warmup=0, bc_weight=0.0, bc_feature_dropout=0.0, checkpoint_every=1000, updates_per_step=1.0)
# --agent bc (steps = gradient steps). The reference (voxel-serl.md §9, bc_noimg): batch 2048, full 27-D state, std floor
# 1e-5, the checkpoint of step 5000 evaluated = PAPER_BC. That recipe gives 0-20 % on the 20 scripted-expert demos here
# (README agents: BC); BC_DEFAULTS is what works on them: std floor 0.1 (else the std absorbs the rare suction decision),
# state = gripper, force, pos (the 320 deterministic demo steps let the net key on the action history and velocities,
# its own past outputs: "copycat"), 2000 steps (5 seeds x 30 episodes: 60-100 % at step 5000, 77-100 % at 2000).
BC_DEFAULTS = dict(steps=2000, batch_size=2048, state_mask="gripper_force_pos", bc_min_std=0.1, eval_every=500,
                   eval_episodes=10, checkpoint_every=500)
PAPER_BC = dict(steps=5000, batch_size=2048, state_mask="all", bc_min_std=1e-5, eval_every=1000, eval_episodes=10,
                checkpoint_every=1000)
# --agent sac --obs state, CPU protocol (env steps cost ~2 ms here, so the learner sets the pace): the shared CPU defaults
# (batch 32, UTD 2, 0.5 learner steps per env step, 1000 steps) plus batch 128, UTD 4, one learner step per env step,
# 5000 env steps (~10 min on one core): 93-97 % seen in 2 seeds, training episodes succeeding from ~2k steps on, no
# collapse to 9k steps (README agents: Baselines). --preset paper keeps the reference's UTD 8 / batch 2048 / 20k.
SAC_STATE_DEFAULTS = dict(steps=5000, batch_size=128, utd=4, updates_per_step=1.0, eval_every=500)
# --freeze-encoder (voxel, CPU protocol; not in the paper): pretrained VoxNet with every conv frozen, no augmentation, so
# the replay buffers cache the trunk output and a learner step costs ~0.15 s instead of ~4.7 s: the SAC-on-state recipe
# fits (batch 128, UTD 4, one learner step per env step), for 10k env steps (~35 min on one core; at 5k, 73-97 % over
# 3 seeds, at 10k 87-93 % on the test seeds). README agents: "RL that improves on the demos".
# The encoder per obs: voxnet-pretrained, or for --obs depth (not in the paper) the same recipe on the sim-pretrained
# depth CNN (weights/depth_sim.pt, convs + SLE readout frozen and cached, the Dense bottleneck trains). README agents:
# "Depth against voxels, both frozen".
FROZEN_DEFAULTS = dict(augment=False, **{**SAC_STATE_DEFAULTS, "steps": 10_000})
FROZEN_ENCODER = {"voxel": "voxnet-pretrained", "depth": "depth-pretrained"}


# --------------------------------------------------------------------------------------------- dataclass -> argparse
def _flag(f) -> str:
    return f.metadata.get("flag", "--" + f.name.rstrip("_").replace("_", "-"))


def build_parser(cls=TrainConfig) -> argparse.ArgumentParser:
    """One --flag per dataclass field; help = the field's doc; Literal -> choices; bool -> --x/--no-x."""
    p = argparse.ArgumentParser(prog="train.py", description=(cls.__doc__ or "").split("\n")[0],
                                argument_default=argparse.SUPPRESS)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kw = dict(dest=f.name, help=f"{f.metadata.get('help', '')} (default: {default})")
        args = typing.get_args(t)
        if typing.get_origin(t) in (typing.Union, types.UnionType):  # X | None
            t = next(a for a in args if a is not type(None))
            args = typing.get_args(t)
        if t is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(t) is Literal:
            kw.update(choices=list(args), type=type(args[0]))
        elif typing.get_origin(t) is tuple:
            kw.update(nargs="+", type=args[0])
        else:
            kw["type"] = t
        p.add_argument(_flag(f), **kw)
    return p


def parse_config(argv=None) -> tuple[TrainConfig, set]:
    ns = vars(build_parser().parse_args(argv))
    cfg = TrainConfig()
    preset = ns.get("preset", cfg.preset)
    if preset == "paper":
        cfg = dataclasses.replace(cfg, **PAPER_PRESET)
        if ns.get("agent", cfg.agent) == "sac":
            cfg = dataclasses.replace(cfg, batch_size=2048)  # reference SAC-on-state batch
    agent, obs = ns.get("agent", cfg.agent), ns.get("obs", cfg.obs)
    if agent == "bc":  # BC's own defaults (flags given explicitly still win below)
        cfg = dataclasses.replace(cfg, **(PAPER_BC if preset == "paper" else BC_DEFAULTS))
    elif agent == "sac" and obs == "state" and preset == "cpu":
        cfg = dataclasses.replace(cfg, **SAC_STATE_DEFAULTS)
    elif ns.get("freeze_encoder") and obs in FROZEN_ENCODER and preset == "cpu":
        cfg = dataclasses.replace(cfg, encoder=FROZEN_ENCODER[obs], **FROZEN_DEFAULTS)
    for k, v in ns.items():
        if isinstance(v, list):
            v = tuple(v)
        setattr(cfg, k, v)
    extra_env_kwargs(cfg)  # a bad --env-kw is one line now, not after minutes of setup
    if cfg.backend == "real":
        if not cfg.demos and not cfg.resume:
            raise SystemExit("train.py: --backend real needs --demos (record them with teleop.py --device spacemouse "
                             "--backend real); the scripted expert is sim-only")
        cfg.eval_every, cfg.final_eval_episodes = 0, 0  # one robot: evaluate afterwards with evaluate.py --backend real
    return cfg, set(ns)


# --------------------------------------------------------------------------------------------- setup helpers
def obs_keys(cfg: TrainConfig) -> tuple:
    return ("state",) if cfg.obs == "state" else ("state", cfg.obs)


def encoder_kind(cfg: TrainConfig) -> str:
    return OBS_ENCODER[cfg.obs] if cfg.encoder == "auto" else cfg.encoder


def agent_config(cfg: TrainConfig) -> agents.AgentConfig:
    enc = encoder_kind(cfg)
    if cfg.obs == "state" and enc != "none":
        raise ValueError(f"--obs state takes no encoder (got --encoder {enc})")
    if cfg.obs != "state" and enc == "none":
        raise ValueError(f"--obs {cfg.obs} needs an encoder")
    return agents.AgentConfig(
        obs_keys=obs_keys(cfg), encoder=enc, pretrained=cfg.pretrained, allow_random=cfg.allow_random_weights,
        state_mask=cfg.state_mask, hidden=tuple(cfg.hidden), ensemble=cfg.ensemble, subsample=cfg.subsample,
        layer_norm=cfg.layer_norm if cfg.agent != "bc" else False, dropout=cfg.dropout if cfg.agent != "bc" else 0.0,
        discount=cfg.discount, tau=cfg.tau, init_temperature=cfg.init_temperature, target_entropy=cfg.target_entropy,
        backup_entropy=cfg.backup_entropy, lr=cfg.lr, utd=cfg.utd, batch_size=cfg.batch_size,
        augment=cfg.augment and cfg.agent == "drq", bf16=cfg.bf16, trunk_shift=cfg.trunk_shift, freeze_encoder=cfg.freeze_encoder, squash=cfg.agent != "bc", bc_weight=cfg.bc_weight,
        bc_feature_dropout=cfg.bc_feature_dropout, bc_nll_weight=cfg.bc_nll_weight, bc_min_std=cfg.bc_min_std)


def make_env(cfg: TrainConfig, boxes: str, seed: int):
    import env as envmod  # library module (ENV helper); imported here so agents-only tools stay light
    e = envmod.BoxPickEnv(**env_kwargs(cfg, boxes, seed))
    return agents.SymmetryWrapper(e, seed=seed) if cfg.symmetry else e


def default_run_name(cfg: TrainConfig) -> str:
    return f"{cfg.agent}-{cfg.obs}-{encoder_kind(cfg)}{'-frozen' if cfg.freeze_encoder else ''}{f'-shift{cfg.trunk_shift}' if cfg.trunk_shift else ''}{'-sym' if cfg.symmetry else ''}-s{cfg.seed}"


def default_demo_path(cfg: TrainConfig) -> str:
    """demos/<obs>_<n>.npz; a run with --env-kw (say a noisier camera) gets its own file, named by a hash of the
    parsed kwargs, so that demos recorded in one sim setting are never reused in another."""
    name = f"{cfg.obs}_{cfg.n_demos}"
    kw = extra_env_kwargs(cfg)
    if kw:
        import hashlib
        name += "_" + hashlib.sha1(json.dumps(kw, sort_keys=True).encode()).hexdigest()[:8]
    return os.path.join("demos", name + ".npz")


def record_demos(cfg: TrainConfig, path: str) -> str:
    """n_demos successful scripted-expert episodes (privileged, sim only) with state + this run's obs key."""
    import behavior_tree
    import episodes
    from tqdm import tqdm
    raw = make_env(dataclasses.replace(cfg, symmetry=False), cfg.boxes, cfg.seed + 12345)
    expert = behavior_tree.ScriptedExpert(raw, seed=cfg.seed)
    n_boxes = raw.unwrapped.n_boxes
    eps, tries = [], 0
    bar = tqdm(total=cfg.n_demos, desc=f"recording demos -> {path}", disable=not cfg.progress)
    while len(eps) < cfg.n_demos:
        if tries > 5 * cfg.n_demos:
            raise RuntimeError(f"scripted expert succeeded only {len(eps)}/{tries} times; demos not recorded")
        ep = episodes.rollout(expert, raw, seed=50_000 + tries, options={"box_index": tries % n_boxes}, keep_obs=True)
        tries += 1
        if ep["success"]:
            eps.append(ep)
            bar.update(1)
    bar.close()
    raw.close()
    episodes.save_demos(path, eps, {"boxes": cfg.boxes, "seed": cfg.seed,
                                    "env": {"obs": list(obs_keys(cfg)), **extra_env_kwargs(cfg)},
                                    "source": "behavior_tree.ScriptedExpert", "tries": tries})
    return path


class AgentPolicy:
    """Policy-contract view of a training agent (deterministic), for episodes.evaluate on the (wrapped) eval env."""

    def __init__(self, agent):
        self.agent = agent

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return self.agent.act(obs, deterministic=True)


def seed_everything(seed: int):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_states() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_states(s: dict):
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])


class Logger:
    """progress.csv (one row per event, fixed columns) + TensorBoard scalars."""
    FIELDS = ["step", "episode", "kind", "return", "success", "success_rate_20", "ep_steps", "sps", "updates",
              "critic_loss", "actor_loss", "q", "alpha", "entropy", "eval_success_rate", "eval_return_mean",
              "eval_time_mean", "wall_s"]

    def __init__(self, run_dir: str):
        from torch.utils.tensorboard import SummaryWriter
        self.path = os.path.join(run_dir, "progress.csv")
        new = not os.path.exists(self.path)
        self.f = open(self.path, "a", newline="")
        self.w = csv.DictWriter(self.f, self.FIELDS, extrasaction="ignore")
        if new:
            self.w.writeheader()
        self.tb = SummaryWriter(run_dir)

    def log(self, row: dict):
        self.w.writerow(row)
        self.f.flush()
        for k, v in row.items():
            if k not in ("step", "kind", "episode") and isinstance(v, (int, float)) and v == v:
                self.tb.add_scalar(f"{row.get('kind', 'train')}/{k}", v, row["step"])

    def close(self):
        self.f.close()
        self.tb.close()


# --------------------------------------------------------------------------------------------- checkpoints
def save_checkpoint(run_dir: str, cfg: TrainConfig, agent, online, demo, state: dict):
    """Atomic: buffers first (npz), then checkpoint.pt (its presence means a complete set), then policy.pt."""
    online.save(os.path.join(run_dir, "online.npz"))
    if demo is not None:
        demo.save(os.path.join(run_dir, "demo.npz"))
    payload = agents.policy_payload(cfg.agent, agent, cfg.symmetry, {"train_config": dataclasses.asdict(cfg)})
    ck = {"format": "suction-serl-checkpoint-v1", "config": dataclasses.asdict(cfg), "agent_state": agent.state_dict(),
          "policy": payload, "rng": rng_states(), **state}
    atomic_torch_save(ck, os.path.join(run_dir, "checkpoint.pt"))
    atomic_torch_save(payload, os.path.join(run_dir, "policy.pt"))


def load_config(run_dir: str) -> TrainConfig:
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir}: not a run dir (no config.json)")
    d = json.load(open(path))
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
    return TrainConfig(**d)


# --------------------------------------------------------------------------------------------- training
def setup(cfg: TrainConfig):
    """-> run_dir, agent, online buffer, demo buffer (or None), sampler, resume state dict."""
    import replay
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 2) // 2))
    device = None if cfg.device == "auto" else cfg.device
    run_dir = cfg.resume or os.path.join(cfg.runs_dir, cfg.run_name or default_run_name(cfg))
    os.makedirs(run_dir, exist_ok=True)
    seed_everything(cfg.seed)
    acfg = agent_config(cfg)
    agent = agents.make_agent(cfg.agent, acfg, device, cfg.seed)
    keys = obs_keys(cfg)
    state = {"step": 0, "episode": 0, "updates_owed": 0.0, "successes": [], "returns": [], "wall_s": 0.0, "warm": False}
    ck_path = os.path.join(run_dir, "checkpoint.pt")
    if cfg.resume and os.path.exists(ck_path):
        ck = torch.load(ck_path, map_location=agent.device, weights_only=False)
        agent.load_state_dict(ck["agent_state"])
        set_rng_states(ck["rng"])
        for k in state:
            state[k] = ck.get(k, state[k])
        online = replay.ReplayBuffer.load(os.path.join(run_dir, "online.npz"))
        online.end_episode()  # the env restarts with a fresh episode
        demo_path = os.path.join(run_dir, "demo.npz")
        demo = replay.ReplayBuffer.load(demo_path) if os.path.exists(demo_path) else None
    else:
        atomic_write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(cfg))
        import episodes
        path = cfg.demos or default_demo_path(cfg)
        if not os.path.exists(path):
            if cfg.demos:
                raise FileNotFoundError(f"{path}: demo file not found")
            print(f"train.py: {path} not found, recording {cfg.n_demos} demos with the scripted expert", flush=True)
            record_demos(cfg, path)
        d = episodes.load_demos(path)
        sym_seed = cfg.seed + 31337 if cfg.symmetry else None
        shapes = {k: d["obs"][k].shape[1:] for k in keys if k in d["obs"]}
        if cfg.demo_sampling == "shared" and cfg.agent != "bc":
            online = replay.buffer_from_demos(d, keys, cfg.buffer_capacity, sym_seed, cfg.seed)
            demo = None
        else:
            demo = replay.buffer_from_demos(d, keys, None, sym_seed, cfg.seed + 1)
            online = replay.ReplayBuffer(shapes, cfg.buffer_capacity if cfg.agent != "bc" else 2, cfg.seed)
    mode = "symmetric" if demo is not None else "shared"
    sampler = replay.Sampler(online, demo, cfg.batch_size, mode, agent.device)
    if replay.attach_trunk_cache(agent, online, demo):
        print(f"train.py: {acfg.encoder} starts with frozen layers and its input is not augmented: each stored "
              f"observation's output of them is computed once and cached"
              + (f" (--trunk-shift {acfg.trunk_shift} shifts the cached features)" if acfg.trunk_shift else ""), flush=True)
    return run_dir, agent, online, demo, sampler, state


def warm_start(cfg, agent, demo, logger, state) -> bool:
    """Optional, not in the paper: actor (+ encoder) max-likelihood on the demos, then critic-only steps on the
    demos (so the first actor updates see a critic that has seen the demos' returns). -> True if it ran."""
    import replay
    from tqdm import tqdm
    if state["warm"] or cfg.agent == "bc" or demo is None or not (cfg.bc_warmstart or cfg.critic_warmup):
        return False
    dsam = replay.Sampler(demo, None, cfg.batch_size, "shared", agent.device)
    bar = tqdm(total=cfg.bc_warmstart + cfg.critic_warmup, desc="warm start (BC, then critic)", disable=not cfg.progress)
    loss = float("nan")
    for i in range(cfg.bc_warmstart):
        loss = agent.bc_pretrain_step(dsam.sample())
        bar.update(1)
        if i % 50 == 0:
            bar.set_postfix(bc_nll=f"{loss:.2f}")
    m = {}
    for i in range(cfg.critic_warmup):
        _, m = agent._critic_step(dsam.sample())
        bar.update(1)
    bar.close()
    logger.log({"step": 0, "kind": "warmstart", "actor_loss": loss, "updates": agent.updates,
                **{k: float(v) for k, v in m.items()}})
    state["warm"] = True
    return True


def evaluate_agent(cfg, agent, n: int, progress: bool) -> dict:
    import episodes
    ev = make_env(cfg, cfg.eval_boxes, cfg.seed + 999)
    try:
        return episodes.evaluate(AgentPolicy(agent), ev, episodes=n, seed=10_000, progress=progress)
    finally:
        ev.close()


def train(cfg: TrainConfig) -> dict:
    import backend
    from tqdm import tqdm
    run_dir, agent, online, demo, sampler, state = setup(cfg)
    logger = Logger(run_dir)
    t_start = time.time() - state["wall_s"]
    if cfg.agent == "bc":
        return train_bc(cfg, run_dir, agent, online, demo, sampler, state, logger)
    env = make_env(cfg, cfg.boxes, cfg.seed)  # before the warm start: unreachable hardware fails in seconds, not minutes
    if warm_start(cfg, agent, demo, logger, state):
        save_checkpoint(run_dir, cfg, agent, online, demo, state)
        import shutil
        shutil.copyfile(os.path.join(run_dir, "policy.pt"), os.path.join(run_dir, "policy_warmstart.pt"))
        if cfg.eval_every:
            ev = evaluate_agent(cfg, agent, cfg.eval_episodes, False)
            logger.log({"step": 0, "kind": "eval", "eval_success_rate": ev["success_rate"],
                        "eval_return_mean": ev["return_mean"], "eval_time_mean": ev["time_mean"],
                        "updates": agent.updates, "wall_s": time.time() - t_start})
            print(f"after warm start: eval success {ev['success_rate']:.2f} return {ev['return_mean']:.1f}", flush=True)
    rng = np.random.default_rng(cfg.seed + state["step"])
    obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"], options={"box_index": state["episode"] % env.unwrapped.n_boxes})
    ep_ret, ep_len, m = 0.0, 0, {}
    bar = tqdm(total=cfg.steps, initial=state["step"], desc=os.path.basename(run_dir), disable=not cfg.progress,
               dynamic_ncols=True)
    t_sps, s_sps, sps = time.time(), state["step"], 0.0
    interrupted = False
    try:
        while state["step"] < cfg.steps:
            if state["step"] < cfg.random_steps:
                a = rng.uniform(-1, 1, backend.ACTION_DIM).astype(np.float32)
            else:
                a = agent.act(obs, deterministic=False)
            next_obs, r, term, trunc, info = env.step(a)
            online.add(obs, a, float(r), next_obs, bool(term), bool(trunc))
            obs = next_obs
            ep_ret += float(r)
            ep_len += 1
            state["step"] += 1
            bar.update(1)
            if sampler.ready(cfg.training_starts):
                state["updates_owed"] += cfg.updates_per_step
                while state["updates_owed"] >= 1.0:
                    m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                    state["updates_owed"] -= 1.0
            if term or trunc:
                state["episode"] += 1
                state["successes"] = (state["successes"] + [bool(info.get("success", False))])[-20:]
                state["returns"] = (state["returns"] + [ep_ret])[-20:]
                now = time.time()
                sps = (state["step"] - s_sps) / max(now - t_sps, 1e-9)
                t_sps, s_sps = now, state["step"]
                logger.log({"step": state["step"], "episode": state["episode"], "kind": "train", "return": ep_ret,
                            "success": int(bool(info.get("success", False))),
                            "success_rate_20": float(np.mean(state["successes"])), "ep_steps": ep_len, "sps": sps,
                            "updates": agent.updates, "wall_s": now - t_start, **m})
                bar.set_postfix(success=f"{np.mean(state['successes']):.2f}", ret=f"{np.mean(state['returns']):.1f}",
                                sps=f"{sps:.1f}", upd=agent.updates)
                ep_ret, ep_len = 0.0, 0
                obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"],
                                   options={"box_index": state["episode"] % env.unwrapped.n_boxes})
            if cfg.eval_every and state["step"] % cfg.eval_every == 0 and state["step"] < cfg.steps:
                periodic_eval(cfg, run_dir, agent, state, logger, t_start, bar)
            if state["step"] % cfg.checkpoint_every == 0:
                state["wall_s"] = time.time() - t_start
                save_checkpoint(run_dir, cfg, agent, online, demo, state)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        env.close()
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted)


def periodic_eval(cfg, run_dir, agent, state, logger, t_start, bar):
    """Evaluation during training (cfg.eval_episodes, seeds 10000+, not the test seeds): logged as an 'eval' row;
    the best one so far (ties: the later) is kept as policy_best.pt."""
    ev = evaluate_agent(cfg, agent, cfg.eval_episodes, False)
    logger.log({"step": state["step"], "kind": "eval", "eval_success_rate": ev["success_rate"],
                "eval_return_mean": ev["return_mean"], "eval_time_mean": ev["time_mean"],
                "updates": agent.updates, "wall_s": time.time() - t_start})
    bar.write(f"step {state['step']}: eval success {ev['success_rate']:.2f} return {ev['return_mean']:.1f}")
    if ev["success_rate"] >= state.get("best_eval", -1.0):
        state["best_eval"] = ev["success_rate"]
        atomic_torch_save(agents.policy_payload(cfg.agent, agent, cfg.symmetry, {"step": state["step"]}),
                                 os.path.join(run_dir, "policy_best.pt"))


def train_bc(cfg, run_dir, agent, online, demo, sampler, state, logger):
    """BC: cfg.steps gradient steps of BCAgent on batches of the demos (no env steps; 'step' counts gradient
    steps), evaluated every cfg.eval_every steps like the RL runs, then the final evaluation."""
    from tqdm import tqdm
    t_start = time.time() - state["wall_s"]
    bar = tqdm(total=cfg.steps, initial=state["step"], desc=os.path.basename(run_dir), disable=not cfg.progress)
    interrupted = False
    try:
        while state["step"] < cfg.steps:
            m = agent.update([sampler.sample()])
            state["step"] += 1
            bar.update(1)
            if state["step"] % 100 == 0:
                bar.set_postfix(loss=f"{m['bc_loss']:.2f}", suction=f"{m['suction_on_mean']:.2f}")
                logger.log({"step": state["step"], "kind": "train", "actor_loss": m["bc_loss"], "updates": agent.updates,
                            "wall_s": time.time() - t_start})
            if cfg.eval_every and state["step"] % cfg.eval_every == 0 and state["step"] < cfg.steps:
                periodic_eval(cfg, run_dir, agent, state, logger, t_start, bar)
            if state["step"] % cfg.checkpoint_every == 0:
                state["wall_s"] = time.time() - t_start
                save_checkpoint(run_dir, cfg, agent, online, demo, state)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted)


def save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted: bool) -> dict:
    """Last checkpoint; on Ctrl-C say how to resume and exit 130, else the final evaluation."""
    state["wall_s"] = time.time() - t_start
    save_checkpoint(run_dir, cfg, agent, online, demo, state)
    if interrupted:
        logger.close()
        print(f"train.py: interrupted at step {state['step']}; saved {run_dir}/checkpoint.pt "
              f"(continue with: python train.py --resume {run_dir})", flush=True)
        raise SystemExit(130)
    return finish(cfg, run_dir, agent, state, logger, t_start)


def finish(cfg, run_dir, agent, state, logger, t_start) -> dict:
    import episodes
    if cfg.final_eval_episodes <= 0:
        logger.close()
        print(f"done: {state['step']} steps, no final evaluation; run: python evaluate.py --policy {run_dir}"
              + (" --backend real --env-kw '...'" if cfg.backend == "real" else ""), flush=True)
        return dict(run_dir=run_dir, step=state["step"], updates=agent.updates, wall_s=time.time() - t_start)
    ev = evaluate_agent(cfg, agent, cfg.final_eval_episodes, cfg.progress)
    logger.log({"step": state["step"], "kind": "final_eval", "eval_success_rate": ev["success_rate"],
                "eval_return_mean": ev["return_mean"], "eval_time_mean": ev["time_mean"], "updates": agent.updates,
                "wall_s": time.time() - t_start})
    logger.close()
    out = {k: v for k, v in ev.items() if k != "rows"}
    out.update(run_dir=run_dir, step=state["step"], updates=agent.updates, wall_s=time.time() - t_start)
    episodes.write_json(os.path.join(run_dir, "eval.json"), dict(out, rows=ev["rows"]))
    print(f"final evaluation ({cfg.final_eval_episodes} episodes, boxes {cfg.eval_boxes}): success "
          f"{100 * ev['success_rate']:.1f} %, return {ev['return_mean']:.1f} +- {ev['return_std']:.1f}, "
          f"time {ev['time_mean']:.2f} +- {ev['time_std']:.2f} s  [{run_dir}]", flush=True)
    return out


def extra_env_kwargs(cfg: TrainConfig) -> dict:
    """--env-kw parsed (env.parse_env_kw), or one clear line."""
    import env as envmod
    try:
        return envmod.parse_env_kw(cfg.env_kw)
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None


def env_kwargs(cfg: TrainConfig, boxes: str, seed: int) -> dict:
    return dict(backend=cfg.backend, obs=obs_keys(cfg), boxes=boxes, seed=seed, **extra_env_kwargs(cfg))


def train_async(cfg: TrainConfig) -> dict:
    """Actor process (env + policy, 1 thread) and learner (this process): transitions flow through a queue, the
    encoder + actor weights go back through shared memory every `weights_every` learner steps. The learner runs as
    fast as it can (one learner step = utd critic updates + 1 actor update), as in the reference's agentlace split."""
    import queue as queue_mod
    import torch.multiprocessing as tmp
    import actors
    from tqdm import tqdm
    run_dir, agent, online, demo, sampler, state = setup(cfg)
    if cfg.agent == "bc":
        raise ValueError("--async needs an RL agent (sac or drq); bc trains offline")
    if not cfg.threads:
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))  # the actor process has its own core
    logger = Logger(run_dir)
    t_start = time.time() - state["wall_s"]
    if warm_start(cfg, agent, demo, logger, state):
        save_checkpoint(run_dir, cfg, agent, online, demo, state)
    ctx = tmp.get_context("spawn")
    q, stop, lock = ctx.Queue(maxsize=256), ctx.Event(), ctx.Lock()
    version = ctx.Value("i", 0)
    shared = actors.shared_policy_weights(agent)
    actor = ctx.Process(target=actors.run_actor, daemon=True,
                        args=(env_kwargs(cfg, cfg.boxes, cfg.seed), cfg.symmetry, dataclasses.asdict(agent.cfg), shared,
                              version, lock, q, stop, cfg.seed, state["episode"], cfg.steps - state["step"],
                              max(0, cfg.random_steps - state["step"])))
    actor.start()
    bar = tqdm(total=cfg.steps, initial=state["step"], desc=os.path.basename(run_dir) + " [async]",
               disable=not cfg.progress, dynamic_ncols=True)
    ep_ret, ep_len, m, actor_sps, learner_steps, overruns = 0.0, 0, {}, float("nan"), 0, 0
    interrupted, actor_done = False, False
    try:
        while state["step"] < cfg.steps and not actor_done:
            got = 0
            while True:  # drain what the actor sent; block briefly only when there is nothing to learn from yet
                try:
                    msg = q.get(timeout=0.5) if (got == 0 and not sampler.ready(cfg.training_starts)) else q.get_nowait()
                except queue_mod.Empty:
                    break
                if msg[0] == "done":
                    actor_done = True
                    break
                if msg[0] == "rate":
                    actor_sps = msg[1]
                    if msg[2] > overruns:  # a paced backend (the robot) missed its 10 Hz beat
                        overruns = msg[2]
                        tqdm.write(f"train.py: the actor missed its 10 Hz step period {overruns} time(s) so far")
                    continue
                r, summ = actors.store_actor_transition(online, msg)
                got += 1
                state["step"] += 1
                ep_ret, ep_len = ep_ret + r, ep_len + 1
                bar.update(1)
                if summ is not None:
                    state["episode"] += 1
                    state["successes"] = (state["successes"] + [summ["success"]])[-20:]
                    state["returns"] = (state["returns"] + [ep_ret])[-20:]
                    logger.log({"step": state["step"], "episode": state["episode"], "kind": "train", "return": ep_ret,
                                "success": int(summ["success"]), "success_rate_20": float(np.mean(state["successes"])),
                                "ep_steps": ep_len, "sps": actor_sps, "updates": agent.updates,
                                "wall_s": time.time() - t_start, **m})
                    bar.set_postfix(success=f"{np.mean(state['successes']):.2f}",
                                    ret=f"{np.mean(state['returns']):.1f}", sps=f"{actor_sps:.1f}", upd=agent.updates)
                    ep_ret, ep_len = 0.0, 0
                if state["step"] % cfg.checkpoint_every == 0:
                    state["wall_s"] = time.time() - t_start
                    save_checkpoint(run_dir, cfg, agent, online, demo, state)
            if sampler.ready(cfg.training_starts):
                m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                learner_steps += 1
                if learner_steps % cfg.weights_every == 0:
                    actors.push_policy_weights(agent, shared, version, lock)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.set()
        bar.close()
        try:  # let the actor exit cleanly: drain so its last put() does not block
            while actor.is_alive():
                try:
                    q.get(timeout=0.2)
                except queue_mod.Empty:
                    pass
                actor.join(timeout=0.1)
        except KeyboardInterrupt:
            actor.terminate()
    online.end_episode()
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted)


def plot_curve(run_dir: str, out: str | None = None, baseline: float | None = None) -> str:
    """Learning curve of a run: training success (last 20 episodes) and evaluation success vs env steps, and the
    training return; warm-start / final evaluations marked. -> PNG path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    path = os.path.join(run_dir, "progress.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir}: no progress.csv")
    rows = list(csv.DictReader(open(path, newline="")))
    num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else float("nan")
    tr = [r for r in rows if r["kind"] == "train"]
    ev = [r for r in rows if r["kind"] in ("eval", "final_eval")]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    a1.plot([num(r, "step") for r in tr], [num(r, "success_rate_20") for r in tr], label="train (last 20 episodes)")
    a1.plot([num(r, "step") for r in ev], [num(r, "eval_success_rate") for r in ev], "o-", label="evaluation (deterministic)")
    fin = [r for r in ev if r["kind"] == "final_eval"]
    if fin:
        a1.plot([num(fin[-1], "step")], [num(fin[-1], "eval_success_rate")], "r*", ms=14, label="final evaluation")
    if baseline is not None:
        a1.axhline(baseline, color="k", ls="--", label=f"behaviour tree ({100 * baseline:.1f} %)")
    a1.set(xlabel="env steps", ylabel="success rate", ylim=(-0.02, 1.02), title=os.path.basename(run_dir.rstrip("/")))
    a1.legend(fontsize=8)
    a2.plot([num(r, "step") for r in tr], [num(r, "return") for r in tr], ".", ms=3, label="train episode return")
    a2.plot([num(r, "step") for r in ev], [num(r, "eval_return_mean") for r in ev], "o-", label="evaluation mean return")
    a2.set(xlabel="env steps", ylabel="return")
    a2.legend(fontsize=8)
    fig.tight_layout()
    out = out or os.path.join(run_dir, "curve.png")
    atomic_write(out, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return out


RESUME_OVERRIDES = ("steps", "threads", "device", "progress")  # --resume RUN_DIR takes these flags; the rest is the run's


def main(argv=None):
    cfg, given = parse_config(argv)
    fast.reuse_freed_memory()  # measured: the conv encoders' updates are ~1.4x faster on CPU (encoders.py)
    try:
        if cfg.plot:
            print(plot_curve(cfg.plot, cfg.plot_out, cfg.baseline))
            return None
        if cfg.resume:  # the run's own config; what does not change the experiment may be given anew
            other = sorted(given - set(RESUME_OVERRIDES) - {"resume"})
            if other:
                flag = {f.name: _flag(f) for f in dataclasses.fields(TrainConfig)}
                raise ValueError(f"--resume continues the run with its own config; only "
                                 f"{', '.join(flag[k] for k in RESUME_OVERRIDES)} may be given with it, not "
                                 f"{', '.join(flag[k] for k in other)}")
            keep = {k: getattr(cfg, k) for k in RESUME_OVERRIDES if k in given}
            resume = cfg.resume
            cfg = load_config(resume)
            cfg.resume = resume
            for k, v in keep.items():
                setattr(cfg, k, v)
        if cfg.async_:
            return train_async(cfg)
        return train(cfg)
    except (ValueError, FileNotFoundError, ConnectionError) as e:  # bad input / unreachable hardware: one line
        raise SystemExit(f"train.py: {e}") from None


if __name__ == "__main__":
    main()
