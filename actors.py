"""actors.py — the asynchronous actor (train.py --async, bench.py's async row): env + policy in their own process.

Owns: the actor loop (`run_actor`), the policy weights shared from the learner (`shared_policy_weights`,
`push_policy_weights`: shared memory, versioned, under a lock) and what crosses the queue (`pack_for_queue`,
`store_actor_transition`), and the learner's loop over that one actor process (`learn`, which train.train_async
runs; fleet.learn is its N-actor twin on Ray).
"""
from __future__ import annotations

import dataclasses
import queue
import time

import numpy as np
import torch
import torch.multiprocessing as tmp

import fast
from agents import AgentConfig, LoadedPolicy, agent_env
from backend import ACTION_DIM, VOXEL_SHAPE
from env import BoxPickEnv
from runs import one_step


def _policy_weights(agent) -> dict:
    """The encoder + actor state dicts in one: "encoder.<name>" and "actor.<name>" -> tensor."""
    sd = {f"encoder.{k}": v for k, v in agent.encoder.state_dict().items()}
    sd.update({f"actor.{k}": v for k, v in agent.actor.state_dict().items()})
    return sd


def shared_policy_weights(agent) -> dict:
    """Encoder + actor weights copied into shared memory (the learner writes, the actor process reads)."""
    return {k: v.detach().cpu().clone().share_memory_() for k, v in _policy_weights(agent).items()}


def push_policy_weights(agent, shared: dict, version, lock):
    """Learner side: copy the current encoder + actor weights into the shared tensors, bump the version."""
    with lock, torch.no_grad():
        for k, v in _policy_weights(agent).items():
            shared[k].copy_(v)
        version.value += 1


def pack_for_queue(obs: dict) -> dict:
    """An observation as the actor sends it: the voxel grid bit-packed (100 KB -> 12.5 KB of pickling per step)."""
    return {k: (np.packbits(v.reshape(-1)) if k == "voxel" else v) for k, v in obs.items()}


def unpack_from_queue(obs: dict | None) -> dict | None:
    """Inverse of pack_for_queue (None passes through: the actor sends an episode's first obs only once)."""
    if obs is None:
        return None
    return {k: (np.unpackbits(v, count=int(np.prod(VOXEL_SHAPE))).reshape(VOXEL_SHAPE) if k == "voxel" else v)
            for k, v in obs.items()}


def store_actor_transition(buffer, msg: tuple) -> tuple[float, dict | None]:
    """The learner's side of run_actor's protocol: one ("transition", ...) message into `buffer` (unpacked).
    Returns (reward, episode summary or None)."""
    _, o, a, r, o2, term, trunc, summ = msg
    buffer.add(unpack_from_queue(o), a, r, unpack_from_queue(o2), term, trunc)
    return r, summ


def run_actor(env_kwargs: dict, symmetry: bool, agent_cfg: dict, shared: dict, version, lock, queue, stop,
              seed: int, episode0: int = 0, max_steps: int | None = None, random_steps: int = 0):
    """Actor process: runs episodes with the latest shared weights (stochastic actions) and sends
    ("transition", obs | None, action, reward, next_obs, terminated, truncated, info_summary) through `queue`
    (obs only at an episode's first step, observations packed by pack_for_queue);
    ("rate", env steps/s, step overruns so far) every 50 steps (overruns: paced backends, i.e. the real robot or the
    sim with realtime=True, count the steps that missed their 10 Hz beat); ("done",) on exit. Stops on `stop` or
    after max_steps."""
    torch.set_num_threads(1)  # one core for env + B=1 inference; the learner has the other
    fast.reuse_freed_memory()
    cfg = AgentConfig.from_dict(agent_cfg)
    e = agent_env(BoxPickEnv(**env_kwargs), cfg.ft_filter, symmetry, seed)   # the env as the learner's agent sees it

    def split(prefix: str) -> dict:  # the shared tensors of one net, under their own names
        return {k[len(prefix):]: v for k, v in shared.items() if k.startswith(prefix)}
    with lock:
        pol = LoadedPolicy("async", cfg, split("encoder."), split("actor."), False, "cpu", ft_filter=False)
    pol.deterministic = False
    seen_version, rng, steps, episode = version.value, np.random.default_rng(seed), 0, episode0
    n_boxes = e.unwrapped.n_boxes
    t_rate = time.perf_counter()
    try:
        while not stop.is_set() and (max_steps is None or steps < max_steps):
            obs, _ = e.reset(seed=seed * 100_000 + episode, options={"box_index": episode % n_boxes})
            done, first = False, True
            while not done and not stop.is_set() and (max_steps is None or steps < max_steps):
                if version.value != seen_version:
                    with lock:
                        seen_version = version.value
                        pol.load_weights(split("encoder."), split("actor."))
                a = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32) if steps < random_steps else pol.act(obs)
                nxt, r, term, trunc, info = e.step(a)
                done = bool(term or trunc)
                # each observation crosses the queue once (obs only at an episode's start: ReplayBuffer.add reads it
                # only then), voxels bit-packed
                queue.put(("transition", pack_for_queue(obs) if first else None, a, float(r), pack_for_queue(nxt),
                           bool(term), bool(trunc), {"success": bool(info.get("success", False))} if done else None))
                obs, steps, first = nxt, steps + 1, False
                if steps % 50 == 0:
                    now = time.perf_counter()
                    queue.put(("rate", 50 / (now - t_rate), int(getattr(e.unwrapped.backend, "step_overruns", 0))))
                    t_rate = now
            episode += 1
    finally:
        queue.put(("done",))
        e.close()


