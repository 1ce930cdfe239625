"""train.py — the training script: SAC / RLPD-style DrQ / BC on state, RGB, depth or voxel observations, and the
named recipes (`--recipe NAME`) it runs.

    python train.py                                  # the `cpu` recipe: frozen sim-pretrained depth CNN, 3000 steps
    python train.py --recipe paper --obs depth --encoder depth   # the paper's protocol (UTD 8, batch 128, 20k steps)
    python train.py --resume RUN_DIR [--steps N]     # continue a stopped run
    python train.py --plot RUN_DIR                   # its learning curve (logger.plot_curves)

A run's config = TrainConfig's defaults (the paper's protocol, agents.LearnerConfig's reference values), then the
recipe's overrides (RECIPES), then the flags given. Run dir (runs/<name>/): config.json, checkpoint.pt (networks,
optimizers, temperature, step, RNG states; atomic), online.npz + demo.npz (replay buffers), policy.pt (encoder +
actor: what agents.load_policy needs), progress.csv + TensorBoard events (logger.py), eval.json.
Owns the loop and the recipes only: the algorithms live in agents.py, buffers in replay.py, the env in env.py,
rollouts and metrics in episodes.py.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import queue as queue_mod
import random
import shutil
import sys
import time
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np
import torch
import torch.multiprocessing as tmp

import actors
import agents
import backend
import behavior_tree
import cli
import env as envmod
import episodes
import fast
import replay
from cli import doc
from files import atomic_torch_save, atomic_write_json
from logger import Logger, RunProgress, plot_curves

OBS_ENCODER = {"state": "none", "rgb": "resnet18", "depth": "depth", "voxel": "voxnet"}  # --encoder auto


# --------------------------------------------------------------------------------------------- recipes
@dataclass(frozen=True)
class Recipe:
    """A named set of TrainConfig values: what it is, the docs section it comes from, the values it sets, and the
    values it sets for one agent only (`--agent` given with the recipe)."""
    description: str
    source: str
    overrides: dict
    by_agent: dict = field(default_factory=dict)


# The CPU protocol (the previous default): batch 32, UTD 2, half a learner step per env step, BC warm start and
# TD3+BC term (not in the paper), 1000 env steps. The other CPU recipes start from it.
CPU_PROTOCOL = dict(utd=2, batch_size=32, updates_per_step=0.5, training_starts=300, bc_warmstart=500,
                    bc_feature_dropout=0.5, bc_weight=4.0, bc_min_std=0.1, steps=1000, eval_every=250,
                    checkpoint_every=250)
# SAC on state (env steps cost ~2 ms, the learner sets the pace): batch 128, UTD 4, one learner step per env step
SAC_STATE = dict(CPU_PROTOCOL, agent="sac", obs="state", steps=5000, batch_size=128, utd=4, updates_per_step=1.0,
                 eval_every=500)
# Frozen pretrained encoder, no augmentation: the replay buffers cache the frozen part's output, so a learner step
# costs about what SAC on state costs, and SAC_STATE's learner fits
FROZEN = dict(SAC_STATE, agent="drq", freeze_encoder=True, augment=False, steps=10_000)
# BC on the scripted demos (steps = gradient steps): std floor 0.1, state = gripper, force, pos (with the full state
# the net keys on the demos' action history, its own past outputs); the reference's recipe is bc-paper
BC = dict(CPU_PROTOCOL, agent="bc", obs="state", steps=2000, batch_size=2048, state_mask="gripper_force_pos",
          bc_min_std=0.1, eval_every=500, eval_episodes=10, checkpoint_every=500)
PAPER_BC = dict(steps=5000, batch_size=2048, state_mask="all", bc_min_std=1e-5,
                eval_every=1000, eval_episodes=10, checkpoint_every=1000)

RECIPES = {
    "cpu": Recipe("frozen sim-pretrained depth CNN (RLPD, trunk cache), 3000 env steps: the default",
                  "docs/RESULTS.md, Depth against voxels, both frozen",
                  dict(FROZEN, obs="depth", encoder="depth-pretrained", steps=3000, eval_every=500)),
    "drq-voxel": Recipe("DrQ on voxels from scratch, the CPU protocol (batch 32, UTD 2), 1000 env steps",
                        "docs/RESULTS.md, The drq-voxel recipe and the shipped DrQ-voxel policy", CPU_PROTOCOL),
    "paper": Recipe("the paper's protocol: UTD 8, batch 128 (SAC: 2048), 20k env steps, no warm start",
                    "README, The paper's policies as commands", {},
                    by_agent={"sac": dict(batch_size=2048), "bc": PAPER_BC}),
    "sac-state": Recipe("SAC on the 27-D state, batch 128, UTD 4, 5000 env steps",
                        "docs/RESULTS.md, Baselines (2) BC and (3) SAC", SAC_STATE),
    "frozen-voxel": Recipe("frozen pretrained VoxNet (RLPD, trunk cache), 10k env steps",
                           "docs/RESULTS.md, RL that improves on the demos",
                           dict(FROZEN, obs="voxel", encoder="voxnet-pretrained")),
    "frozen-depth": Recipe("frozen sim-pretrained depth CNN (RLPD, trunk cache), 10k env steps",
                           "docs/RESULTS.md, Depth against voxels, both frozen",
                           dict(FROZEN, obs="depth", encoder="depth-pretrained")),
    "bc": Recipe("BC on the demos: 2000 gradient steps, batch 2048, gripper/force/pos state, std floor 0.1",
                 "docs/RESULTS.md, Baselines (2) BC and (3) SAC", BC),
    "bc-paper": Recipe("the reference's BC: full state, std floor 1e-5, 5000 gradient steps, batch 2048",
                       "docs/RESULTS.md, Baselines (2) BC and (3) SAC", dict(PAPER_BC, agent="bc", obs="state")),
}


def implied_recipe(given: dict) -> str:
    """The recipe when --recipe is not given (the rules of the presets before the recipes table, so that those
    commands give the same run): --agent bc -> bc; --agent sac --obs state -> sac-state; --freeze-encoder with
    --obs voxel (or no --obs) / depth -> frozen-voxel / frozen-depth; any other --agent, --obs or --encoder ->
    drq-voxel (the CPU protocol for any observation); none of these -> cpu. A recipe implied by these flags sets
    the protocol only: --agent and --obs stay as given or TrainConfig's defaults (--agent bc alone: BC on voxels,
    as before; --recipe bc: on the state)."""
    agent, obs = given.get("agent"), given.get("obs")
    if agent == "bc":
        return "bc"
    if agent == "sac" and obs == "state":
        return "sac-state"
    if given.get("freeze_encoder") and obs in (None, "voxel", "depth"):
        return "frozen-depth" if obs == "depth" else "frozen-voxel"
    if {"agent", "obs", "encoder"} & set(given):
        return "drq-voxel"
    return "cpu"


def recipe_values(name: str, agent: str | None = None) -> dict:
    """The TrainConfig values recipe `name` sets (with its by_agent values for `agent`)."""
    r = RECIPES[name]
    return {**r.overrides, **r.by_agent.get(agent or r.overrides.get("agent", "drq"), {})}


def recipes_help() -> str:
    return "recipes (--recipe NAME; flags given explicitly win):\n" + "\n".join(
        f"  {n:13s}{r.description}\n  {'':13s}({r.source})" for n, r in RECIPES.items())


# --------------------------------------------------------------------------------------------- the config
GROUPS = ("env", "agent", "encoder", "protocol", "logging")


@dataclass
class TrainConfig(agents.LearnerConfig):
    """Every knob of a training run. The learner's fields come from agents.LearnerConfig; the defaults are the
    paper's protocol, which a recipe (RECIPES, `--recipe`, default `cpu`) adjusts."""
    agent: Literal["sac", "drq", "bc"] = doc("drq", "algorithm: sac (state), drq (RLPD + DrQ augmentation, any obs), "
                                                    "bc (behaviour cloning on the demos)", "agent")
    obs: Literal["state", "rgb", "depth", "voxel"] = doc("voxel", "observation besides the 27-D state", "env")
    encoder: Literal["auto", "none", "resnet18", "resnet10", "depth", "depth-pretrained", "voxnet", "voxnet-pretrained",
                     "pointnet"] = doc("auto", "encoder (auto: state->none, rgb->resnet18, depth->depth, "
                                               "voxel->voxnet)", "encoder")
    allow_random_weights: bool = doc(False, "go on with random encoder weights when no pretrained file is found",
                                     "encoder")
    symmetry: bool = doc(False, "4-fold z-rotation symmetry wrapper (paper Sec. IV-E, the 'sym.' policies)", "env")
    recipe: str | None = doc(None, "named recipe whose values replace the defaults (explicit flags still win); "
                                   "default: implied by --agent/--obs/--encoder/--freeze-encoder (implied_recipe), "
                                   "else cpu", "protocol", choices=tuple(RECIPES))
    demos: str | None = doc(None, "demo .npz (contract format); default demos/<obs>_<n_demos>.npz, recorded with the "
                                  "scripted expert if missing", "protocol")
    n_demos: int = doc(20, "successful scripted-expert demos to record when the demo file is missing", "protocol")
    boxes: str = doc("seen", "box set for training (seen | unseen | JSON path)", "env")
    eval_boxes: str = doc("seen", "box set for the periodic and final evaluation", "env")
    backend: Literal["pybullet", "real"] = doc("pybullet", "pybullet (the sim) | real (UR5e + EPick + 2 D405s: needs "
                                                           "--env-kw and --demos; no in-run evaluation, use "
                                                           "evaluate.py --backend real)", "env")
    env_kw: str = doc("", "JSON object of extra BoxPickEnv / backend kwargs, e.g. "
                          "'{\"robot_ip\": \"192.168.1.10\", \"camera_serials\": [\"...\", \"...\"]}'", "env")
    steps: int = doc(20_000, "env steps (agent bc: gradient steps)", "protocol")
    seed: int = doc(1, "seed of networks, env starts and sampling", "protocol")
    demo_sampling: Literal["symmetric", "shared"] = doc(
        "symmetric", "symmetric: 50/50 demo/online batches (paper, RLPD); shared: demos in the online FIFO "
                     "(public code)", "protocol")
    buffer_capacity: int = doc(100_000, "online replay capacity in observations (shared mode: the reference used "
                                        "10000)", "protocol")
    training_starts: int = doc(500, "learning starts when the buffers hold this many transitions (demos count)",
                               "protocol")
    random_steps: int = doc(0, "uniform random actions for the first N env steps", "protocol")
    updates_per_step: float = doc(1.0, "learner steps per env step (each = utd critic updates + 1 actor update)",
                                  "protocol")
    bc_warmstart: int = doc(0, "actor maximum-likelihood steps on the demos before RL (0 = off; not in the paper)",
                            "protocol")
    critic_warmup: int = doc(0, "critic-only learner steps on the demos before RL (0 = off; not in the paper)",
                             "protocol")
    eval_every: int = doc(2000, "evaluate every N env steps (0 = only at the end)", "protocol")
    eval_episodes: int = doc(10, "episodes per periodic evaluation", "protocol")
    final_eval_episodes: int = doc(30, "episodes of the final evaluation (the paper: 30)", "protocol")
    checkpoint_every: int = doc(1000, "checkpoint every N env steps", "logging")
    run_name: str | None = doc(None, "run dir name under runs_dir (default: <agent>-<obs>-<encoder>[-sym]-s<seed>)",
                               "logging")
    runs_dir: str = doc("runs", "where run dirs go", "logging")
    resume: str | None = doc(None, "continue the run in this dir (its config; --steps may raise the budget; "
                                   "--threads, --device and --progress may change too)", "logging")
    device: str = doc("auto", "auto (CUDA if available) | cpu | cuda", "logging")
    threads: int = doc(0, "torch CPU threads (0 = half the cores, at least 1, leaving the other half to the env "
                          "and other processes)", "logging")
    progress: bool = doc(True, "tqdm progress bar", "logging")
    async_: bool = doc(False, "actor and learner in two processes (torch.multiprocessing)", "logging", flag="--async")
    weights_every: int = doc(10, "async: learner steps between weight pushes to the actor", "logging")
    plot: str | None = doc(None, "only plot this run dir's progress.csv (learning curve PNG) and exit", "logging")
    plot_out: str | None = doc(None, "PNG path for --plot (default RUN_DIR/curve.png)", "logging")
    baseline: float | None = doc(None, "--plot: draw this success rate (e.g. the behaviour tree's) as a line",
                                 "logging")


