"""runs.py — a run directory that loses nothing: the checkpoint written as one unit, its recovery after a crash, the
RNG states it carries, and the stop signals (Ctrl-C, SIGTERM, SIGHUP) that save it.

train.py owns what a run does; this module owns how its state reaches the disk and comes back. A checkpoint is
checkpoint.pt (networks, optimizers, temperature, step, RNG states) plus online.npz, demo.npz and policy.pt;
`save_checkpoint` makes the rename of checkpoint.pt the one step that commits all four, `recover_checkpoint` finishes
or drops what a crash left. `stop_signals` turns the three signals into `Interrupted` (a KeyboardInterrupt) so that
each saves the run as Ctrl-C does; `one_step` keeps an env step, an update or a checkpoint whole.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import random
import re
import secrets
import signal
import threading

import numpy as np
import torch

import agents
from files import atomic_torch_save


# --------------------------------------------------------------------------------------------- RNG states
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


# --------------------------------------------------------------------------------------------- checkpoints
CHECKPOINT = "checkpoint.pt"
CHECKPOINT_PARTS = ("online.npz", "demo.npz", "policy.pt")   # written with checkpoint.pt, as one unit
_NEXT = re.compile(r"(?P<part>online\.npz|demo\.npz|policy\.pt)\.(?P<commit>s\d+-[0-9a-f]{8})\.next")


def _next_path(run_dir: str, part: str, commit: str) -> str:
    return os.path.join(run_dir, f"{part}.{commit}.next")


def save_checkpoint(run_dir: str, cfg, agent, online, demo, state: dict):
    """One unit: the buffers (npz) and policy.pt are first written, each atomically, as <part>.<commit>.next; then
    checkpoint.pt (networks, optimizers, RNG states, step; naming its commit and parts) atomically replaces the
    previous one: that rename commits the whole checkpoint; then each .next part is renamed over its part. A crash
    before the commit leaves the previous checkpoint whole (its parts untouched; resume drops the .next files), one
    after it leaves renames that resume finishes (recover_checkpoint)."""
    commit = f"s{state['step']}-{secrets.token_hex(4)}"
    payload = agents.policy_payload(cfg.agent, agent, cfg.symmetry, {"train_config": dataclasses.asdict(cfg)})
    parts = {"online.npz": online.save}
    if demo is not None:
        parts["demo.npz"] = demo.save
    parts["policy.pt"] = functools.partial(atomic_torch_save, payload)
    for part, write in parts.items():
        write(_next_path(run_dir, part, commit))
    ck = {"format": "suction-serl-checkpoint-v1", "config": dataclasses.asdict(cfg), "agent_state": agent.state_dict(),
          "policy": payload, "rng": rng_states(), "commit": commit, "parts": list(parts), **state}
    atomic_torch_save(ck, os.path.join(run_dir, CHECKPOINT))
    for part in parts:
        os.replace(_next_path(run_dir, part, commit), os.path.join(run_dir, part))


def recover_checkpoint(run_dir: str, ck: dict | None) -> list:
    """Make the run dir hold checkpoint `ck` (loaded from its checkpoint.pt; None: there is none) whole: finish the
    renames of its committed parts, delete the .next parts of writes that never committed and the temporary files
    of interrupted atomic writes. -> what it did (one line each). A checkpoint of the versions before commits
    (no "commit" key) is taken as it is."""
    commit = (ck or {}).get("commit")
    done = []
    for name in sorted(os.listdir(run_dir)):
        path, m = os.path.join(run_dir, name), _NEXT.fullmatch(name)
        if m and m["commit"] == commit:
            os.replace(path, os.path.join(run_dir, m["part"]))
            done.append(f"finished writing {m['part']} of the checkpoint at step {ck['step']}")
        elif m or (name.startswith(".") and name.endswith(".tmp")
                   and any(name.startswith(f".{p}") for p in CHECKPOINT_PARTS + (CHECKPOINT,))):
            os.remove(path)
            done.append(f"dropped {name} (a checkpoint write that did not finish)")
    missing = [p for p in (ck or {}).get("parts", ()) if not os.path.exists(os.path.join(run_dir, p))]
    if missing:
        raise FileNotFoundError(f"{run_dir}: the checkpoint at step {ck['step']} lacks {', '.join(missing)}")
    return done


# --------------------------------------------------------------------------------------------- stop signals
class Interrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM (timeout, a scheduler, docker stop) or SIGHUP (the terminal closed), so that each saves the
    run as Ctrl-C always has; exit status 128 + the signal's number (130, 143, 129)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
_stop = {"depth": 0, "pending": None, "fired": False}   # stop_signals' state: one handler per process


def _on_stop_signal(signum, frame):
    if _stop["fired"]:  # the run is stopping already (saving): let it finish
        return
    if _stop["depth"]:  # inside one_step(): stop when it ends
        _stop["pending"] = signum
        return
    _stop["fired"] = True
    raise Interrupted(signum)


@contextlib.contextmanager
def stop_signals():
    """While the block runs, SIGINT, SIGTERM and SIGHUP raise Interrupted (a KeyboardInterrupt) in the main thread,
    at once or, inside one_step(), when that step ends; later signals are ignored while the run saves. A signal
    ignored when the block starts (nohup's SIGHUP, a background job's SIGINT) stays ignored; the previous handlers
    come back afterwards. Elsewhere than the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    _stop.update(depth=0, pending=None, fired=False)
    try:
        for s, h in old.items():
            if h is not signal.SIG_IGN:
                signal.signal(s, _on_stop_signal)
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _stop.update(depth=0, pending=None, fired=False)


@contextlib.contextmanager
def one_step():
    """A piece of work a stop signal does not cut in two (an env step and its storing, a learner update and its
    count, a checkpoint): the signal takes effect when the block ends."""
    _stop["depth"] += 1
    try:
        yield
    finally:
        _stop["depth"] -= 1
    if not _stop["depth"] and _stop["pending"] is not None and not _stop["fired"]:
        signum, _stop["pending"], _stop["fired"] = _stop["pending"], None, True
        raise Interrupted(signum)


def exit_status(interrupt: BaseException) -> int:
    """128 + the signal's number (Ctrl-C / a bare KeyboardInterrupt: SIGINT, 130)."""
    return 128 + int(getattr(interrupt, "signum", signal.SIGINT))


def interrupt_name(interrupt: BaseException) -> str:
    return signal.Signals(getattr(interrupt, "signum", signal.SIGINT)).name
