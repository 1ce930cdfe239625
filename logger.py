"""logger.py — what a training run shows and writes as it goes: progress.csv (one row per event) + TensorBoard
scalars, the run's one progress bar, and the learning curve.

`Logger(run_dir).log(row)` appends a row (train episode, evaluation, warm start, final evaluation: the `kind`
column; `actor`, `policy_version`: who played a train episode and with which weights, train.py --actors;
`interventions`, `intervention_steps`: its takeovers and the steps they drove, --intervene) and writes every
numeric value as the TensorBoard scalar `<kind>/<name>`. `plot_curves(path)` draws any progress.csv: success and
return first (training rows as lines, evaluations as dots, the final evaluation as a star), then the other numeric
columns. `python train.py --plot RUN_DIR` and `python evaluate.py --curves RUN_DIR` both call it; `plot_compare`
puts several runs side by side. `RunProgress` is one tqdm bar over a whole run, its unit an estimate of the work
(`run_progress`: estimated ms of demos, warm start, steps and evaluations, `work_costs` x `planned_work`), so that
its ETA is the whole run's.
Imports nothing of the project but backend.py's constants and files.py.
"""
from __future__ import annotations

import csv
import os

import numpy as np
from tqdm import tqdm

import backend
from files import atomic_write


class Logger:
    """progress.csv (one row per event, fixed columns) + TensorBoard scalars."""
    FIELDS = ["step", "episode", "kind", "return", "success", "success_rate_20", "ep_steps", "sps", "updates",
              "critic_loss", "actor_loss", "q", "alpha", "entropy", "eval_success_rate", "eval_return_mean",
              "eval_time_mean", "wall_s", "actor", "policy_version", "interventions", "intervention_steps"]

    def __init__(self, run_dir: str, purge_step: int | None = None):
        """purge_step: a resumed run's first step after its checkpoint: TensorBoard hides the events of that step and
        later ones that the stopped run wrote (progress.csv: trim_progress)."""
        from torch.utils.tensorboard import SummaryWriter  # tensorboard's import takes seconds: only when logging
        self.path = os.path.join(run_dir, "progress.csv")
        new = not os.path.exists(self.path)
        fields = self.FIELDS
        if not new:  # a resumed run keeps its file's columns (one written before a column existed lacks it)
            with open(self.path, newline="") as f:
                fields = next(csv.reader(f), None) or self.FIELDS
        self.f = open(self.path, "a", newline="")
        self.w = csv.DictWriter(self.f, fields, extrasaction="ignore")
        if new:
            self.w.writeheader()
        self.tb = SummaryWriter(run_dir, purge_step=purge_step)

    def log(self, row: dict):
        self.w.writerow(row)
        self.f.flush()
        for k, v in row.items():
            if k not in ("step", "kind", "episode") and isinstance(v, (int, float)) and v == v:
                self.tb.add_scalar(f"{row.get('kind', 'train')}/{k}", v, row["step"])

    def close(self):
        self.f.close()
        self.tb.close()


def trim_progress(run_dir: str, from_step: int) -> int:
    """Drop the rows of run_dir/progress.csv whose step is >= from_step (a resumed run's: logged after its
    checkpoint, they would be logged again), atomically. -> how many were dropped (no file: 0)."""
    path = os.path.join(run_dir, "progress.csv")
    if not os.path.exists(path):
        return 0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return 0
    col = rows[0].index("step") if "step" in rows[0] else 0
    keep = [r for r in rows[1:] if len(r) == len(rows[0]) and _num(r[col]) < from_step]  # a torn line goes too

    def write(f):
        csv.writer(f).writerows([rows[0]] + keep)
    if len(keep) < len(rows) - 1:
        atomic_write(path, write, mode="w")
    return len(rows) - 1 - len(keep)


# --------------------------------------------------------------------------------------------- progress bar
BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}"  # no counts: the unit is estimated