def build_parser() -> cli.OneLineParser:
    """train.py's flags, one per TrainConfig field; the defaults --help shows are what `python train.py` runs."""
    description = (__doc__.split("\n\n")[0] + "\n\nEach flag's (default: ...) is what `python train.py` runs "
                   "(the cpu recipe);\nanother recipe (--recipe, listed at the end) replaces some of them.")
    return cli.build_parser(TrainConfig, "train.py", description, recipes_help(), GROUPS,
                            usage="train.py [--recipe NAME] [FLAGS]", shown=recipe_values("cpu"))


def config_for(recipe: str, **values) -> TrainConfig:
    """TrainConfig of recipe `recipe` (with its by_agent values for values["agent"]) with `values` on top."""
    return TrainConfig(**{**recipe_values(recipe, values.get("agent")), **values}, recipe=recipe)


def parse_config(argv=None) -> tuple[TrainConfig, set]:
    """argv -> (config, the names of the fields given as flags)."""
    if argv is None:
        argv = sys.argv[1:]
    if "--preset" in argv:
        cli.die("train.py", "--preset is now --recipe (--recipe paper; python train.py --help lists the recipes)")
    given = cli.given(build_parser(), argv)
    if given.get("recipe"):
        cfg = config_for(**given)
    else:
        name = implied_recipe(given)
        values = recipe_values(name, given.get("agent"))
        if name != "cpu":  # implied by the flags: the protocol only, --agent / --obs stay as before the recipes
            values = {k: v for k, v in values.items() if k not in ("agent", "obs")}
        cfg = TrainConfig(**{**values, **given}, recipe=name)
    extra_env_kwargs(cfg)  # a bad --env-kw is one line now, not after minutes of setup
    if cfg.backend == "real":
        if not cfg.demos and not cfg.resume:
            raise SystemExit("train.py: --backend real needs --demos (record them with teleop.py --device spacemouse "
                             "--backend real); the scripted expert is sim-only")
        cfg.eval_every, cfg.final_eval_episodes = 0, 0  # one robot: evaluate afterwards with evaluate.py --backend real
    return cfg, set(given)


