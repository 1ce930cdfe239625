"""soak.py — a long run of everything a user does, counting what goes wrong (not part of CI; figures in docs/SOAK.md).

    python soak.py --episodes 1000 --train-cycles 5               # the target of issue 20 (about an hour on 2 cores)
    python soak.py --episodes 200 --train-cycles 2 --json soak.json

1. Episodes: `--episodes` sim episodes over every observation kind (state, rgb, depth, voxel) and every kind of
   policy (uniform random actions, the behaviour tree, the scripted expert, the shipped policies
   policies/rlpd-depth-frozen.pt and policies/drq-voxel.pt, in fp32), on the seen and unseen boxes, a quarter of them
   from a random start_offset; one env per observation kind, made anew every `--recreate-every` episodes (a create /
   close leak shows there). Counted: episodes, steps, successes per policy, exceptions (each caught, its first line
   kept), RSS just before and just after each time the envs are closed: growth = RSS at the end - RSS after the
   first `--recreate-every` episodes, both with the envs open (every combination has run by then: allocator, caches
   and the policies warm; RSS with the envs closed depends on whether glibc hands freed pages back, so it is only
   listed).
2. Train/resume cycles: `python train.py --recipe sac-state --steps S` in a fresh run dir under a temp folder,
   SIGKILLed `--kills` times, each followed by `--resume`: alternately the moment it rewrites its replay buffer
   (inside a checkpoint write: where issue 20 found duplicated transitions) and at a random moment 0.5-6 s after a
   checkpoint; then `--resume` to the end. Counted per cycle: the steps the final checkpoint says, the online
   transitions its replay buffer holds (lost = steps - transitions when > 0, duplicated = transitions - steps when
   > 0), progress.csv rows whose (kind, step) repeats, whether each in-checkpoint kill landed between the buffer and
   the checkpoint file, and every exit status. What a run dir holds is read defensively: a file this version cannot
   read is reported as unmeasured, never guessed.
Prints one summary (and --json writes it); the exit status is 1 when an exception, a lost or duplicated step or an
unexpected exit status was counted.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
KINDS = ("state", "rgb", "depth", "voxel")
# (observation kind, policy): every kind with random actions and the baselines, the shipped policies on their kind
COMBOS = (("state", "random"), ("state", "bt"), ("state", "expert"), ("rgb", "random"), ("rgb", "bt"),
          ("depth", "random"), ("depth", "expert"), ("depth", "policies/rlpd-depth-frozen.pt"),
          ("voxel", "random"), ("voxel", "bt"), ("voxel", "policies/drq-voxel.pt"))


def rss_mb() -> float:
    """This process's resident set size, MB (Linux /proc; else the peak from resource)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS")) / 1024
    except (OSError, StopIteration):
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class RandomPolicy:
    def __init__(self):
        self.rng = np.random.default_rng(0)

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        return self.rng.uniform(-1, 1, 7).astype(np.float32)