class RunProgress:
    """One tqdm bar for a run made of kinds of work (`costs`: {unit: estimated cost of one}); `total` and `done`
    in the same cost. `add(unit, n)` counts n units done; `phase` names what runs now; `evaluation(n)` gives a
    `record` hook for episodes.evaluate that counts each env step (an episode counts `episode_steps`, its budget,
    however long it ran: call .done() after the evaluation)."""

    def __init__(self, costs: dict, total: float, done: float, name: str, enabled: bool = True,
                 episode_steps: int = 100):
        self.cost, self.name, self.episode_steps = costs, name, episode_steps
        # smoothing=0: the ETA from the average rate since the start (the phases' rates differ from the estimate)
        self.bar = tqdm(total=total, initial=min(done, total), desc=name, disable=not enabled, dynamic_ncols=True,
                        bar_format=BAR_FORMAT, smoothing=0)

    def phase(self, what: str):
        self.bar.set_description_str(f"{self.name}: {what}")
        self.bar.set_postfix_str("")

    def add(self, unit: str, n: float = 1):
        self.bar.update(self.cost[unit] * n)

    def evaluation(self, n_episodes: int, unit: str = "eval_step") -> _EvalSteps:
        return _EvalSteps(self, unit, n_episodes * self.episode_steps)

    def write(self, text: str):
        self.bar.write(text)

    def close(self):
        self.bar.close()


class _EvalSteps:
    """episodes.evaluate's `record` hook: one `unit` per env step, then .done() counts the rest of the budget."""

    def __init__(self, progress: RunProgress, unit: str, budget: int):
        self.progress, self.unit, self.budget, self.steps = progress, unit, budget, 0

    def __call__(self, episode, t, obs, action, reward, info):
        if t > 0 and self.steps < self.budget:
            self.steps += 1
            self.progress.add(self.unit)

    def done(self):
        self.progress.add(self.unit, self.budget - self.steps)


# --------------------------------------------------------------------------------------------- learning curve
X_COLUMNS = ("step", "env_steps", "env_step", "steps", "global_step")     # the x axis: the first of these present
PANELS = {  # panel title -> its columns (label, matplotlib style); the columns of neither panel get one each
    "success rate": [("success_rate_20", "train (last 20 episodes)", "-"), ("success", "success", "-"),
                     ("eval_success_rate", "evaluation (deterministic)", "o-")],
    "return": [("return", "train episode return", "."), ("episode_return", "episode return", "-"),
               ("eval_return_mean", "evaluation mean return", "o-")],
}
OTHER_FIRST = ("critic_loss", "actor_loss", "q", "alpha", "entropy", "eval_time_mean", "ep_steps", "sps",
               "intervention_steps", "interventions", "policy_version")
NOT_PLOTTED = ("episode", "wall_s", "updates", "actor")
MAX_PANELS = 12


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def read_progress(path: str) -> list[dict]:
    """The rows of a progress.csv (path: the file or its run dir); FileNotFoundError / ValueError in one line."""
    csv_path = os.path.join(path, "progress.csv") if os.path.isdir(path) else path
    if not os.path.exists(csv_path):
        raise FileNotFoundError(f"{path}: no progress.csv")
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{csv_path}: no rows")
    return rows