# --------------------------------------------------------------------------------------------- setup helpers
def obs_keys(cfg: TrainConfig) -> tuple:
    return ("state",) if cfg.obs == "state" else ("state", cfg.obs)


def encoder_kind(cfg: TrainConfig) -> str:
    return OBS_ENCODER[cfg.obs] if cfg.encoder == "auto" else cfg.encoder


def agent_config(cfg: TrainConfig) -> agents.AgentConfig:
    """The agent's config: the learner's fields as given, but BC without LayerNorm, dropout or tanh squashing (the
    reference's bc_noimg) and augmentation only for drq."""
    enc = encoder_kind(cfg)
    if cfg.obs == "state" and enc != "none":
        raise ValueError(f"--obs state takes no encoder (got --encoder {enc})")
    if cfg.obs != "state" and enc == "none":
        raise ValueError(f"--obs {cfg.obs} needs an encoder")
    learner = {f.name: getattr(cfg, f.name) for f in fields(agents.LearnerConfig)}
    learner.update(hidden=tuple(cfg.hidden), augment=cfg.augment and cfg.agent == "drq")
    if cfg.agent == "bc":
        learner.update(layer_norm=False, dropout=0.0)
    return agents.AgentConfig(**learner, obs_keys=obs_keys(cfg), encoder=enc, allow_random=cfg.allow_random_weights,
                              squash=cfg.agent != "bc")