def soak_episodes(n: int, recreate_every: int, seed: int, log) -> dict:
    """Part 1 (see the module docstring)."""
    import agents
    import env as env_mod
    import episodes
    from behavior_tree import BehaviorTree, ScriptedExpert
    loaded = {spec: agents.load_policy(os.path.join(HERE, spec), precision="fp32")   # as docs/SOAK.md measured
              for _, spec in COMBOS if spec.endswith(".pt")}
    envs: dict = {}
    made = {"count": 0}

    def get_env(kind: str, boxes: str):
        key = (kind, boxes)
        if key not in envs:
            envs[key] = env_mod.BoxPickEnv(obs=("state", kind) if kind != "state" else ("state",), boxes=boxes,
                                           seed=seed)
            made["count"] += 1
        return envs[key]

    rng = np.random.default_rng(seed)
    stats = {"episodes": 0, "steps": 0, "exceptions": 0, "exception_lines": [], "by_policy": {}, "envs_made": 0,
             "rss_open_mb": [], "rss_closed_mb": []}
    t0 = time.time()
    for i in range(n):
        kind, spec = COMBOS[i % len(COMBOS)]
        boxes = ("seen", "unseen")[(i // len(COMBOS)) % 2]
        try:
            e = get_env(kind, boxes)
            if spec == "random":
                pol = RandomPolicy()
            elif spec == "bt":
                pol = BehaviorTree(seed + i)
            elif spec == "expert":
                pol = ScriptedExpert(e, seed + i)
            else:
                pol = loaded[spec]
            opts = {"box_index": int(rng.integers(e.n_boxes))}
            if rng.random() < 0.25:
                opts["start_offset"] = np.concatenate([rng.uniform(-0.01, 0.01, 3), rng.uniform(-0.1, 0.1, 3)])
            ep = episodes.rollout(pol, e, seed=seed + i, options=opts)
            row = stats["by_policy"].setdefault(f"{kind}/{os.path.basename(spec)}", [0, 0])
            row[0] += 1
            row[1] += int(ep["success"])
            stats["episodes"] += 1
            stats["steps"] += ep["steps"]
        except Exception as x:  # counted, the soak goes on
            stats["exceptions"] += 1
            stats["exception_lines"].append(f"episode {i} {kind}/{spec}: {type(x).__name__}: {x}".splitlines()[0])
            log(traceback.format_exc())
        if recreate_every and (i + 1) % recreate_every == 0:
            stats["rss_open_mb"].append(round(rss_mb(), 1))      # every env open
            for e in envs.values():
                e.close()
            envs.clear()
            stats["rss_closed_mb"].append(round(rss_mb(), 1))    # none open (glibc may or may not give pages back)
        if (i + 1) % 50 == 0:
            log(f"soak: {i + 1}/{n} episodes, {stats['exceptions']} exceptions, RSS {rss_mb():.1f} MB, "
                f"{time.time() - t0:.0f} s")
    # with every env of the last stretch open (none open when the last stretch just ended: its open sample)
    stats["rss_end_mb"] = round(rss_mb(), 1) if envs or not stats["rss_open_mb"] else stats["rss_open_mb"][-1]
    for e in envs.values():
        e.close()
    envs.clear()
    stats["envs_made"] = made["count"]
    samples = stats["rss_open_mb"]
    stats["rss_warm_mb"] = samples[0] if samples else float("nan")     # after the first `recreate_every` episodes
    stats["rss_growth_mb"] = round(stats["rss_end_mb"] - stats["rss_warm_mb"], 1)
    stats["wall_s"] = round(time.time() - t0, 1)
    return stats


# ------------------------------------------------------------------------------------------- train / resume / kill
def _run_dir_steps(run_dir: str) -> dict:
    """What the run dir says: checkpoint step, online transitions, repeated progress.csv rows (None: unmeasured)."""
    out = {"checkpoint_step": None, "online_transitions": None, "progress_repeats": None, "notes": []}
    ck = os.path.join(run_dir, "checkpoint.pt")
    try:
        import torch
        d = torch.load(ck, map_location="cpu", weights_only=False)
        step = d.get("step", d.get("state", {}).get("step") if isinstance(d.get("state"), dict) else None)
        out["checkpoint_step"] = int(step) if step is not None else None
    except Exception as x:
        out["notes"].append(f"checkpoint.pt unreadable here: {type(x).__name__}: {x}".splitlines()[0])
    online = os.path.join(run_dir, "online.npz")
    try:
        with np.load(online) as z:
            out["online_transitions"] = int(z["valid"].sum())
    except Exception as x:
        out["notes"].append(f"online.npz unreadable here: {type(x).__name__}: {x}".splitlines()[0])
    prog = os.path.join(run_dir, "progress.csv")
    try:
        with open(prog, newline="") as f:
            rows = list(csv.DictReader(f))
        keys = [(r.get("kind", ""), r.get("step", "")) for r in rows]
        out["progress_repeats"] = len(keys) - len(set(keys))
    except Exception as x:
        out["notes"].append(f"progress.csv unreadable here: {type(x).__name__}: {x}".splitlines()[0])
    return out


def _train(args: list, cwd: str, kill_after, timeout: float, log) -> tuple[int, float]:
    """Run train.py with args in cwd; SIGKILL it kill_after s after its first checkpoint appeared, or with
    kill_after "in-checkpoint" the moment it rewrites its replay buffer (online.npz), i.e. inside a checkpoint
    write; None: to the end. -> (exit status, wall s)."""
    cmd = [sys.executable, os.path.join(HERE, "train.py"), *args]
    t0 = time.time()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(os.path.join(cwd, "train.log"), "a") as out:
        out.write(f"\n$ {' '.join(cmd)}\n")
        out.flush()
        p = subprocess.Popen(cmd, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, env=env)
        run_dir = os.path.join(cwd, "runs", args[args.index("--run-name") + 1]) if "--run-name" in args else \
            args[args.index("--resume") + 1]
        ck, buf = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "online.npz")
        mtime = lambda f: os.path.getmtime(f) if os.path.exists(f) else 0.0
        seen_ck, buf0 = None, mtime(buf)
        while p.poll() is None:
            if time.time() - t0 > timeout:
                p.kill()
                log(f"soak: train.py ran past {timeout:.0f} s, killed")
                break
            if kill_after == "in-checkpoint":
                if mtime(buf) != buf0:
                    p.send_signal(signal.SIGKILL)
                    break
            elif kill_after is not None:
                if seen_ck is None and mtime(ck) >= t0:
                    seen_ck = time.time()
                if seen_ck is not None and time.time() - seen_ck >= kill_after:
                    p.send_signal(signal.SIGKILL)
                    break
            time.sleep(0.002 if kill_after == "in-checkpoint" else 0.05)
        rc = p.wait()
    return rc, time.time() - t0


def soak_train(cycles: int, steps: int, kills: int, checkpoint_every: int, seed: int, log) -> dict:
    """Part 2 (see the module docstring)."""
    work = tempfile.mkdtemp(prefix="soak-train-")
    res = {"cycles": [], "workdir": work, "lost": 0, "duplicated": 0, "progress_repeats": 0, "unexpected_rc": 0,
           "unmeasured": 0}
    rnd = random.Random(seed)
    for c in range(cycles):
        name = f"soak-{seed}-{c}"
        base = ["--recipe", "sac-state", "--steps", str(steps), "--seed", str(seed + c), "--run-name", name,
                "--checkpoint-every", str(checkpoint_every), "--eval-every", "0", "--final-eval-episodes", "0",
                "--no-progress"]
        run_dir = os.path.join(work, "runs", name)
        rcs, walls, between = [], [], []
        # kill k: alternately inside a checkpoint write and at a random moment after one; then one run to the end
        plan = [("in-checkpoint" if k % 2 == 0 else rnd.uniform(0.5, 6.0)) for k in range(kills)] + [None]
        for k, kill in enumerate(plan):
            args = base if k == 0 else ["--resume", run_dir, "--no-progress"]
            rc, w = _train(args, work, kill, 900, log)
            rcs.append(rc)
            walls.append(w)
            if kill == "in-checkpoint" and rc == -signal.SIGKILL:   # did it land between buffer and checkpoint?
                ck, buf = (os.path.join(run_dir, f) for f in ("checkpoint.pt", "online.npz"))
                between.append(os.path.exists(ck) and os.path.getmtime(ck) < os.path.getmtime(buf))
            if rc != -signal.SIGKILL:   # 0: the run is done (maybe before a planned kill); else: unexpected
                break
        m = _run_dir_steps(run_dir)
        row = {"run_dir": run_dir, "kills": [k if isinstance(k, str) or k is None else f"{k:.1f}s" for k in plan],
               "exit_statuses": rcs, "kills_between_buffer_and_checkpoint": between,
               "wall_s": [round(x, 1) for x in walls], **m}
        res["unexpected_rc"] += int(rcs[-1] != 0 or any(rc not in (0, -signal.SIGKILL) for rc in rcs))
        if m["checkpoint_step"] is None or m["online_transitions"] is None:
            res["unmeasured"] += 1
        else:
            diff = m["online_transitions"] - m["checkpoint_step"]
            row["lost"], row["duplicated"] = max(0, -diff), max(0, diff)
            res["lost"] += row["lost"]
            res["duplicated"] += row["duplicated"]
        res["progress_repeats"] += m["progress_repeats"] or 0
        res["cycles"].append(row)
        log(f"soak: train cycle {c}: exits {rcs}, {m}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="soak.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200, help="sim episodes (issue 20's target: 1000)")
    ap.add_argument("--recreate-every", type=int, default=100, help="close and make the envs anew every N episodes")
    ap.add_argument("--train-cycles", type=int, default=2, help="train/kill/resume cycles (0: none)")
    ap.add_argument("--train-steps", type=int, default=1500, help="env steps of each training run")
    ap.add_argument("--kills", type=int, default=2, help="SIGKILLs per training run (each followed by --resume)")
    ap.add_argument("--checkpoint-every", type=int, default=250, help="the training runs' checkpoint interval")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="", help="write the summary to this JSON file")
    a = ap.parse_args(argv)
    if a.episodes < 0 or a.train_cycles < 0 or a.kills < 0 or a.train_steps < 1 or a.checkpoint_every < 1:
        ap.error("counts must be >= 0 (--train-steps, --checkpoint-every >= 1)")
    import torch
    torch.set_num_threads(1)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                            text=True).stdout.strip()
    summary = {"command": " ".join(["python", "soak.py", *(argv if argv is not None else sys.argv[1:])]),
               "commit": commit, "cpu": __import__("fast").cpu_name()}
    if a.episodes:
        summary["episodes"] = soak_episodes(a.episodes, a.recreate_every, a.seed, log)
    if a.train_cycles:
        summary["train"] = soak_train(a.train_cycles, a.train_steps, a.kills, a.checkpoint_every, a.seed, log)
    print(json.dumps(summary))
    if "episodes" in summary:
        s = summary["episodes"]
        print(f"episodes {s['episodes']} ({s['steps']} steps, {s['wall_s']:.0f} s), exceptions {s['exceptions']}, "
              f"RSS {s['rss_warm_mb']} -> {s['rss_end_mb']} MB (growth {s['rss_growth_mb']} MB), envs made "
              f"{s['envs_made']}")
    if "train" in summary:
        t = summary["train"]
        print(f"train cycles {len(t['cycles'])}: lost {t['lost']}, duplicated {t['duplicated']} transitions, "
              f"repeated progress rows {t['progress_repeats']}, unexpected exits {t['unexpected_rc']}, "
              f"unmeasured {t['unmeasured']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(summary, f, indent=1)
    ep, tr = summary.get("episodes", {}), summary.get("train", {})
    bad = ep.get("exceptions", 0) + tr.get("lost", 0) + tr.get("duplicated", 0) + tr.get("unexpected_rc", 0)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