def plot_curves(path: str, out: str, baseline: float | None = None) -> str:
    """progress.csv (of a run dir, or the file) -> PNG `out`: success rate and return against the step, then one
    panel per other numeric column (at most MAX_PANELS). `baseline`: a success rate drawn as a dashed line (e.g.
    the behaviour tree's). Each column is drawn on the rows where it has a value. -> out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = read_progress(path)
    cols = {k: np.array([_num(r.get(k)) for r in rows]) for k in rows[0]}
    cols = {k: v for k, v in cols.items() if np.isfinite(v).any()}
    xk = next((k for k in X_COLUMNS if k in cols), None)
    x = cols.pop(xk) if xk else np.arange(len(rows), dtype=float)
    panels = {t: [c for c in cs if c[0] in cols] for t, cs in PANELS.items()}
    panels = {t: cs for t, cs in panels.items() if cs}
    in_panels = {c[0] for cs in panels.values() for c in cs}
    rest = [k for k in OTHER_FIRST if k in cols] + [k for k in cols if k not in OTHER_FIRST]
    for k in rest:
        if k not in in_panels and k not in NOT_PLOTTED and len(panels) < MAX_PANELS:
            panels[k] = [(k, None, "-")]
    if not panels:
        raise ValueError(f"{path}: progress.csv has no numeric columns")
    nc = min(3, len(panels))
    nr = (len(panels) + nc - 1) // nc
    fig, axs = plt.subplots(nr, nc, figsize=(4.5 * nc, 3.4 * nr), squeeze=False)
    final = np.array([r.get("kind") == "final_eval" for r in rows])
    for ax, (title, cs) in zip(axs.flat, panels.items()):
        for k, label, style in cs:
            m = np.isfinite(cols[k])
            ax.plot(x[m], cols[k][m], style, lw=1.2, ms=3 if style == "." else 4, label=label)
        if title == "success rate":
            m = final & np.isfinite(cols.get("eval_success_rate", np.full(len(rows), np.nan)))
            if m.any():
                ax.plot(x[m][-1:], cols["eval_success_rate"][m][-1:], "r*", ms=14, label="final evaluation")
            if baseline is not None:
                ax.axhline(baseline, color="k", ls="--", label=f"baseline ({100 * baseline:.1f} %)")
            ax.set_ylim(-0.02, 1.02)
        if any(label for _, label, _ in cs) or (title == "success rate" and baseline is not None):
            ax.legend(fontsize=8)
        ax.set_title(title)
        ax.set_xlabel(xk or "row")
        ax.grid(alpha=0.3)
    for ax in list(axs.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"training progress: {os.path.normpath(path)}")
    fig.tight_layout()
    atomic_write(out, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return out


def plot_compare(paths: list, out: str, labels: list | None = None) -> str:
    """Several runs' progress.csv in one PNG: the evaluations' success rate, the training episodes' last-20 success
    and the intervened steps per training episode (train.py --intervene), against the env step. -> out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(1, 3, figsize=(13.5, 3.4))
    for i, path in enumerate(paths):
        rows = read_progress(path)
        label = labels[i] if labels else os.path.basename(os.path.normpath(path))
        ev = [r for r in rows if r.get("kind") in ("eval", "final_eval")]
        tr = [r for r in rows if r.get("kind") == "train"]
        line, = axs[0].plot([_num(r["step"]) for r in ev], [_num(r["eval_success_rate"]) for r in ev], "o-",
                            label=label, ms=3)
        axs[1].plot([_num(r["step"]) for r in tr], [_num(r["success_rate_20"]) for r in tr], "-",
                    color=line.get_color())
        axs[2].plot([_num(r["step"]) for r in tr], [_num(r.get("intervention_steps")) for r in tr], ".",
                    color=line.get_color(), ms=3)
    for ax, title in zip(axs, ("evaluation success (deterministic)", "train success (last 20 episodes)",
                               "intervened steps per train episode")):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axs[0].set_ylim(-0.02, 1.02)
    axs[1].set_ylim(-0.02, 1.02)
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    atomic_write(out, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------- one progress bar
# The bar's unit is an estimated millisecond of one core, so that one bar's ETA covers the whole run. The costs
# are rough (bench.py rows and a `cpu` run, 1 thread on the 2-core machine); only their ratios matter, tqdm's
# measured rate sets the pace.
ENV_STEP_MS = {"state": 3.0, "rgb": 12.0, "depth": 15.0, "voxel": 10.0}  # env step + B=1 policy inference
CRITIC_UPDATE_MS = {"state": 50.0, "frozen": 100.0, "cached": 170.0, "conv": 2500.0}  # at batch 128, in a run
WARM_STEP_SHARE = {"state": 0.15, "frozen": 0.15, "cached": 0.15, "conv": 0.5}  # warm-start step / critic update
EXPERT_EPISODE_STEPS = 40  # a scripted-expert demo's length, about


def work_costs(cfg, acfg) -> dict:
    """Estimated ms of one core per unit of work of a run (cfg: its train.TrainConfig, acfg: its agents.AgentConfig):
    a demo episode, a warm-start step, a training step (env step + its learner steps; agent bc: a gradient step) and
    an evaluation env step."""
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


def planned_work(cfg, state: dict | None = None) -> dict:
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


def run_progress(cfg, acfg, run_dir: str, state: dict | None = None) -> RunProgress:
    """The run's one progress bar (logger.RunProgress) over planned_work, weighted by work_costs; `state`: what a
    resumed run has done already."""
    costs = work_costs(cfg, acfg)
    total = sum(costs[k] * n for k, n in planned_work(cfg).items())
    done = sum(costs[k] * n for k, n in planned_work(cfg, state).items()) if state else 0.0
    return RunProgress(costs, total, done, os.path.basename(run_dir), cfg.progress, backend.MAX_STEPS)