def make_env(cfg: TrainConfig, boxes: str, seed: int, symmetry: bool | None = None):
    """env.make_env for this run, in the symmetry wrapper with --symmetry (symmetry=False: never)."""
    e = envmod.make_env(cfg.backend, obs_keys(cfg), boxes, seed, cfg.env_kw)
    return agents.SymmetryWrapper(e, seed=seed) if (cfg.symmetry if symmetry is None else symmetry) else e


def default_run_name(cfg: TrainConfig) -> str:
    return (f"{cfg.agent}-{cfg.obs}-{encoder_kind(cfg)}{'-frozen' if cfg.freeze_encoder else ''}"
            f"{f'-shift{cfg.trunk_shift}' if cfg.trunk_shift else ''}{'-sym' if cfg.symmetry else ''}-s{cfg.seed}")


def default_demo_path(cfg: TrainConfig) -> str:
    """demos/<obs>_<n>.npz; a run with --env-kw (say a noisier camera) gets its own file, named by a hash of the
    parsed kwargs, so that demos recorded in one sim setting are never reused in another."""
    name = f"{cfg.obs}_{cfg.n_demos}"
    kw = extra_env_kwargs(cfg)
    if kw:
        name += "_" + hashlib.sha1(json.dumps(kw, sort_keys=True).encode()).hexdigest()[:8]
    return os.path.join("demos", name + ".npz")


def record_demos(cfg: TrainConfig, path: str, progress: RunProgress | None = None) -> str:
    """n_demos successful scripted-expert episodes (privileged, sim only) with state + this run's obs key."""
    raw = make_env(cfg, cfg.boxes, cfg.seed + 12345, symmetry=False)
    expert = behavior_tree.ScriptedExpert(raw, seed=cfg.seed)
    n_boxes = raw.unwrapped.n_boxes
    eps, tries = [], 0
    if progress is not None:
        progress.phase(f"recording demos -> {path}")
    while len(eps) < cfg.n_demos:
        if tries > 5 * cfg.n_demos:
            raise RuntimeError(f"scripted expert succeeded only {len(eps)}/{tries} times; demos not recorded")
        ep = episodes.rollout(expert, raw, seed=50_000 + tries, options={"box_index": tries % n_boxes}, keep_obs=True)
        tries += 1
        if ep["success"]:
            eps.append(ep)
            if progress is not None:
                progress.add("demo")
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


def extra_env_kwargs(cfg: TrainConfig) -> dict:
    """--env-kw parsed (env.parse_env_kw), or one clear line."""
    try:
        return envmod.parse_env_kw(cfg.env_kw)
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None


