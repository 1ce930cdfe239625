"""train.py — the training script: SAC / RLPD-style DrQ / BC on state, RGB, depth or voxel observations, and the
named recipes (`--recipe NAME`) it runs.

    python train.py                                  # the `cpu` recipe: frozen sim-pretrained depth CNN, 3000 steps
    python train.py --recipe paper --obs depth --encoder depth   # the paper's protocol (UTD 8, batch 128, 20k steps)
    python train.py --resume RUN_DIR [--steps N]     # continue a stopped run
    python train.py --plot RUN_DIR                   # its learning curve (logger.plot_curves)

A run's config = TrainConfig's defaults (the paper's protocol, agents.LearnerConfig's reference values), then the
recipe's overrides (RECIPES), then the flags given. Run dir (runs/<name>/): config.json, checkpoint.pt (networks,
optimizers, temperature, step, RNG states), online.npz + demo.npz (replay buffers) and policy.pt (encoder + actor:
what agents.load_policy needs), written as one unit (save_checkpoint), progress.csv + TensorBoard events
(logger.py), eval.json. A new run never writes into an existing run dir, and checks every input before it creates
its own (setup); Ctrl-C, SIGTERM and SIGHUP save a checkpoint and print the --resume command (stop_signals).
Owns the loop and the recipes only: the algorithms live in agents.py, buffers in replay.py, the env in env.py,
rollouts and metrics in episodes.py.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import torch

import actors
import agents
import backend
import behavior_tree
import cli
import env as envmod
import episodes
import fast
import interventions
import perturb
import replay
from cli import doc
from files import atomic_torch_save, atomic_write_json
from logger import Logger, RunProgress, plot_curves, run_progress, trim_progress
from recipes import RECIPES, implied_recipe, recipe_values, recipes_help
from runs import (
    CHECKPOINT,
    exit_status,
    interrupt_name,
    one_step,
    recover_checkpoint,
    save_checkpoint,
    seed_everything,
    set_rng_states,
    stop_signals,
)

OBS_ENCODER = {"state": "none", "rgb": "resnet18", "depth": "depth", "voxel": "voxnet"}  # --encoder auto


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
    demos: str | None = doc(None, "demo .npz (contract format); default demos/<obs>_<n_demos>[_<boxes>][_<env-kw "
                                  "hash>].npz (default_demo_path), recorded with the scripted expert if missing",
                            "protocol")
    n_demos: int = doc(20, "successful scripted-expert demos to record when the demo file is missing", "protocol")
    boxes: str = doc("seen", "box set for training (seen | unseen | JSON path)", "env")
    eval_boxes: str = doc("seen", "box set for the periodic and final evaluation", "env")
    backend: Literal["pybullet", "real"] = doc("pybullet", "pybullet (the sim) | real (UR5e + EPick + 2 D405s: needs "
                                                           "--env-kw and --demos; no in-run evaluation, use "
                                                           "evaluate.py --backend real)", "env")
    env_kw: str = doc("", "JSON object of extra BoxPickEnv / backend kwargs, e.g. "
                          "'{\"robot_ip\": \"192.168.1.10\", \"camera_serials\": [\"...\", \"...\"]}'", "env")
    randomize: str = doc("", "domain randomization drawn per training episode: a perturb.py spec (NAME[=VALUE],"
                             "...) or 'default' (the ranges of evaluate.py --suite robustness); evaluations stay "
                             "clean", "env")
    randomize_demos: bool = doc(False, "record the demos under --randomize too (each demo episode draws its own "
                                       "perturbation; the expert acts on the sim's truth): demo file keyed by the "
                                       "spec", "env")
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
    weights_every: int = doc(10, "async / --actors: learner steps between weight pushes to the actors", "logging")
    actors: int = doc(0, "N env actors on Ray feed one learner (fleet.py; 0 = none; no --ray-address: local Ray)",
                      "logging")
    ray_address: str | None = doc(None, "--actors: join the Ray cluster at HOST:PORT (docs/DISTRIBUTED.md)", "logging")
    resources: str = doc("", "--actors: Ray custom resources per actor, JSON: '{\"robot\": 1}' = the arm's node",
                         "logging")
    actor_timeout: float = doc(60.0, "--actors: seconds without transitions before the run stops naming the actor",
                               "logging")
    intervene: Literal["none", "keyboard", "spacemouse", "scripted"] = doc(
        "none", "human interventions: the person's (scripted: the privileged expert's, when the policy strays) "
                "steps go to the demo buffer (interventions.py)", "protocol")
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
    try:
        extra_env_kwargs(cfg)  # a bad --env-kw is one line now, not after minutes of setup
    except BadConfig as e:
        cli.die("train.py", str(e))
    if cfg.backend == "real":
        if not cfg.demos and not cfg.resume:
            raise SystemExit("train.py: --backend real needs --demos (record them with teleop.py --device spacemouse "
                             "--backend real); the scripted expert is sim-only")
        cfg.eval_every, cfg.final_eval_episodes = 0, 0  # one robot: evaluate afterwards with evaluate.py --backend real
    return cfg, set(given)


# --------------------------------------------------------------------------------------------- input checks
class BadConfig(ValueError):
    """A flag value, --env-kw key, box set or run dir that train.py refuses before it writes anything (main: one
    line, exit 2)."""


POSITIVE = ("steps", "batch_size", "utd", "ensemble", "subsample", "n_demos", "checkpoint_every", "eval_episodes",
            "weights_every")                                                          # integers >= 1
NON_NEGATIVE = ("eval_every", "final_eval_episodes", "training_starts", "random_steps", "bc_warmstart",
                "critic_warmup", "threads", "trunk_shift", "actors")                            # integers >= 0
RANGES = {"updates_per_step": (0.0, math.inf, "> 0"), "lr": (0.0, math.inf, "> 0"),  # floats: low < x <= high
          "actor_timeout": (0.0, math.inf, "> 0"),
          "discount": (0.0, 1.0, "in (0, 1]"), "tau": (0.0, 1.0, "in (0, 1]")}
SET_BY_FLAGS = {k: "--" + k for k in envmod.SCRIPT_KWARGS}  # env.make_env's own keywords: not via --env-kw


def check_config(cfg: TrainConfig):
    """Every value train.py can check before it writes anything: counts and rates, --env-kw (JSON, known keys) and
    the box sets (--boxes, --eval-boxes: loaded). Bad -> BadConfig naming the flag."""
    flag = {f.name: cli.flag(f) for f in fields(TrainConfig)}
    for k in POSITIVE + NON_NEGATIVE:
        v, low = getattr(cfg, k), 1 if k in POSITIVE else 0
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise BadConfig(f"{flag[k]} must be an integer >= {low}, got {v!r}")
    if cfg.subsample > cfg.ensemble:
        raise BadConfig(f"--subsample ({cfg.subsample}) must not exceed --ensemble ({cfg.ensemble})")
    if not cfg.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in cfg.hidden):
        raise BadConfig(f"--hidden takes widths >= 1, got {' '.join(map(str, cfg.hidden)) or 'none'}")
    if cfg.buffer_capacity < 2:
        raise BadConfig(f"--buffer-capacity must be >= 2 (an observation and its next), got {cfg.buffer_capacity}")
    for k, (low, high, says) in RANGES.items():
        v = getattr(cfg, k)
        if not (isinstance(v, (int, float)) and low < v <= high):
            raise BadConfig(f"{flag[k]} must be {says}, got {v!r}")
    if not (isinstance(cfg.ft_filter, (int, float)) and 0.0 <= cfg.ft_filter <= 10.0):
        raise BadConfig(f"--ft-filter must be a time constant in [0, 10] s (0 = off), got {cfg.ft_filter!r}")
    for k in ("dropout", "bc_feature_dropout"):
        v = getattr(cfg, k)
        if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
            raise BadConfig(f"{flag[k]} must be in [0, 1), got {v!r}")
    if (cfg.actors or cfg.async_) and cfg.agent == "bc":
        raise BadConfig(f"{'--actors' if cfg.actors else '--async'} needs an RL agent (sac or drq); bc trains offline")
    if cfg.resources:
        import fleet  # ray only when asked for
        try:
            fleet.parse_resources(cfg.resources)
        except ValueError as e:
            raise BadConfig(str(e)) from None
    if cfg.intervene != "none" and (cfg.async_ and not cfg.actors or cfg.agent == "bc"):
        raise BadConfig("--intervene needs online RL in the single-process loop or with --actors (not --async, bc)")
    if cfg.intervene == "scripted" and cfg.backend != "pybullet":
        raise BadConfig("--intervene scripted needs the pybullet backend (the expert reads the sim's ground truth)")
    kw = extra_env_kwargs(cfg)
    taken = sorted(k for k in kw if k in SET_BY_FLAGS)
    if taken:
        raise BadConfig(f"--env-kw: {', '.join(taken)} {'is' if len(taken) == 1 else 'are'} set by "
                        f"{', '.join(SET_BY_FLAGS[k] for k in taken)}, not by --env-kw")
    if cfg.randomize:   # the training env's perturb (env kw): checked here, not minutes into the run
        try:
            perturb.parse(cfg.randomize)
        except ValueError as e:
            raise BadConfig(f"--randomize: {e}") from None
        if "perturb" in kw:
            raise BadConfig("--randomize and --env-kw's perturb both set the training perturbation: give one")
    if cfg.randomize_demos and not cfg.randomize:
        raise BadConfig("--randomize-demos records the demos under --randomize: give --randomize SPEC too")
    if cfg.randomize_demos and (cfg.demos or cfg.backend != "pybullet"):
        raise BadConfig("--randomize-demos records demos with the sim's scripted expert: it takes no --demos file "
                        "and needs the pybullet backend")
    valid = sorted(envmod.env_kw_keys(cfg.backend))
    unknown = sorted(k for k in kw if k not in valid)
    if unknown:
        raise BadConfig(f"--env-kw: unknown key(s) {', '.join(unknown)} for the {cfg.backend} backend; valid keys: "
                        f"{', '.join(valid)}")
    if cfg.backend == "pybullet":
        for k in ("boxes", "eval_boxes"):
            try:
                backend.load_boxes(getattr(cfg, k))
            except (ValueError, FileNotFoundError, TypeError) as e:
                raise BadConfig(f"{flag[k]}: {e}") from None


def new_run_dir(cfg: TrainConfig) -> str:
    """Where a new run goes: runs_dir/run_name (default_run_name when not given). A path that exists and is not an
    empty dir is refused (BadConfig): a new run never writes into an existing one."""
    run_dir = os.path.join(cfg.runs_dir, cfg.run_name or default_run_name(cfg))
    if os.path.exists(run_dir) and not (os.path.isdir(run_dir) and not os.listdir(run_dir)):
        raise BadConfig(f"{run_dir} exists already (a run dir); continue that run with --resume {run_dir}, or "
                        f"start a new one under another name with --run-name NAME")
    return run_dir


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


def make_env(cfg: TrainConfig, boxes: str, seed: int, symmetry: bool | None = None, randomize: bool = False,
             agent_view: bool = True, **kw):
    """env.make_env for this run as the agent sees it (agents.agent_env): through the --ft-filter low-pass, then in
    the symmetry wrapper with --symmetry (symmetry=False: never); agent_view=False: the raw env (recorded demos);
    randomize: the training env, with --randomize as its perturb; kw: more BoxPickEnv kwargs (an intervener's
    GUI/realtime)."""
    extra = dict(extra_env_kwargs(cfg), **({"perturb": cfg.randomize} if randomize and cfg.randomize else {}))
    e = envmod.make_env(cfg.backend, obs_keys(cfg), boxes, seed, extra, **kw)
    sym = cfg.symmetry if symmetry is None else symmetry
    return agents.agent_env(e, cfg.ft_filter if agent_view else 0.0, sym, seed)


def default_run_name(cfg: TrainConfig) -> str:
    return (f"{cfg.agent}-{cfg.obs}-{encoder_kind(cfg)}{'-frozen' if cfg.freeze_encoder else ''}"
            f"{f'-shift{cfg.trunk_shift}' if cfg.trunk_shift else ''}{'-sym' if cfg.symmetry else ''}-s{cfg.seed}")


def _short_hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:8]


def boxes_key(boxes: str) -> str:
    """What names a box set in a demo file's name: a set name as it is, a JSON box file "boxes" + 8 hex digits of its
    parsed boxes (the contents, not the path: an edited file is another set)."""
    if boxes in backend.BOX_SETS:
        return boxes
    return "boxes" + _short_hash([dataclasses.asdict(b) for b in backend.load_boxes(boxes)])


def default_demo_path(cfg: TrainConfig) -> str:
    """demos/<obs>_<n_demos>[_<boxes>][_<kwargs>].npz, keyed by what made the demos: the obs key, their number, the
    box set (none for "seen": the shipped name; "unseen"; a JSON file: boxes_key) and --env-kw (8 hex digits of the
    parsed kwargs, say a noisier camera; with --randomize-demos the spec too: demo_env_kwargs), so that demos recorded
    for other boxes or another sim setting are never reused. The seed is not in the key: the expert's episodes start
    from fixed seeds (record_demos), and runs of every seed share the file, as they always have. A file found under
    this name is checked against its own meta (check_demo_meta)."""
    name = f"{cfg.obs}_{cfg.n_demos}"
    if cfg.boxes != "seen":
        name += "_" + boxes_key(cfg.boxes)
    kw = demo_env_kwargs(cfg)
    if kw:
        name += "_" + _short_hash(kw)
    return os.path.join("demos", name + ".npz")


def check_demo_meta(cfg: TrainConfig, path: str, meta: dict):
    """A default-named demo file must say it was recorded for this run's boxes and env kwargs (files of versions
    that named them by the obs key and number only may hold other boxes' demos). Else one ValueError."""
    def extra(env: dict) -> dict:  # teleop.py's meta also names the backend and boxes there, and writes str(value)
        return {k: str(v) for k, v in env.items() if k not in SET_BY_FLAGS and k != "obs"}
    want_boxes, want_env = boxes_key(cfg.boxes), extra(demo_env_kwargs(cfg))
    got_boxes = meta.get("boxes_key", meta.get("boxes"))
    got_env = extra(meta.get("env") or {})
    if got_boxes != want_boxes or got_env != want_env:
        raise ValueError(f"{path} was recorded for boxes {got_boxes!r} and env kwargs {got_env}, not this run's "
                         f"{want_boxes!r} and {want_env}; move it away (the demos are then recorded again) or give a "
                         f"demo file with --demos")