def actor_messages(q, wait_s: float = 0.0):
    """What the actor process has sent so far, in order; the first message may take up to `wait_s` seconds (the
    learner waits when it has nothing to learn from yet)."""
    while True:
        try:
            msg = q.get(timeout=wait_s) if wait_s > 0 else q.get_nowait()
        except queue.Empty:
            return
        wait_s = 0.0
        yield msg


def learn(cfg, agent, online, demo, sampler, state, progress, env_kwargs: dict, on_episode, on_checkpoint
          ) -> BaseException | None:
    """The learner loop over one actor process (run_actor, spawned here) until cfg.steps transitions are stored: the
    learner runs as fast as it can (one learner step = cfg.utd critic updates + 1 actor update) and pushes the encoder
    + actor weights every cfg.weights_every learner steps, as in the reference's agentlace split.
    on_episode(ep_return, ep_len, success, actor_sps, metrics) logs an episode; on_checkpoint() saves. -> the
    KeyboardInterrupt that stopped it (Ctrl-C, SIGTERM, SIGHUP) or None; the actor has exited either way."""
    ctx = tmp.get_context("spawn")
    q, stop, lock = ctx.Queue(maxsize=256), ctx.Event(), ctx.Lock()
    version = ctx.Value("i", 0)
    shared = shared_policy_weights(agent)
    actor = ctx.Process(target=run_actor, daemon=True,
                        args=(env_kwargs, cfg.symmetry, dataclasses.asdict(agent.cfg), shared, version, lock, q, stop,
                              cfg.seed, state["episode"], cfg.steps - state["step"],
                              max(0, cfg.random_steps - state["step"])))
    ep_ret, ep_len, m, actor_sps, learner_steps, overruns = 0.0, 0, {}, float("nan"), 0, 0
    interrupted, actor_done = None, False
    try:
        actor.start()
        while state["step"] < cfg.steps and not actor_done:
            for msg in actor_messages(q, 0.0 if sampler.ready(cfg.training_starts) else 0.5):
                if msg[0] == "done":
                    actor_done = True
                    break
                if msg[0] == "rate":
                    actor_sps = msg[1]
                    if msg[2] > overruns:  # a paced backend (the robot) missed its 10 Hz beat
                        overruns = msg[2]
                        progress.write(f"train.py: the actor missed its 10 Hz step period {overruns} time(s) so far")
                    continue
                with one_step():  # a stop signal waits for the transition to be stored and counted
                    r, summ = store_actor_transition(online, msg)
                    state["step"] += 1
                ep_ret, ep_len = ep_ret + r, ep_len + 1
                progress.add("step")
                if summ is not None:
                    on_episode(ep_ret, ep_len, summ["success"], actor_sps, m)
                    ep_ret, ep_len = 0.0, 0
                if state["step"] % cfg.checkpoint_every == 0:
                    with one_step():
                        on_checkpoint()
            if sampler.ready(cfg.training_starts):
                with one_step():
                    m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                learner_steps += 1
                if learner_steps % cfg.weights_every == 0:
                    push_policy_weights(agent, shared, version, lock)
    except KeyboardInterrupt as e:
        interrupted = e
    finally:
        stop.set()
        try:  # let the actor exit cleanly: drain so its last put() does not block
            while actor.is_alive():
                try:
                    q.get(timeout=0.2)
                except queue.Empty:
                    pass
                actor.join(timeout=0.1)
        except KeyboardInterrupt:
            actor.terminate()
    online.end_episode()
    return interrupted