# --------------------------------------------------------------------------------------------- one progress bar
# The bar's unit is an estimated millisecond of one core, so that one bar's ETA covers the whole run. The costs
# are rough (bench.py rows and a `cpu` run, 1 thread on the 2-core machine); only their ratios matter, tqdm's
# measured rate sets the pace.
ENV_STEP_MS = {"state": 3.0, "rgb": 12.0, "depth": 15.0, "voxel": 10.0}  # env step + B=1 policy inference
CRITIC_UPDATE_MS = {"state": 50.0, "frozen": 100.0, "cached": 170.0, "conv": 2500.0}  # at batch 128, in a run
WARM_STEP_SHARE = {"state": 0.15, "frozen": 0.15, "cached": 0.15, "conv": 0.5}  # warm-start step / critic update
EXPERT_EPISODE_STEPS = 40  # a scripted-expert demo's length, about


def work_costs(cfg: TrainConfig) -> dict:
    """Estimated ms of one core per unit of work: a demo episode, a warm-start step, a training step (env step +
    its learner steps; agent bc: a gradient step) and an evaluation env step."""
    acfg = agent_config(cfg)
    if acfg.encoder == "none":
        kind = "state"
    elif acfg.augment or acfg.encoder not in ("depth-pretrained", "voxnet-pretrained", "resnet18", "resnet10"):
        kind = "conv"
    else:
        kind = "frozen" if acfg.freeze_encoder or acfg.encoder.startswith("resnet") else "cached"
    update = CRITIC_UPDATE_MS[kind] * cfg.batch_size / 128
    env_step = ENV_STEP_MS[cfg.obs]
    step = update if cfg.agent == "bc" else env_step + cfg.updates_per_step * cfg.utd * update
    return dict(demo=EXPERT_EPISODE_STEPS * env_step, warm=WARM_STEP_SHARE[kind] * update, step=step,
                eval_step=env_step)


def planned_work(cfg: TrainConfig, state: dict | None = None) -> dict:
    """{unit: count} of the whole run (state: what a resumed run has done already, counted the same way)."""
    n_evals = (cfg.steps - 1) // cfg.eval_every if cfg.eval_every else 0
    warm = 0 if cfg.agent == "bc" else cfg.bc_warmstart + cfg.critic_warmup
    plan = dict(demo=cfg.n_demos if not cfg.demos else 0, warm=warm, step=cfg.steps,
                eval_step=backend.MAX_STEPS * (cfg.eval_episodes * (n_evals + bool(warm and cfg.eval_every))
                                               + cfg.final_eval_episodes))
    if state is None:
        return plan
    done_evals = min(state["step"], cfg.steps - 1) // cfg.eval_every if cfg.eval_every else 0
    return dict(demo=plan["demo"], warm=warm if state["warm"] else 0, step=state["step"],
                eval_step=backend.MAX_STEPS * cfg.eval_episodes * (done_evals + bool(state["warm"] and cfg.eval_every)))