def record_demos(cfg: TrainConfig, path: str, progress: RunProgress | None = None) -> str:
    """n_demos successful scripted-expert episodes (privileged, sim only) with state + this run's obs key."""
    raw = make_env(cfg, cfg.boxes, cfg.seed + 12345, symmetry=False, randomize=cfg.randomize_demos, agent_view=False)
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
    episodes.save_demos(path, eps, {"boxes": cfg.boxes, "boxes_key": boxes_key(cfg.boxes), "seed": cfg.seed,
                                    "env": {"obs": list(obs_keys(cfg)), **demo_env_kwargs(cfg)},
                                    "source": "behavior_tree.ScriptedExpert", "tries": tries})
    return path


def demo_env_kwargs(cfg: TrainConfig) -> dict:
    """The env kwargs the demos are recorded under: --env-kw, and --randomize as the perturb with --randomize-demos
    (the same key as --env-kw '{"perturb": SPEC}', so either way names one demo file)."""
    return dict(extra_env_kwargs(cfg), **({"perturb": cfg.randomize} if cfg.randomize_demos else {}))


def extra_env_kwargs(cfg: TrainConfig) -> dict:
    """--env-kw parsed (env.parse_env_kw); bad JSON -> BadConfig."""
    try:
        return envmod.parse_env_kw(cfg.env_kw)
    except ValueError as e:
        raise BadConfig(str(e)) from None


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
def setup(cfg: TrainConfig, train_env: bool = True):
    """Everything a run needs, checked before anything is written: -> run_dir, agent, online buffer, demo buffer (or
    None), sampler, resume state dict, progress bar, the training env (None unless `train_env`), and the step from
    which progress rows and TensorBoard events are dropped (a resumed run's rows past its checkpoint; None: a new
    run). A new run refuses an existing run dir (new_run_dir), checks the flags (check_config), the encoder weights
    (the agent), the env (the sim: built, also for BC and --async, which build theirs later) and the demos (loaded,
    or recorded into demos/) and only then creates its run dir and config.json. A resumed run first makes its
    checkpoint whole (recover_checkpoint) and drops progress.csv rows past it."""
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 2) // 2))
    device = None if cfg.device == "auto" else cfg.device
    check_config(cfg)
    run_dir = cfg.resume or new_run_dir(cfg)
    print(f"train.py: {'resuming' if cfg.resume else 'recipe ' + str(cfg.recipe) + ','} run dir {run_dir}", flush=True)
    seed_everything(cfg.seed)
    acfg = agent_config(cfg)
    agent = agents.make_agent(cfg.agent, acfg, device, cfg.seed)
    keys = obs_keys(cfg)
    state = {"step": 0, "episode": 0, "updates_owed": 0.0, "successes": [], "returns": [], "wall_s": 0.0, "warm": False}
    env = None
    if train_env or cfg.backend == "pybullet":  # unreachable hardware or a bad env value fails here, in seconds
        env = make_env(cfg, cfg.boxes, cfg.seed, randomize=True,
                       **interventions.env_kwargs_for(cfg.intervene, cfg.backend))
        if not train_env:
            env.close()
            env = None
    try:
        ck_path = os.path.join(run_dir, CHECKPOINT)
        ck = torch.load(ck_path, map_location=agent.device, weights_only=False) if (
            cfg.resume and os.path.exists(ck_path)) else None
        if cfg.resume:
            for line in recover_checkpoint(run_dir, ck):
                print(f"train.py: {line}", flush=True)
        if ck is not None:
            agent.load_state_dict(ck["agent_state"])
            set_rng_states(ck["rng"])
            for k in state:
                state[k] = ck.get(k, state[k])
            progress = run_progress(cfg, agent_config(cfg), run_dir, state)
            online = replay.ReplayBuffer.load(os.path.join(run_dir, "online.npz"))
            online.end_episode()  # the env restarts with a fresh episode
            demo_path = os.path.join(run_dir, "demo.npz")
            demo = replay.ReplayBuffer.load(demo_path) if os.path.exists(demo_path) else None
        else:  # a new run (or one stopped before its first checkpoint: it starts again in its dir)
            d = found_demos(cfg)
            missing = [k for k in keys if d is not None and k not in d["obs"]]
            if missing:
                raise ValueError(f"{cfg.demos or default_demo_path(cfg)}: the demos lack obs key(s) {missing}; "
                                 f"they hold {sorted(d['obs'])}")
            progress = run_progress(cfg, agent_config(cfg), run_dir)
            try:
                online, demo = demo_buffers(cfg, keys, progress, d)
            except BaseException:
                progress.bar.leave = False  # the error's line, not a bar, is what stays on the screen
                progress.close()
                raise
            if not cfg.resume:
                os.makedirs(run_dir, exist_ok=True)
                atomic_write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(cfg))
        purge_step = None
        if cfg.resume:
            purge_step = state["step"] + 1 if ck is not None else 0
            dropped = trim_progress(run_dir, purge_step)
            if dropped:
                print(f"train.py: dropped {dropped} progress.csv row(s) logged after the checkpoint at step "
                      f"{state['step'] if ck is not None else '(none)'}", flush=True)
    except BaseException:
        if env is not None:
            env.close()
        raise
    mode = "symmetric" if demo is not None else "shared"
    sampler = replay.Sampler(online, demo, cfg.batch_size, mode, agent.device)
    if replay.attach_trunk_cache(agent, online, demo):
        progress.write(f"train.py: {acfg.encoder} starts with frozen layers and its input is not augmented: each "
                       f"stored observation's output of them is computed once and cached"
                       + (f" (--trunk-shift {acfg.trunk_shift} shifts the cached features)" if acfg.trunk_shift
                          else ""))
    return run_dir, agent, online, demo, sampler, state, progress, env, purge_step


