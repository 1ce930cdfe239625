"""evaluate.py — evaluate a policy with the paper's protocol, print Table III's columns, write videos/plots/tables.

    python evaluate.py --policy bt --boxes seen --episodes 30 --seed 0 [--temporal-ensemble] [--json OUT.json]
    python evaluate.py --policy runs/voxel --boxes unseen --video videos/voxel.mp4 --plot voxel_fig3.png
    python evaluate.py --table bt expert runs/voxel runs/depth          # markdown table, seen | unseen, best bold
    python evaluate.py --curves runs/voxel                              # progress.csv -> runs/voxel/curves.png
    python evaluate.py --policy bt --perturb ft_bias=3,ft_noise=1       # under a perturbation (perturb.py)
    python evaluate.py --suite robustness --suite-policies bt expert    # policies x perturbations, seen and unseen
    python evaluate.py --table runs/depth-s1 runs/depth-s2 r3.json      # across seeds: mean, bootstrap CI, IQM
    python evaluate.py --sensitivity camera --episodes 16              # what camera perturbations do to the inputs
    python evaluate.py --sensitivity sensor --episodes 16              # ... and sensor ones to the state's F/T dims

--policy: bt (the paper's behaviour tree), expert (the privileged scripted expert, sim only) or a training run
directory / checkpoint file (agents.load_policy). --boxes: seen | unseen | FILE.json (env.load_boxes).
Episode i starts from env.reset(seed=seed + i, options={"box_index": i % n_boxes}), so every policy sees the same
starts (episodes.evaluate). Success: last reward > 50 (or info["success"]); return = summed reward; time = steps
/ 10 Hz (sim seconds); mean over all episodes, +- std over the successful ones (as the paper's tables);
smoothness d = mean over the 6 motion dims of the L2 norm of the action differences (Sec. V-D, Table V).
Every success rate is printed with its 95 % Wilson interval (stats.wilson). --table items are policies or result
JSON files (--json of --policy or --table); items whose names differ only in a `-s<seed>` suffix are seeds of one
policy, and get the mean over seeds with a 95 % percentile-bootstrap interval, and the IQM from 4 seeds on (rliable).
--perturb SPEC evaluates under perturb.py's perturbations (the env kw perturb); --suite robustness runs
--suite-policies under every perturbation of perturb.SUITE (the same seeds for every policy and cell) on
--suite-boxes and prints one markdown table; --suite clean (or a ';'-separated list of specs) runs only those.
Learned policies run in float64 in the sim (--precision auto = fp64, agents.LoadedPolicy.use_precision), so the
numbers are the same on every CPU; --precision fp32 is faster (the VoxNet policies 4-5x) but can move a rate by an
episode or two between CPU kinds, bf16 autocasts the encoders (faster where the CPU has AVX512-BF16 / AMX); both name
the CPU ("precision"). On the real arm auto is fp32: there the 10 Hz control period, not reproducibility, decides.
--sensitivity camera (or ';'-separated camera specs) replays the expert's clean episodes under each camera
perturbation (same seeds, same actions, so the same motion) and prints how much each input changes and how far each
frozen shape-pretrained trunk (recipes.SHAPES) moves, as a share of the spread between clean frames
(`input_sensitivity`); --sensitivity sensor does the same for the suite's F/T and pressure rows and the state's
sensor dims: each dim's RMS change over its clean spread (`state_sensitivity`).
--video writes the wrist RGB view beside a third-person view for the first --video-episodes episodes;
--plot writes the voxel grid and both depth images at three moments of one episode (like the paper's Fig. 3).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

import cli
import env as env_mod
import episodes
import perturb as perturb_mod
import recipes
import stats
from backend import HZ
from behavior_tree import BehaviorTree, ScriptedExpert
from cli import doc
from files import atomic_path, atomic_write
from logger import plot_curves

CONTACT_FORCE_N = -3.0   # force z below this = contact (reference §10), used to pick the plot's middle moment


@dataclass
class Args:
    """Command line of evaluate.py (every default here)."""
    policy: str = doc("", "bt | bt-retry | expert | RUN_DIR_OR_CHECKPOINT", "policy")
    table: tuple[str, ...] = doc((), "policies/runs to evaluate on seen and unseen; prints a markdown table", "policy")
    temporal_ensemble: bool = doc(False, "temporal ensembling, weights 0.5/0.3/0.2/0.1 (Eq. 4)", "policy")
    precision: Literal["auto", "fp64", "fp32", "bf16"] = doc(
        "auto", "learned policies' arithmetic: fp64 gives the same numbers on every CPU; fp32 (faster) and bf16 "
        "(autocast) ones can differ between CPU kinds and are printed with the CPU's name; auto: fp64 in the sim, "
        "fp32 on the real arm (a VoxNet step in fp64 can take half the 100 ms control period)", "policy")
    boxes: str = doc("seen", "seen | unseen | FILE.json", "protocol")
    episodes: int = doc(30, "episodes (paper: 30)", "protocol")
    seed: int = doc(0, "episode i uses env seed seed + i", "protocol")
    perturb: str = doc("", "perturbations, NAME[=VALUE],... (perturb.py), e.g. ft_bias=3,gains=0.5", "protocol")
    suite: str = doc("", "robustness (perturb.SUITE) | clean | SPEC;SPEC;...: a policies x perturbations table",
                     "protocol")
    suite_policies: tuple[str, ...] = doc(("bt", "expert"), "the policies of --suite", "protocol")
    suite_boxes: str = doc("seen,unseen", "comma-separated box sets / JSON files of --suite", "protocol")
    sensitivity: str = doc("", "camera | sensor (the suite's camera or sensor rows) | SPEC;SPEC;...: input and "
                           "frozen-trunk change under camera perturbations, or the state's sensor dims' change under "
                           "sensor ones, on --boxes", "protocol")
    backend: Literal["pybullet", "real"] = doc("pybullet", "pybullet | real (then give --env-kw)", "env")
    env_kw: str = doc("", "JSON object of extra BoxPickEnv / backend kwargs, e.g. '{\"robot_ip\": \"192.168.1.10\"}'",
                      "env")
    json: str = doc("", "write the results (and per-episode rows) to this JSON file", "outputs")
    video: str = doc("", "write an mp4: wrist view beside a third-person view", "outputs")
    video_episodes: int = doc(3, "episodes in the video", "outputs")
    plot: str = doc("", "write a Fig.3-like PNG: voxel grid + depth images at 3 moments", "outputs")
    plot_episode: int = doc(0, "which episode of the protocol --plot shows", "outputs")
    curves: str = doc("", "RUN_DIR: plot its progress.csv as PNG (logger.plot_curves)", "outputs")
    curves_out: str = doc("", "output PNG of --curves (default RUN_DIR/curves.png)", "outputs")
    progress: bool = doc(True, "progress bar", "outputs")


def parse_args(argv=None) -> Args:
    args = cli.parse(Args, argv, "evaluate.py", __doc__.split("\n\n")[0], "\n".join(__doc__.splitlines()[1:]),
                     ("policy", "protocol", "env", "outputs"))
    if args.precision == "auto":    # fp64 in the sim (reproducible), fp32 on the arm (the control period)
        args.precision = "fp32" if args.backend == "real" else "fp64"
    return args


def die(msg: str, code: int = 2):
    cli.die("evaluate.py", msg, code)


# ------------------------------------------------------------------------------------------- policies
class KeyFilter:
    """Hands a policy only the observation keys it was made for (the env may carry extras for video/plots)."""

    def __init__(self, policy, keys):
        self.policy, self.keys = policy, tuple(keys)

    def reset(self, seed=None):
        self.policy.reset(seed=seed)

    def act(self, obs):
        return self.policy.act({k: obs[k] for k in self.keys})


def _check_boxes(spec: str):
    try:
        return env_mod.load_boxes(spec)
    except (ValueError, FileNotFoundError, KeyError, TypeError) as e:
        die(f"--boxes '{spec}': {e}")


def policy_obs_keys(spec: str, precision: str = "fp64"):
    """Observation keys a policy needs; loads agent policies (lazily imports agents) in `precision`. Returns
    (keys, policy|None)."""
    if spec in ("bt", "bt-retry", "expert"):
        return ("state",), None
    if not os.path.exists(spec):
        die(f"--policy '{spec}': not bt, bt-retry, expert, or an existing run directory / checkpoint file")
    try:
        import agents  # here: torch is needed only for learned policies (bt and expert evaluate without it)
        pol = agents.load_policy(spec, precision=precision)
    except (ValueError, FileNotFoundError, KeyError) as e:
        die(f"--policy '{spec}': {e}")
    keys = getattr(pol, "obs_keys", None) or getattr(getattr(pol, "cfg", None), "obs_keys", None)
    if keys is None:
        die(f"--policy '{spec}': the loaded policy does not say which observations it needs (no obs_keys)")
    return tuple(keys), pol


def make_env(boxes: str, keys, args: Args, render_mode=None, perturb=None):
    """env.make_env from --backend / --env-kw and --perturb (or `perturb`: a suite cell's spec); bad JSON, a bad
    spec, unreachable or missing hardware: one line."""
    spec = args.perturb if perturb is None else perturb
    try:
        kw = env_mod.parse_env_kw(args.env_kw)
        if spec:
            if "perturb" in kw:
                die("give the perturbation by --perturb or by --env-kw's perturb, not both")
            kw["perturb"] = spec
        return env_mod.make_env(args.backend, keys, boxes, env_kw=kw, render_mode=render_mode)
    except (ValueError, ConnectionError, ImportError, RuntimeError) as e:
        die(str(e))


def build_policy(spec: str, loaded, env, seed: int, keys):
    if spec in ("bt", "bt-retry"):  # bt: the public code's latch; bt-retry: paper III-A, re-attempt on a lost grip
        pol = BehaviorTree(seed, retry_lost_grip=spec == "bt-retry")
    elif spec == "expert":
        pol = ScriptedExpert(env, seed)
    else:
        pol = loaded
    return KeyFilter(pol, keys)


def run_eval(spec: str, boxes: str, args: Args, loaded=None, keys=None, perturb=None) -> dict:
    if keys is None:
        keys, loaded = policy_obs_keys(spec, args.precision)
    perturb = args.perturb if perturb is None else perturb
    e = make_env(boxes, keys, args, perturb=perturb)
    try:
        pol = build_policy(spec, loaded, e, args.seed, keys)
        res = episodes.evaluate(pol, e, episodes=args.episodes, seed=args.seed,
                                temporal_ensemble=args.temporal_ensemble, progress=args.progress)
    finally:
        e.close()
    res.update(policy=spec, boxes=boxes, seed=args.seed, temporal_ensemble=args.temporal_ensemble,
               precision=precision(loaded, args), perturb=perturb_mod.to_text(perturb_mod.parse(perturb)),
               successes=int(sum(r["success"] for r in res["rows"])))
    return res


def precision(loaded, args: Args) -> str:
    """"fp64" (a learned policy in float64, or a policy without a net: the same numbers on every CPU), or
    "fp32 on <CPU>" / "bf16 on <CPU>": such numbers can depend on the CPU kind, so they name it."""
    if loaded is None or args.precision == "fp64":
        return "fp64"
    import fast  # here: torch only for learned policies, as agents above
    return f"{args.precision} on {fast.cpu_name()}"


# ------------------------------------------------------------------------------------------- printing
def fmt_pm(m, s, nd=1):
    return f"{m:.{nd}f} ± {s:.{nd}f}" if np.isfinite(s) else f"{m:.{nd}f} ± –"


def print_result(res: dict):
    print(f"\npolicy {res['policy']} | boxes {res['boxes']} | {res['episodes']} episodes, seed {res['seed']}"
          f"{' | temporal ensemble' if res['temporal_ensemble'] else ''}"
          f"{' | perturb ' + res['perturb'] if res.get('perturb') else ''}")
    print("| Success [%] | Return | Time [s] | Smoothness d̄ |")
    print("|---:|---:|---:|---:|")
    print(f"| {100 * res['success_rate']:.1f} | {fmt_pm(res['return_mean'], res['return_std'])} | "
          f"{fmt_pm(res['time_mean'], res['time_std'], 2)} | {res['smoothness']:.2f} |")
    k, n = _successes(res), res["episodes"]
    lo, hi = stats.wilson(k, n)
    print(f"success {k}/{n} = {100 * k / n:.1f} %, 95 % Wilson interval [{100 * lo:.1f}, {100 * hi:.1f}] %")
    per_box = {}
    for r in res["rows"]:
        per_box.setdefault(r["box"], []).append(r["success"])
    print("per box: " + ", ".join(f"{b} {sum(v)}/{len(v)}" for b, v in per_box.items()))
    fails = [f"ep{r['episode']}:{r['seal_fail'] or ('force' if r['force_truncated'] else 'timeout')}"
             for r in res["rows"] if not r["success"]]
    if fails:
        print("failures: " + " ".join(fails))
    print("(± = std over successful episodes, as the paper's tables; time = sim seconds)")
    if res.get("precision", "fp64") != "fp64":
        print(f"precision: {res['precision']} (these numbers can depend on the CPU kind; not so with fp64)")


def markdown_table(results: list[tuple[str, dict, dict]]) -> str:
    """results: [(label, seen_result, unseen_result)] -> markdown in Table III's layout, best values bold."""
    cols = []  # per set: success (max), return mean (max), time mean (min)
    for j in (1, 2):
        cols.append(max(r[j]["success_rate"] for r in results))
        cols.append(max(r[j]["return_mean"] for r in results))
        cols.append(min(r[j]["time_mean"] for r in results))

    def b(txt, is_best):
        return f"**{txt}**" if is_best else txt

    lines = ["| ID | Policy | seen: Success [%] [95 % CI] | seen: Reward | seen: Time [s] | "
             "unseen: Success [%] [95 % CI] | unseen: Reward | unseen: Time [s] |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for i, (label, *rs) in enumerate(results, 1):
        cells = []
        for j, r in enumerate(rs):
            best_s, best_r, best_t = cols[3 * j: 3 * j + 3]
            lo, hi = stats.wilson(_successes(r), r["episodes"])
            cells += [b(f"{100 * r['success_rate']:.1f}", r["success_rate"] == best_s)
                      + f" [{100 * lo:.0f}, {100 * hi:.0f}]",
                      b(fmt_pm(r["return_mean"], r["return_std"]), r["return_mean"] == best_r),
                      b(fmt_pm(r["time_mean"], r["time_std"], 2), r["time_mean"] == best_t)]
        lines.append(f"| ({i}) | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _successes(res: dict) -> int:
    """Successful episodes of a result (older result files have only success_rate and episodes)."""
    if "rows" in res:
        return int(sum(bool(r["success"]) for r in res["rows"]))
    return int(round(res["success_rate"] * res["episodes"]))


SEED_SUFFIX = re.compile(r"[-_]s(?:eed)?\d+$")


def seed_group(label: str) -> str:
    """The policy a run / result belongs to: its name less a `-s<seed>` suffix (runs/depth-s2 -> depth)."""
    name = os.path.basename(os.path.normpath(label))
    name = name[:-5] if name.endswith(".json") else name
    return SEED_SUFFIX.sub("", name)


def load_results(path: str) -> list[tuple[str, dict, dict]]:
    """A result JSON (--json of --policy: one box set; of --table: [{label, seen, unseen}]) -> [(label, seen, unseen)]
    (a one-set result fills the column of its box set, the other is None); a bad file is one line."""
    import json
    try:
        data = json.load(open(path))
    except (OSError, ValueError) as e:
        die(f"--table '{path}': cannot read the result JSON: {e}")
    name = os.path.basename(path)[:-5]
    if isinstance(data, dict) and "success_rate" in data:
        col = "unseen" if data.get("boxes") == "unseen" else "seen"
        return [(name, data if col == "seen" else None, data if col == "unseen" else None)]
    if isinstance(data, list) and all(isinstance(d, dict) and "seen" in d and "unseen" in d for d in data):
        return [(name if len(data) == 1 else f"{name}:{d.get('label', i)}", d["seen"], d["unseen"])
                for i, d in enumerate(data)]
    die(f"--table '{path}': not an evaluate.py result (--json of --policy or --table)")


def seeds_table(results: list[tuple[str, dict, dict]]) -> str:
    """Policies with several seeds (seed_group): per box set the mean success over seeds with its 95 % percentile-
    bootstrap interval over seeds (stats.bootstrap_ci) and the IQM of the per-seed rates from 4 seeds on."""
    groups = {}
    for label, *rs in results:
        groups.setdefault(seed_group(label), []).append(rs)
    lines = ["| policy | seeds | seen: mean success [%] [95 % bootstrap CI] | seen: IQM | "
             "unseen: mean success [%] [95 % bootstrap CI] | unseen: IQM |", "|---|---:|---:|---:|---:|---:|"]
    for g, members in groups.items():
        cells = []
        for j in (0, 1):
            rates = [m[j]["success_rate"] for m in members if m[j] is not None]
            if not rates:
                cells += ["–", "–"]
                continue
            lo, hi = stats.bootstrap_ci(rates)
            cells += [f"{100 * np.mean(rates):.1f} [{100 * lo:.1f}, {100 * hi:.1f}]",
                      f"{100 * stats.iqm(rates):.1f}" if len(rates) >= 4 else "–"]
        lines.append(f"| {g} | {len(members)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def suite_specs(name: str, flag: str = "--suite") -> tuple[str, ...]:
    """--suite: "robustness" (perturb.SUITE), "clean", or ';'-separated specs (each checked: one line if bad)."""
    specs = perturb_mod.SUITE if name == "robustness" else ("clean",) if name == "clean" else \
        tuple(x.strip() for x in name.split(";") if x.strip())
    for sp in specs:
        try:
            perturb_mod.parse(sp)
        except ValueError as e:
            die(f"{flag}: {e}")
    return specs


def run_suite(args: Args) -> list[dict]:
    """Every --suite-policies policy under every suite perturbation on every --suite-boxes set, the same seeds for
    all; prints and returns the cells."""
    specs, sets = suite_specs(args.suite), [b.strip() for b in args.suite_boxes.split(",") if b.strip()]
    for b in sets:
        _check_boxes(b)
    cells = []
    for pol in args.suite_policies:
        keys, loaded = policy_obs_keys(pol, args.precision)
        for sp in specs:
            for b in sets:
                res = run_eval(pol, b, args, loaded, keys, perturb=perturb_mod.NAMED.get(sp, sp))
                cells.append(dict(policy=pol, perturb=sp, boxes=b, result=res))
                print(f"{pol} | {b} | {sp}: {stats.fmt_rate(_successes(res), res['episodes'])}", flush=True)
    print(f"\n{args.episodes} episodes per cell, seed {args.seed} (episode i: env seed seed + i); success [%] "
          f"[95 % Wilson interval]\n")
    print(suite_table(cells, args.suite_policies, specs, sets))
    return cells


def suite_table(cells: list[dict], policies, specs, sets) -> str:
    """Markdown: one row per perturbation, one column per policy x box set, 'rate [lo, hi]' (Wilson)."""
    by = {(c["policy"], c["perturb"], c["boxes"]): c["result"] for c in cells}
    label = {"bt": "BT", "bt-retry": "BT retry", "expert": "expert"}
    head = [f"{label.get(p, os.path.basename(os.path.normpath(p)))}: {b}" for p in policies for b in sets]
    lines = ["| perturbation | " + " | ".join(head) + " |", "|---|" + "---:|" * len(head)]
    for sp in specs:
        row = [stats.fmt_rate(_successes(by[p, sp, b]), by[p, sp, b]["episodes"]) for p in policies for b in sets]
        lines.append(f"| `{sp}` | " + " | ".join(row) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- sensitivity
def _suite_rows(kind: str) -> tuple:
    return tuple(sp for sp in perturb_mod.SUITE if sp != "clean" and
                 all(perturb_mod.PERTURBATIONS[k][0] == kind for k in perturb_mod.parse(sp)))


CAMERA_SPECS, SENSOR_SPECS = _suite_rows("camera"), _suite_rows("sensor")
# the state's sensor dims (STATE_LAYOUT's gripper: register, status; force; torque), in the state's scaled units
SENSOR_DIMS = dict(zip(("pressure", "grip", "Fx", "Fy", "Fz", "Tx", "Ty", "Tz"), [
    i for part in ("gripper", "force", "torque") for i in range(env_mod.STATE_DIM)[env_mod.STATE_LAYOUT[part]]]))
SENSITIVITY_EVERY = 2   # --sensitivity compares every 2nd frame (consecutive frames are much alike)


class _Replay:
    """Plays a recorded action sequence (the last action once it runs out)."""
    obs_keys = ("state",)

    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def reset(self, seed=None):
        self.t = 0

    def act(self, obs):
        self.t += 1
        return self.actions[min(self.t - 1, len(self.actions) - 1)]


def _expert_frames(boxes: str, args: Args, spec: str, actions=None, keys=env_mod.OBS_KEYS):
    """Every SENSITIVITY_EVERY-th observation (`keys`) of args.episodes expert episodes (or replays of `actions`)
    under `spec`; returns ({key: (N, ...)}, [actions per episode])."""
    e = make_env(boxes, keys, args, perturb=spec)
    frames, acts = [], []
    try:
        for i in range(args.episodes):
            pol = ScriptedExpert(e) if actions is None else _Replay(actions[i])
            ep = episodes.rollout(pol, e, seed=args.seed + i, options={"box_index": i % e.unwrapped.n_boxes},
                                  keep_obs=True)
            acts.append(ep["actions"])
            frames.append({k: v[::SENSITIVITY_EVERY] for k, v in ep["obs"].items()})
    finally:
        e.close()
    return {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}, acts


def input_sensitivity(boxes: str, args: Args, specs) -> list[dict]:
    """Per camera spec: the share of occupied voxels that change (1 - IoU with the clean grid), the mean absolute
    change of the depth and RGB pixels (of 255; a depth step is 0.78 mm), and per frozen shape-pretrained trunk the
    median distance of its output from the clean one over the median distance between two clean frames (0: untouched;
    1: as far as another scene). Episode i: env seed seed + i, box i mod n, the expert's clean actions replayed."""
    import torch  # here: only this mode needs the encoders

    import encoders
    bad = [k for sp in specs for k in perturb_mod.parse(sp) if perturb_mod.PERTURBATIONS[k][0] != "camera"]
    if bad:
        die(f"--sensitivity: {bad[0]} is not a camera perturbation (camera: "
            f"{', '.join(k for k, v in perturb_mod.PERTURBATIONS.items() if v[0] == 'camera')})")
    trunks = {rep: encoders.make_encoder(r["encoder"], amp=False, pretrained=os.path.join(
        recipes.WEIGHTS_DIR, f"{recipes.SHAPES_FILE[rep]}_shapes.pt")).eval() for rep, r in recipes.SHAPES.items()}

    @torch.no_grad()
    def trunk_out(enc, x):
        x = torch.as_tensor(x)
        return torch.cat([enc.encode_trunk(x[i:i + 16]).float().flatten(1) for i in range(0, len(x), 16)])
    clean, acts = _expert_frames(boxes, args, "", None)
    ref = {n: trunk_out(t, clean[t.obs_key]) for n, t in trunks.items()}
    spread = {n: float(torch.pdist(f).median()) for n, f in ref.items()}
    rows = []
    for sp in specs:
        p, _ = _expert_frames(boxes, args, sp, acts)
        if not np.array_equal(p["state"], clean["state"]):
            die(f"--sensitivity: {sp} changed the motion (the replay left the expert's path)")
        union = (p["voxel"] | clean["voxel"]).reshape(len(p["voxel"]), -1).sum(1)
        diff = (p["voxel"] != clean["voxel"]).reshape(len(p["voxel"]), -1).sum(1)
        row = dict(perturb=sp, frames=len(p["state"]), voxel_change=float(np.mean(diff / np.maximum(union, 1))),
                   depth_change=float(np.abs(p["depth"].astype(float) - clean["depth"]).mean()),
                   rgb_change=float(np.abs(p["rgb"].astype(float) - clean["rgb"]).mean()))
        for n, t in trunks.items():
            row[f"trunk_{n}"] = float((trunk_out(t, p[t.obs_key]) - ref[n]).norm(dim=1).median()) / spread[n]
        rows.append(row)
        print(f"{sp}: voxels {row['voxel_change']:.2f}, depth {row['depth_change']:.2f}, trunks "
              + ", ".join(f"{n} {row['trunk_' + n]:.3f}" for n in trunks), flush=True)
    return rows


def state_sensitivity(boxes: str, args: Args, specs) -> list[dict]:
    """Per sensor spec and per sensor dim of the state (SENSOR_DIMS): the RMS change of the reading over the spread
    (standard deviation) of the clean reading across the expert's frames: below 1 the reading still says more than
    the perturbation hides; far above 1 the dim is mostly perturbation. The first row ("clean spread") is the spread
    itself. Episode i as in input_sensitivity; the motion is checked to be the clean one (pose dims unchanged)."""
    bad = [k for sp in specs for k in perturb_mod.parse(sp) if perturb_mod.PERTURBATIONS[k][0] != "sensor"]
    if bad:
        die(f"--sensitivity: {bad[0]} is not a sensor perturbation (sensor: "
            f"{', '.join(k for k, v in perturb_mod.PERTURBATIONS.items() if v[0] == 'sensor')})")
    pose = np.r_[env_mod.STATE_LAYOUT["pos"], env_mod.STATE_LAYOUT["mrp"]]
    clean, acts = _expert_frames(boxes, args, "", None, ("state",))
    spread = {n: float(clean["state"][:, j].std()) for n, j in SENSOR_DIMS.items()}
    rows = [dict(perturb="clean spread", frames=len(clean["state"]), **spread)]
    for sp in specs:
        p, _ = _expert_frames(boxes, args, sp, acts, ("state",))
        if not np.array_equal(p["state"][:, pose], clean["state"][:, pose]):
            die(f"--sensitivity: {sp} changed the motion (the replay left the expert's path)")
        change = np.sqrt(np.mean((p["state"] - clean["state"]) ** 2, axis=0))
        rows.append(dict(perturb=sp, frames=len(p["state"]),
                         **{n: float(change[j]) / max(spread[n], 1e-9) for n, j in SENSOR_DIMS.items()}))
        print(f"{sp}: " + ", ".join(f"{n} {rows[-1][n]:.2f}" for n in SENSOR_DIMS), flush=True)
    return rows


def sensitivity_table(rows: list[dict]) -> str:
    """Markdown of input_sensitivity's or state_sensitivity's rows."""
    if rows and "Fz" in rows[0]:
        lines = ["| perturbation | " + " | ".join(SENSOR_DIMS) + " |", "|---|" + "---:|" * len(SENSOR_DIMS)]
        return "\n".join(lines + [f"| `{r['perturb']}` | " + " | ".join(f"{r[n]:.2f}" for n in SENSOR_DIMS) + " |"
                                   for r in rows])
    names = list(recipes.SHAPES)
    lines = ["| perturbation | voxels changed (1 - IoU) | depth change [of 255] | RGB change [of 255] | "
             + " | ".join(f"{n} trunk shift" for n in names) + " |", "|---|" + "---:|" * (3 + len(names))]
    for r in rows:
        vals = [f"{r[k]:.2f}" for k in ("voxel_change", "depth_change", "rgb_change")]
        lines.append(f"| `{r['perturb']}` | " + " | ".join(vals + [f"{r['trunk_' + n]:.3f}" for n in names]) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- videos
def _upscale(img: np.ndarray, h: int) -> np.ndarray:
    """Nearest-neighbour resize of an (H, W, 3) image to height h."""
    ys = (np.arange(h) * img.shape[0] / h).astype(int)
    w = int(round(img.shape[1] * h / img.shape[0]))
    xs = (np.arange(w) * img.shape[1] / w).astype(int)
    return img[ys][:, xs]


def write_video(spec: str, boxes: str, args: Args, out: str):
    """First --video-episodes episodes of the protocol: wrist RGB (left) beside env.render() (right), 10 fps."""
    import imageio.v2 as imageio
    keys, loaded = policy_obs_keys(spec, args.precision)
    e = make_env(boxes, tuple(keys) + ("rgb",), args, render_mode="rgb_array")
    frames = []

    def record(i, t, obs, a, r, info):
        third = np.asarray(e.render())[..., :3].astype(np.uint8)
        wrist = _upscale(np.asarray(obs["rgb"], dtype=np.uint8), third.shape[0])
        frames.append(np.concatenate([wrist, third], axis=1))

    try:
        pol = build_policy(spec, loaded, e, args.seed, keys)
        if args.temporal_ensemble:
            pol = episodes.TemporalEnsemble(pol)
        n_boxes = episodes.n_boxes(e)
        for i in range(max(1, args.video_episodes)):
            episodes.rollout(pol, e, seed=args.seed + i, options={"box_index": i % n_boxes}, record=record, episode=i)
    finally:
        e.close()
    h = max(f.shape[0] for f in frames) // 2 * 2
    w = max(f.shape[1] for f in frames) // 2 * 2          # even sizes for libx264 / yuv420p
    frames = [f[:h, :w] for f in frames]
    with atomic_path(out, suffix=".tmp.mp4") as tmp:
        imageio.mimwrite(tmp, frames, fps=HZ, macro_block_size=1)
    print(f"video: {len(frames)} frames -> {out}")


# ---------------------------------------------------------------------------------------------- plots
def _save_fig(fig, out: str):
    atomic_write(out, lambda f: fig.savefig(f, format="png", dpi=110, bbox_inches="tight"))


def plot_fig3(spec: str, boxes: str, args: Args, out: str):
    """Episode --plot-episode of the protocol: the voxel grid (3-D scatter of occupied voxels) and both depth images
    at the start, at first contact (or halfway) and at the end — like the paper's Fig. 3."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys, loaded = policy_obs_keys(spec, args.precision)
    e = make_env(boxes, tuple(keys) + ("voxel", "depth"), args)
    try:
        pol = build_policy(spec, loaded, e, args.seed, keys)
        i = args.plot_episode
        ep = episodes.rollout(pol, e, seed=args.seed + i, options={"box_index": i % episodes.n_boxes(e)},
                              keep_obs=True)
    finally:
        e.close()
    st = ep["obs"]["state"]
    contact = np.nonzero((st[:, 11] < CONTACT_FORCE_N) | (st[:, 8] > 0.5))[0]   # first contact or grip
    mid = int(contact[0]) if len(contact) else len(st) // 2
    moments = [("start", 0), ("contact" if len(contact) else "halfway", mid), ("end", len(st) - 1)]
    fig = plt.figure(figsize=(12, 11))
    for c, (name, t) in enumerate(moments):
        ax = fig.add_subplot(3, 3, 1 + c, projection="3d")
        vx = ep["obs"]["voxel"][t]
        ix, iy, iz = np.nonzero(vx)                         # (N,) indices of occupied voxels, 2 mm each
        ax.scatter(ix * 2, iy * 2, iz * 2, c=iz, cmap="viridis_r", s=2, marker="s")
        ax.set(xlim=(0, 100), ylim=(0, 100), zlim=(80, 0), xlabel="x [mm]", ylabel="y [mm]", zlabel="approach [mm]")
        ax.set_title(f"{name}, t = {t / HZ:.1f} s\nvoxel grid: {len(ix)} of 50x50x40 occupied", fontsize=10)
        for cam in range(2):
            a2 = fig.add_subplot(3, 3, 4 + 3 * cam + c)
            a2.imshow(ep["obs"]["depth"][t, cam, :, :, 0], cmap="gray", vmin=0, vmax=255)
            a2.set_title(f"depth camera {cam + 1}", fontsize=10)
            a2.axis("off")
    fig.suptitle(f"{spec} on {ep['box']} ({boxes} boxes, episode {i}, seed {args.seed + i}): "
                 f"{'success' if ep['success'] else 'failure'} in {ep['time']:.1f} s\n"
                 "voxel grid 2 mm, tool frame; depth: near = bright, capped at 20 cm, black = invalid")
    _save_fig(fig, out)
    plt.close(fig)
    print(f"plot: {out}")


# ----------------------------------------------------------------------------------------------- main
def main(argv=None):
    args = parse_args(argv)
    if args.episodes < 1:
        die(f"--episodes {args.episodes}: must be >= 1")
    if not (args.policy or args.table or args.curves or args.suite or args.sensitivity):
        die("nothing to do: give --policy, --table, --suite, --sensitivity or --curves")
    if args.perturb:
        try:
            perturb_mod.parse(args.perturb)
        except ValueError as e:
            die(f"--perturb: {e}")
    if args.suite:
        cells = run_suite(args)
        if args.json and not (args.table or args.policy):
            episodes.write_json(args.json, cells)
    if args.sensitivity:
        if args.perturb:
            die("--sensitivity compares its own specs with the clean sim: give them there, not by --perturb")
        _check_boxes(args.boxes)
        specs = {"camera": CAMERA_SPECS, "sensor": SENSOR_SPECS}.get(args.sensitivity) or suite_specs(
            args.sensitivity, "--sensitivity")
        kinds = {perturb_mod.PERTURBATIONS[k][0] for sp in specs for k in perturb_mod.parse(sp)}
        if kinds not in ({"camera"}, {"sensor"}):
            die("--sensitivity: give camera specs or sensor specs, one kind per run "
                f"(these are {', '.join(sorted(kinds)) or 'no perturbation'})")
        sensor = kinds == {"sensor"}
        rows = (state_sensitivity if sensor else input_sensitivity)(args.boxes, args, specs)
        print(f"\n{args.episodes} expert episodes on {args.boxes}, seed {args.seed}, one frame in {SENSITIVITY_EVERY} "
              f"({rows[0]['frames'] if rows else 0} frames); " + (
                  "per state dim, the RMS change of the reading / the clean reading's spread (first row: the spread, "
                  "in the state's units)\n" if sensor else "trunk shift = median distance from the clean output / "
                  "median distance between clean frames\n"))
        print(sensitivity_table(rows))
        if args.json and not (args.table or args.policy or args.suite):
            episodes.write_json(args.json, rows)
    if args.curves:
        out = args.curves_out or os.path.join(
            args.curves if os.path.isdir(args.curves) else os.path.dirname(args.curves), "curves.png")
        try:
            print(f"curves: {plot_curves(args.curves, out)}")
        except (FileNotFoundError, ValueError) as e:
            die(f"--curves '{args.curves}': {e}")
    if args.table:
        for b in ("seen", "unseen"):
            _check_boxes(b)
        results = []
        for spec in args.table:
            if spec.endswith(".json") and os.path.isfile(spec):
                results += load_results(spec)
                continue
            keys, loaded = policy_obs_keys(spec, args.precision)
            seen = run_eval(spec, "seen", args, loaded, keys)
            unseen = run_eval(spec, "unseen", args, loaded, keys)
            label = {"bt": "BT", "bt-retry": "BT (retry lost grip)", "expert": "scripted expert"}.get(
                spec, os.path.basename(os.path.normpath(spec)))
            results.append((label + (" + TE" if args.temporal_ensemble else ""), seen, unseen))
            print_result(seen)
            print_result(unseen)
        counts = sorted({r["episodes"] for _, *rs in results for r in rs if r is not None})
        print(f"\n{'/'.join(map(str, counts))} episodes per set; ± = std over successful episodes; [95 % Wilson "
              f"interval]\n")
        if all(s is not None and u is not None for _, s, u in results):
            print(markdown_table(results))
        if len({seed_group(lab) for lab, *_ in results}) < len(results):
            print("\nacross seeds (names that differ only in -s<seed>):\n")
            print(seeds_table(results))
        if args.json:
            episodes.write_json(args.json, [dict(label=lab, seen=s, unseen=u) for lab, s, u in results])
    if args.policy:
        _check_boxes(args.boxes)
        keys, loaded = policy_obs_keys(args.policy, args.precision)
        res = run_eval(args.policy, args.boxes, args, loaded, keys)
        print_result(res)
        if args.json:
            episodes.write_json(args.json, res)
            print(f"json: {args.json}")
        if args.video:
            write_video(args.policy, args.boxes, args, args.video)
        if args.plot:
            plot_fig3(args.policy, args.boxes, args, args.plot)


if __name__ == "__main__":
    main()