def run_progress(cfg: TrainConfig, run_dir: str, state: dict | None = None) -> RunProgress:
    """The run's one progress bar (logger.RunProgress) over planned_work, weighted by work_costs; `state`: what a
    resumed run has done already."""
    costs = work_costs(cfg)
    total = sum(costs[k] * n for k, n in planned_work(cfg).items())
    done = sum(costs[k] * n for k, n in planned_work(cfg, state).items()) if state else 0.0
    return RunProgress(costs, total, done, os.path.basename(run_dir), cfg.progress, backend.MAX_STEPS)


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
    """A run dir's config.json as a TrainConfig (keys of older versions, such as "preset", are dropped)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir}: not a run dir (no config.json)")
    d = json.load(open(path))
    names = {f.name for f in fields(TrainConfig)}
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
    return TrainConfig(**d)


# --------------------------------------------------------------------------------------------- training
def setup(cfg: TrainConfig):
    """-> run_dir, agent, online buffer, demo buffer (or None), sampler, resume state dict, progress bar."""
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 2) // 2))
    device = None if cfg.device == "auto" else cfg.device
    run_dir = cfg.resume or os.path.join(cfg.runs_dir, cfg.run_name or default_run_name(cfg))
    print(f"train.py: {'resuming' if cfg.resume else 'recipe ' + str(cfg.recipe) + ','} run dir {run_dir}", flush=True)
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
        progress = run_progress(cfg, run_dir, state)
        online = replay.ReplayBuffer.load(os.path.join(run_dir, "online.npz"))
        online.end_episode()  # the env restarts with a fresh episode
        demo_path = os.path.join(run_dir, "demo.npz")
        demo = replay.ReplayBuffer.load(demo_path) if os.path.exists(demo_path) else None
    else:
        atomic_write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(cfg))
        progress = run_progress(cfg, run_dir)
        path = cfg.demos or default_demo_path(cfg)
        if not os.path.exists(path):
            if cfg.demos:
                raise FileNotFoundError(f"{path}: demo file not found")
            progress.write(f"train.py: {path} not found, recording {cfg.n_demos} demos with the scripted expert")
            record_demos(cfg, path, progress)
        else:
            progress.add("demo", cfg.n_demos)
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
        progress.write(f"train.py: {acfg.encoder} starts with frozen layers and its input is not augmented: each "
                       f"stored observation's output of them is computed once and cached"
                       + (f" (--trunk-shift {acfg.trunk_shift} shifts the cached features)" if acfg.trunk_shift
                          else ""))
    return run_dir, agent, online, demo, sampler, state, progress


def warm_start(cfg, agent, demo, logger, state, progress: RunProgress) -> bool:
    """Optional, not in the paper: actor (+ encoder) max-likelihood on the demos, then critic-only steps on the
    demos (so the first actor updates see a critic that has seen the demos' returns). -> True if it ran."""
    if state["warm"] or cfg.agent == "bc" or demo is None or not (cfg.bc_warmstart or cfg.critic_warmup):
        return False
    dsam = replay.Sampler(demo, None, cfg.batch_size, "shared", agent.device)
    progress.phase("warm start (BC, then critic)")
    loss = float("nan")
    for i in range(cfg.bc_warmstart):
        loss = agent.bc_pretrain_step(dsam.sample())
        progress.add("warm")
        if i % 50 == 0:
            progress.bar.set_postfix(bc_nll=f"{loss:.2f}")
    m = {}
    for i in range(cfg.critic_warmup):
        _, m = agent._critic_step(dsam.sample())
        progress.add("warm")
    logger.log({"step": 0, "kind": "warmstart", "actor_loss": loss, "updates": agent.updates,
                **{k: float(v) for k, v in m.items()}})
    state["warm"] = True
    return True


def evaluate_agent(cfg, agent, n: int, progress: RunProgress | None = None) -> dict:
    """cfg.eval_episodes-style evaluation on the eval boxes (seeds 10000+, not the test seeds)."""
    ev = make_env(cfg, cfg.eval_boxes, cfg.seed + 999)
    ticker = progress.evaluation(n) if progress is not None else None
    try:
        return episodes.evaluate(AgentPolicy(agent), ev, episodes=n, seed=10_000, progress=False, record=ticker)
    finally:
        ev.close()
        if ticker is not None:
            ticker.done()


def log_eval(logger, kind: str, step: int, ev: dict, agent, t_start: float):
    logger.log({"step": step, "kind": kind, "eval_success_rate": ev["success_rate"],
                "eval_return_mean": ev["return_mean"], "eval_time_mean": ev["time_mean"], "updates": agent.updates,
                "wall_s": time.time() - t_start})


def log_episode(cfg, logger, progress, state, agent, ep_ret: float, ep_len: int, success: bool, sps: float,
                t_start: float, metrics: dict):
    """End of a training episode: the last-20 success and return windows, a 'train' row, the bar's postfix."""
    state["episode"] += 1
    state["successes"] = (state["successes"] + [success])[-20:]
    state["returns"] = (state["returns"] + [ep_ret])[-20:]
    logger.log({"step": state["step"], "episode": state["episode"], "kind": "train", "return": ep_ret,
                "success": int(success), "success_rate_20": float(np.mean(state["successes"])), "ep_steps": ep_len,
                "sps": sps, "updates": agent.updates, "wall_s": time.time() - t_start, **metrics})
    progress.bar.set_postfix(success=f"{np.mean(state['successes']):.2f}", ret=f"{np.mean(state['returns']):.1f}",
                             sps=f"{sps:.1f}", upd=agent.updates)


def train(cfg: TrainConfig) -> dict:
    run_dir, agent, online, demo, sampler, state, progress = setup(cfg)
    logger = Logger(run_dir)
    t_start = time.time() - state["wall_s"]
    if cfg.agent == "bc":
        return train_bc(cfg, run_dir, agent, online, demo, sampler, state, logger, progress)
    env = make_env(cfg, cfg.boxes, cfg.seed)  # before the warm start: unreachable hardware fails in seconds
    if warm_start(cfg, agent, demo, logger, state, progress):
        save_checkpoint(run_dir, cfg, agent, online, demo, state)
        shutil.copyfile(os.path.join(run_dir, "policy.pt"), os.path.join(run_dir, "policy_warmstart.pt"))
        if cfg.eval_every:
            progress.phase("evaluation after the warm start")
            ev = evaluate_agent(cfg, agent, cfg.eval_episodes, progress)
            log_eval(logger, "eval", 0, ev, agent, t_start)
            progress.write(f"after warm start: eval success {ev['success_rate']:.2f} return {ev['return_mean']:.1f}")
    rng = np.random.default_rng(cfg.seed + state["step"])
    obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"],
                       options={"box_index": state["episode"] % env.unwrapped.n_boxes})
    ep_ret, ep_len, m = 0.0, 0, {}
    progress.phase("training")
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
            if sampler.ready(cfg.training_starts):
                state["updates_owed"] += cfg.updates_per_step
                while state["updates_owed"] >= 1.0:
                    m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                    state["updates_owed"] -= 1.0
            progress.add("step")
            if term or trunc:
                now = time.time()
                sps = (state["step"] - s_sps) / max(now - t_sps, 1e-9)
                t_sps, s_sps = now, state["step"]
                log_episode(cfg, logger, progress, state, agent, ep_ret, ep_len, bool(info.get("success", False)),
                            sps, t_start, m)
                ep_ret, ep_len = 0.0, 0
                obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"],
                                   options={"box_index": state["episode"] % env.unwrapped.n_boxes})
            after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        env.close()
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