def found_demos(cfg: TrainConfig) -> dict | None:
    """The demos of a new run: --demos (it must exist), else the default demo file when there is one (checked
    against its meta); None: the default file is missing (demo_buffers records it). Bad -> one ValueError."""
    path = cfg.demos or default_demo_path(cfg)
    if not os.path.exists(path):
        if cfg.demos:
            raise FileNotFoundError(f"{path}: demo file not found")
        return None
    d = episodes.load_demos(path)
    if not cfg.demos:
        check_demo_meta(cfg, path, d["meta"])
    return d


def demo_buffers(cfg: TrainConfig, keys: tuple, progress: RunProgress, d: dict | None = None):
    """A new run's (online buffer, demo buffer or None) from its demos (`d`: found_demos' answer; None: recorded
    now with the scripted expert into the default demo file)."""
    if d is None:
        d = found_demos(cfg)
    if d is None:
        path = default_demo_path(cfg)
        progress.write(f"train.py: {path} not found, recording {cfg.n_demos} demos with the scripted expert")
        record_demos(cfg, path, progress)
        d = episodes.load_demos(path)
    else:
        progress.add("demo", cfg.n_demos)
    sym_seed = cfg.seed + 31337 if cfg.symmetry else None
    shapes = {k: d["obs"][k].shape[1:] for k in keys if k in d["obs"]}
    if cfg.demo_sampling == "shared" and cfg.agent != "bc":
        return replay.buffer_from_demos(d, keys, cfg.buffer_capacity, sym_seed, cfg.seed, cfg.ft_filter), None
    demo = replay.buffer_from_demos(d, keys, None, sym_seed, cfg.seed + 1, cfg.ft_filter)
    return replay.ReplayBuffer(shapes, cfg.buffer_capacity if cfg.agent != "bc" else 2, cfg.seed), demo


@contextlib.contextmanager
def discard_unsaved(cfg: TrainConfig, run_dir: str, *closing):
    """The warm start of a run (before its training loop): a new run that stops there (an error, Ctrl-C, SIGTERM)
    before its first checkpoint leaves no run dir behind (the demos it recorded stay in demos/); stopped after the
    warm start's checkpoint, it says how to resume. `closing` (a Logger, an env, the bar) are closed first."""
    try:
        yield
    except BaseException as e:
        saved = os.path.exists(os.path.join(run_dir, CHECKPOINT))
        if isinstance(e, KeyboardInterrupt) and saved:
            for c in closing:
                if c is not None:
                    c.close()
            print(f"train.py: interrupted ({interrupt_name(e)}); {run_dir}/checkpoint.pt holds the run at step 0 "
                  f"(continue with: python train.py --resume {run_dir})", flush=True)
            raise SystemExit(exit_status(e)) from None
        if not cfg.resume and not saved:
            for c in closing:
                if c is not None:
                    c.close()
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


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
    """cfg.eval_episodes-style evaluation on the eval boxes (seeds 10000+, not the test seeds) of a snapshot of the
    agent in fp64, as evaluate.py runs a policy: the same numbers on every CPU (bf16 stays in training only)."""
    ev = make_env(cfg, cfg.eval_boxes, cfg.seed + 999)
    ticker = progress.evaluation(n) if progress is not None else None
    try:
        pol = agents.snapshot_policy(cfg.agent, agent)
        return episodes.evaluate(pol, ev, episodes=n, seed=10_000, progress=False, record=ticker)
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
    """The training run (agent bc: train_bc). Ctrl-C, SIGTERM and SIGHUP save a checkpoint and print the --resume
    command (exit status 128 + the signal's number: stop_signals)."""
    with stop_signals():
        run_dir, agent, online, demo, sampler, state, progress, env, purge = setup(cfg, train_env=cfg.agent != "bc")
        logger = Logger(run_dir, purge_step=purge)
        t_start = time.time() - state["wall_s"]
        if cfg.agent == "bc":
            return train_bc(cfg, run_dir, agent, online, demo, sampler, state, logger, progress)
        with discard_unsaved(cfg, run_dir, logger, env, progress):
            if warm_start(cfg, agent, demo, logger, state, progress):
                with one_step():
                    save_checkpoint(run_dir, cfg, agent, online, demo, state)
                shutil.copyfile(os.path.join(run_dir, "policy.pt"), os.path.join(run_dir, "policy_warmstart.pt"))
                if cfg.eval_every:
                    progress.phase("evaluation after the warm start")
                    ev = evaluate_agent(cfg, agent, cfg.eval_episodes, progress)
                    log_eval(logger, "eval", 0, ev, agent, t_start)
                    progress.write(f"after warm start: eval success {ev['success_rate']:.2f} return "
                                   f"{ev['return_mean']:.1f}")
        rng = np.random.default_rng(cfg.seed + state["step"])
        interrupted, store = None, interventions.EpisodeStore(online, demo)
        person = interventions.make_intervener(cfg.intervene, env, cfg.seed)
        try:
            obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"],
                               options={"box_index": state["episode"] % env.unwrapped.n_boxes})
            if person is not None:
                person.reset(cfg.seed * 100_000 + state["episode"])
            ep_ret, ep_len, m = 0.0, 0, {}
            progress.phase("training")
            t_sps, s_sps, sps = time.time(), state["step"], 0.0
            while state["step"] < cfg.steps:
                with one_step():  # a stop signal waits for the step to be stored and counted
                    if state["step"] < cfg.random_steps:
                        a = rng.uniform(-1, 1, backend.ACTION_DIM).astype(np.float32)
                    else:
                        a = agent.act(obs, deterministic=False)
                    a, took = person.step(obs, a) if person is not None else (a, False)
                    next_obs, r, term, trunc, info = env.step(a)
                    store.add(obs, a, float(r), next_obs, bool(term), bool(trunc), took)
                    obs = next_obs
                    ep_ret += float(r)
                    ep_len += 1
                    state["step"] += 1
                    if sampler.ready(cfg.training_starts):
                        state["updates_owed"] += cfg.updates_per_step
                while state["updates_owed"] >= 1.0:
                    with one_step():
                        m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                        state["updates_owed"] -= 1.0
                progress.add("step")
                if term or trunc:
                    now = time.time()
                    sps = (state["step"] - s_sps) / max(now - t_sps, 1e-9)
                    t_sps, s_sps = now, state["step"]
                    n_int, n_steps = store.end_episode()
                    log_episode(cfg, logger, progress, state, agent, ep_ret, ep_len, bool(info.get("success", False)),
                                sps, t_start, {**m, "interventions": n_int, "intervention_steps": n_steps})
                    ep_ret, ep_len = 0.0, 0
                    obs, _ = env.reset(seed=cfg.seed * 100_000 + state["episode"],
                                       options={"box_index": state["episode"] % env.unwrapped.n_boxes})
                    if person is not None:
                        person.reset(cfg.seed * 100_000 + state["episode"])
                after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress)
        except KeyboardInterrupt as e:
            interrupted = e
        finally:
            store.end_episode()
            if hasattr(person, "close"):
                person.close()
            env.close()
        return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