def after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress):
    """Every step of train / train_bc: the periodic evaluation and checkpoint when they are due."""
    if cfg.eval_every and state["step"] % cfg.eval_every == 0 and state["step"] < cfg.steps:
        periodic_eval(cfg, run_dir, agent, state, logger, t_start, progress)
    if state["step"] % cfg.checkpoint_every == 0:
        state["wall_s"] = time.time() - t_start
        save_checkpoint(run_dir, cfg, agent, online, demo, state)


def periodic_eval(cfg, run_dir, agent, state, logger, t_start, progress):
    """Evaluation during training (cfg.eval_episodes, seeds 10000+, not the test seeds): logged as an 'eval' row;
    the best one so far (ties: the later) is kept as policy_best.pt."""
    progress.phase(f"evaluation at step {state['step']}")
    ev = evaluate_agent(cfg, agent, cfg.eval_episodes, progress)
    progress.phase("training")
    log_eval(logger, "eval", state["step"], ev, agent, t_start)
    progress.write(f"step {state['step']}: eval success {ev['success_rate']:.2f} return {ev['return_mean']:.1f}")
    if ev["success_rate"] >= state.get("best_eval", -1.0):
        state["best_eval"] = ev["success_rate"]
        atomic_torch_save(agents.policy_payload(cfg.agent, agent, cfg.symmetry, {"step": state["step"]}),
                          os.path.join(run_dir, "policy_best.pt"))


def train_bc(cfg, run_dir, agent, online, demo, sampler, state, logger, progress):
    """BC: cfg.steps gradient steps of BCAgent on batches of the demos (no env steps; 'step' counts gradient
    steps), evaluated every cfg.eval_every steps like the RL runs, then the final evaluation."""
    t_start = time.time() - state["wall_s"]
    progress.phase("training")
    interrupted = False
    try:
        while state["step"] < cfg.steps:
            m = agent.update([sampler.sample()])
            state["step"] += 1
            progress.add("step")
            if state["step"] % 100 == 0:
                progress.bar.set_postfix(loss=f"{m['bc_loss']:.2f}", suction=f"{m['suction_on_mean']:.2f}")
                logger.log({"step": state["step"], "kind": "train", "actor_loss": m["bc_loss"],
                            "updates": agent.updates, "wall_s": time.time() - t_start})
            after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress)
    except KeyboardInterrupt:
        interrupted = True
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


def save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted: bool,
                    progress: RunProgress) -> dict:
    """Last checkpoint; on Ctrl-C say how to resume and exit 130, else the final evaluation."""
    state["wall_s"] = time.time() - t_start
    save_checkpoint(run_dir, cfg, agent, online, demo, state)
    if interrupted:
        progress.close()
        logger.close()
        print(f"train.py: interrupted at step {state['step']}; saved {run_dir}/checkpoint.pt "
              f"(continue with: python train.py --resume {run_dir})", flush=True)
        raise SystemExit(130)
    return finish(cfg, run_dir, agent, state, logger, t_start, progress)


def evaluate_command(cfg: TrainConfig, run_dir: str) -> str:
    """The command that evaluates a run with the paper's protocol."""
    if cfg.backend == "real":
        return f"python evaluate.py --policy {run_dir} --backend real --env-kw '...'"
    return f"python evaluate.py --policy {run_dir} --boxes unseen"