def after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress):
    """Every step of train / train_bc: the periodic evaluation and checkpoint when they are due."""
    if cfg.eval_every and state["step"] % cfg.eval_every == 0 and state["step"] < cfg.steps:
        periodic_eval(cfg, run_dir, agent, state, logger, t_start, progress)
    if state["step"] % cfg.checkpoint_every == 0:
        state["wall_s"] = time.time() - t_start
        with one_step():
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
    interrupted = None
    try:
        while state["step"] < cfg.steps:
            with one_step():
                m = agent.update([sampler.sample()])
                state["step"] += 1
            progress.add("step")
            if state["step"] % 100 == 0:
                progress.bar.set_postfix(loss=f"{m['bc_loss']:.2f}", suction=f"{m['suction_on_mean']:.2f}")
                logger.log({"step": state["step"], "kind": "train", "actor_loss": m["bc_loss"],
                            "updates": agent.updates, "wall_s": time.time() - t_start})
            after_step(cfg, run_dir, agent, online, demo, state, logger, t_start, progress)
    except KeyboardInterrupt as e:
        interrupted = e
    return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


def save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted: BaseException | None,
                    progress: RunProgress) -> dict:
    """Last checkpoint; when interrupted (Ctrl-C, SIGTERM, SIGHUP) say how to resume and exit 128 + the signal's
    number (130, 143, 129), else the final evaluation."""
    state["wall_s"] = time.time() - t_start
    with one_step():
        save_checkpoint(run_dir, cfg, agent, online, demo, state)
    if interrupted is not None:
        progress.close()
        logger.close()
        print(f"train.py: interrupted ({interrupt_name(interrupted)}) at step {state['step']}; saved "
              f"{run_dir}/checkpoint.pt (continue with: python train.py --resume {run_dir})", flush=True)
        raise SystemExit(exit_status(interrupted))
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


def actor_env_kwargs(cfg: TrainConfig) -> dict:
    """BoxPickEnv kwargs of an actor's training env (--async, --actors): --env-kw, --randomize as its perturb, and
    what an intervener needs (interventions.env_kwargs_for)."""
    return dict(backend=cfg.backend, obs=obs_keys(cfg), boxes=cfg.boxes, seed=cfg.seed, **extra_env_kwargs(cfg),
                **({"perturb": cfg.randomize} if cfg.randomize else {}),
                **interventions.env_kwargs_for(cfg.intervene, cfg.backend))


def learner_setup(cfg: TrainConfig):
    """train_async / train_fleet: setup without a training env, the logger, the warm start (saved) -> run_dir,
    agent, online, demo, sampler, state, progress, logger, t_start."""
    run_dir, agent, online, demo, sampler, state, progress, _, purge = setup(cfg, train_env=False)
    if not cfg.threads:
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))  # the actors have their own cores
    logger = Logger(run_dir, purge_step=purge)
    t_start = time.time() - state["wall_s"]
    with discard_unsaved(cfg, run_dir, logger, progress):
        if warm_start(cfg, agent, demo, logger, state, progress):
            with one_step():
                save_checkpoint(run_dir, cfg, agent, online, demo, state)
    return run_dir, agent, online, demo, sampler, state, progress, logger, t_start