def finish(cfg, run_dir, agent, state, logger, t_start, progress: RunProgress) -> dict:
    if cfg.final_eval_episodes <= 0:
        progress.close()
        logger.close()
        print(f"done: {state['step']} steps, no final evaluation; evaluate it with: {evaluate_command(cfg, run_dir)}",
              flush=True)
        return dict(run_dir=run_dir, step=state["step"], updates=agent.updates, wall_s=time.time() - t_start)
    progress.phase("final evaluation")
    ev = evaluate_agent(cfg, agent, cfg.final_eval_episodes, progress)
    progress.close()
    log_eval(logger, "final_eval", state["step"], ev, agent, t_start)
    logger.close()
    out = {k: v for k, v in ev.items() if k != "rows"}
    out.update(run_dir=run_dir, step=state["step"], updates=agent.updates, wall_s=time.time() - t_start)
    episodes.write_json(os.path.join(run_dir, "eval.json"), dict(out, rows=ev["rows"]))
    print(f"final evaluation ({cfg.final_eval_episodes} episodes, boxes {cfg.eval_boxes}): success "
          f"{100 * ev['success_rate']:.1f} %, return {ev['return_mean']:.1f} +- {ev['return_std']:.1f}, "
          f"time {ev['time_mean']:.2f} +- {ev['time_std']:.2f} s  [{run_dir}]\n"
          f"evaluate it on the test seeds with: {evaluate_command(cfg, run_dir)}", flush=True)
    return out


def train_async(cfg: TrainConfig) -> dict:
    """Actor process (env + policy, 1 thread) and learner (this process): transitions flow through a queue, the
    encoder + actor weights go back through shared memory every `weights_every` learner steps. The learner runs as
    fast as it can (one learner step = utd critic updates + 1 actor update), as in the reference's agentlace split."""
    run_dir, agent, online, demo, sampler, state, progress = setup(cfg)
    if cfg.agent == "bc":
        raise ValueError("--async needs an RL agent (sac or drq); bc trains offline")
    if not cfg.threads:
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))  # the actor process has its own core
    logger = Logger(run_dir)
    t_start = time.time() - state["wall_s"]
    if warm_start(cfg, agent, demo, logger, state, progress):
        save_checkpoint(run_dir, cfg, agent, online, demo, state)
    ctx = tmp.get_context("spawn")
    q, stop, lock = ctx.Queue(maxsize=256), ctx.Event(), ctx.Lock()
    version = ctx.Value("i", 0)
    shared = actors.shared_policy_weights(agent)
    env_kw = dict(backend=cfg.backend, obs=obs_keys(cfg), boxes=cfg.boxes, seed=cfg.seed, **extra_env_kwargs(cfg))
    actor = ctx.Process(target=actors.run_actor, daemon=True,
                        args=(env_kw, cfg.symmetry, dataclasses.asdict(agent.cfg), shared,
                              version, lock, q, stop, cfg.seed, state["episode"], cfg.steps - state["step"],
                              max(0, cfg.random_steps - state["step"])))
    actor.start()
    progress.phase("training [async]")
    ep_ret, ep_len, m, actor_sps, learner_steps, overruns = 0.0, 0, {}, float("nan"), 0, 0
    interrupted, actor_done = False, False
    try:
        while state["step"] < cfg.steps and not actor_done:
            for msg in actors.actor_messages(q, 0.0 if sampler.ready(cfg.training_starts) else 0.5):
                if msg[0] == "done":
                    actor_done = True
                    break
                if msg[0] == "rate":
                    actor_sps = msg[1]
                    if msg[2] > overruns:  # a paced backend (the robot) missed its 10 Hz beat
                        overruns = msg[2]
                        progress.write(f"train.py: the actor missed its 10 Hz step period {overruns} time(s) so far")
                    continue
                r, summ = actors.store_actor_transition(online, msg)
                state["step"] += 1
                ep_ret, ep_len = ep_ret + r, ep_len + 1
                progress.add("step")
                if summ is not None:
                    log_episode(cfg, logger, progress, state, agent, ep_ret, ep_len, summ["success"], actor_sps,
                                t_start, m)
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
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


RESUME_OVERRIDES = ("steps", "threads", "device", "progress")  # --resume RUN_DIR takes these; the rest is the run's


def main(argv=None):
    cfg, given = parse_config(argv)
    fast.reuse_freed_memory()  # measured: the conv encoders' updates are ~1.4x faster on CPU (encoders.py)
    try:
        if cfg.plot:
            print(plot_curves(cfg.plot, cfg.plot_out or os.path.join(cfg.plot, "curve.png"), cfg.baseline))
            return None
        if cfg.resume:  # the run's own config; what does not change the experiment may be given anew
            other = sorted(given - set(RESUME_OVERRIDES) - {"resume"})
            if other:
                flag = {f.name: cli.flag(f) for f in fields(TrainConfig)}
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