def train_async(cfg: TrainConfig) -> dict:
    """Actor process (env + policy, 1 thread) and learner (this process; actors.learn): transitions flow through a
    queue, the encoder + actor weights go back through shared memory every `weights_every` learner steps. Ctrl-C,
    SIGTERM and SIGHUP stop the actor and save, as in train."""
    with stop_signals():
        run_dir, agent, online, demo, sampler, state, progress, logger, t_start = learner_setup(cfg)

        def on_checkpoint():
            state["wall_s"] = time.time() - t_start
            save_checkpoint(run_dir, cfg, agent, online, demo, state)
        progress.phase("training [async]")
        interrupted = actors.learn(cfg, agent, online, demo, sampler, state, progress, actor_env_kwargs(cfg),
                                   lambda *a: log_episode(cfg, logger, progress, state, agent, *a[:4], t_start, a[4]),
                                   on_checkpoint)
        return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)


def train_fleet(cfg: TrainConfig) -> dict:
    """--actors N: N env actors on Ray feed this learner (fleet.learn); setup, warm start, logging and checkpoints as
    in train_async. A silent or repeatedly dying actor stops the run with one line, after a checkpoint."""
    import fleet  # ray only when asked for
    started = fleet.init_ray(cfg.ray_address)
    try:
        with stop_signals():
            run_dir, agent, online, demo, sampler, state, progress, logger, t_start = learner_setup(cfg)

            def on_checkpoint():
                state["wall_s"] = time.time() - t_start
                save_checkpoint(run_dir, cfg, agent, online, demo, state)
            env_kw = actor_env_kwargs(cfg)
            progress.phase(f"training [{cfg.actors} Ray actor{'s' if cfg.actors > 1 else ''}]")
            try:
                interrupted = fleet.learn(cfg, agent, online, demo, sampler, state, progress, env_kw, lambda *a: (
                    log_episode(cfg, logger, progress, state, agent, *a[:4], t_start, a[4])), on_checkpoint,
                    fleet.parse_resources(cfg.resources))
            except (fleet.ActorSilent, fleet.ActorGone) as e:
                with one_step():
                    on_checkpoint()
                progress.close()
                logger.close()
                raise SystemExit(f"train.py: {e}; saved {run_dir}/checkpoint.pt at step {state['step']} (continue "
                                 f"with: python train.py --resume {run_dir})") from None
            return save_and_finish(cfg, run_dir, agent, online, demo, state, logger, t_start, interrupted, progress)
    finally:
        if started:
            fleet.shutdown_ray()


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
        check_config(cfg)
        if cfg.actors:
            return train_fleet(cfg)
        if cfg.async_:
            return train_async(cfg)
        return train(cfg)
    except BadConfig as e:  # a flag, --env-kw key, box set or run dir refused before anything is written
        cli.die("train.py", str(e))
    except (ValueError, FileNotFoundError, ConnectionError) as e:  # bad input / unreachable hardware: one line
        raise SystemExit(f"train.py: {e}") from None
    except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM / SIGHUP outside the training loop (which saves and says so)
        run_dir = cfg.resume or os.path.join(cfg.runs_dir, cfg.run_name or default_run_name(cfg))
        if os.path.exists(os.path.join(run_dir, CHECKPOINT)):  # setup of a resume, the final evaluation
            said = f"{run_dir} holds its last checkpoint (continue with: python train.py --resume {run_dir})"
        else:  # setup or warm start of a new run: discard_unsaved removed its dir
            said = "before the run saved anything; no run dir was left behind"
        print(f"train.py: interrupted ({interrupt_name(e)}); {said}", file=sys.stderr, flush=True)
        raise SystemExit(exit_status(e)) from None


if __name__ == "__main__":
    main()
