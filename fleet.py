"""fleet.py — many env actors and one learner on Ray core (`train.py --actors N`): the robot PC or sim boxes apart
from the GPU box.

Owns: Ray's start (`init_ray`: embedded and bound to loopback without an address, or joining a cluster), the env
actor (`EnvActor`, a Ray actor of one CPU: env + a copy of the policy + the symmetry wrapper where asked + an
intervener, interventions.py), the learner's side (`Fleet`: placement, weights through the object store, whole
episodes only, restarts, deadlines) and the learner loop over it (`learn`, called by train.py, which owns setup,
logging and checkpoints and passes them in).

Protocol. The learner keeps two `collect(CHUNK steps)` calls in flight per actor (the actor never idles between
them). A chunk's transitions carry (actor, episode index, policy version, intervened); the learner holds an
episode's steps until its last one arrives and only then stores it (interventions.EpisodeStore), so an actor that
dies mid-episode (kill -9) leaves nothing of that episode in the buffers: Ray restarts it (max_restarts), the
learner logs the restart, drops the partial episode and the new incarnation goes on with the actor's next episode.
Actor i of N plays episodes e = episode0 + i + k N (k = 0, 1, ...) with env seed seed * 100000 + e and box e %
n_boxes: its own seed stream and its own start in the box cycle, no two actors play the same episode, and N = 1 is
train.py --async's sequence. Weights go out with ray.put every `weights_every` learner steps (version + 1); an
actor loads a new version at its next chunk. No chunk from an actor for `actor_timeout` seconds (before its first
chunk, after a start or restart: at least STARTUP_S) -> ActorSilent, one line naming it. A fault inside an actor
closes its env first (the real backend: the arm stops) and is then raised (Ray restarts the actor).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
import ray
import torch
from ray._private import ray_constants

import fast
from actors import _policy_weights, pack_for_queue, unpack_from_queue
from agents import AgentConfig, LoadedPolicy, agent_env
from backend import ACTION_DIM
from env import BoxPickEnv
from interventions import EpisodeStore, make_intervener
from runs import one_step

CHUNK = 10              # env steps per collect call (1 s of the robot at 10 Hz)
IN_FLIGHT = 2           # collect calls queued per actor
MAX_RESTARTS = 3        # Ray restarts a dead actor this many times, then the run stops with one line
STARTUP_S = 120.0       # s an actor may take to send its first chunk (imports, env, the robot's connect)
PROJECT_DIR = os.path.dirname(os.path.abspath(__file__))


class ActorSilent(RuntimeError):
    """No transitions from an actor within the deadline (a hung driver, a stopped process, a lost node)."""


class ActorGone(RuntimeError):
    """An actor died more often than MAX_RESTARTS."""


def init_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Start Ray if it is not running: without `address` an embedded instance bound to loopback only (no dashboard,
    nothing listening beyond 127.0.0.1), else join the cluster at HOST:PORT. -> whether this call started it (the
    caller then shuts it down). Workers import the project from PROJECT_DIR (the same checkout path on every node)."""
    if ray.is_initialized():
        return False
    env = {"env_vars": {"PYTHONPATH": PROJECT_DIR, "OMP_NUM_THREADS": "1"}}
    if address:
        ray.init(address=address, runtime_env=env, log_to_driver=False)
    else:
        # Ray's local-only switch: off, the GCS, raylets and workers bind 127.0.0.1 and nothing else. Ray reads it
        # once, at `import ray`, into ray_constants: set it there for this process and in the environment that the
        # processes Ray starts inherit (a test checks every listening socket)
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=num_cpus,
                 runtime_env=env, log_to_driver=False, configure_logging=False)
    return True


def shutdown_ray():
    ray.shutdown()


def parse_resources(text: str) -> dict:
    """--resources' JSON object of Ray custom resources, e.g. '{"robot": 1}'; bad -> one ValueError."""
    if not text:
        return {}
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--resources: not JSON ({e.msg}): {text!r}") from None
    if not isinstance(d, dict) or not all(isinstance(v, (int, float)) and v > 0 for v in d.values()):
        raise ValueError(f"--resources: a JSON object of positive amounts, e.g. '{{\"robot\": 1}}', got {text!r}")
    return d


class EnvActor:
    """One env actor (as a Ray actor: ray.remote(EnvActor), made by Fleet). Plain class so it can be unit-driven."""

    def __init__(self, index: int, n_actors: int, env_kwargs: dict, symmetry: bool, agent_cfg: dict, weights: dict,
                 version: int, seed: int, episode0: int = 0, random_steps: int = 0, intervene: str | None = None):
        torch.set_num_threads(1)
        fast.reuse_freed_memory()
        self.index, self.n, self.seed, self.episode0 = index, n_actors, seed, episode0
        cfg = AgentConfig.from_dict(agent_cfg)
        self.raw = BoxPickEnv(**env_kwargs)
        self.env = agent_env(self.raw, cfg.ft_filter, symmetry, seed + index)   # as the learner's agent sees it
        self.interv = make_intervener(intervene, self.env, seed=seed + index)
        self.pol = LoadedPolicy("fleet", cfg, *self._split(weights), False, "cpu", ft_filter=False)
        self.pol.deterministic = False
        self.version, self.k, self.obs, self.steps, self.seq = version, 0, None, 0, 0
        self.random_steps = random_steps
        self.rng = np.random.default_rng([seed, index])
        self.t_rate, self.rate = time.perf_counter(), float("nan")

    @staticmethod
    def _split(w: dict) -> tuple[dict, dict]:
        return ({k[8:]: v for k, v in w.items() if k.startswith("encoder.")},
                {k[6:]: v for k, v in w.items() if k.startswith("actor.")})

    def pid(self) -> int:
        return os.getpid()

    def node(self) -> str:
        """Where this actor runs: the Ray node's IP and the start of its id."""
        if not ray.is_initialized():
            return "local"
        return f"{ray.util.get_node_ip_address()} (node {ray.get_runtime_context().get_node_id()[:8]})"

    def skip_to(self, k: int):
        """Go on with this actor's k-th episode (a restarted actor: after the one that was cut off)."""
        self.k, self.obs = k, None

    def episode_index(self, k: int | None = None) -> int:
        return self.episode0 + self.index + (self.k if k is None else k) * self.n

    def collect(self, n: int, version: int, weights: list | None) -> dict:
        """Up to n env steps (fewer when an episode ends) with weight version `version` (`weights`: [ObjectRef] of a
        newer one, else None). -> {"actor", "steps": [(episode, first obs | None, action, reward, next obs,
        terminated, truncated, intervened, policy_version, summary | None)], "rate", "overruns"}."""
        if weights is not None and version != self.version:
            w = weights[0] if isinstance(weights[0], dict) else ray.get(weights[0])
            self.pol.load_weights(*self._split(w))
            self.version = version
        out = []
        try:
            for _ in range(n):
                first = self.obs is None
                if first:
                    e = self.episode_index()
                    self.obs, _ = self.env.reset(seed=self.seed * 100_000 + e,
                                                 options={"box_index": e % self.raw.n_boxes})
                    if self.interv is not None:
                        self.interv.reset(self.seed * 100_000 + e)
                obs = self.obs
                if self.steps < self.random_steps:
                    a = self.rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
                else:
                    a = self.pol.act(obs)
                took = False
                if self.interv is not None:
                    a, took = self.interv.step(obs, a)
                nxt, r, term, trunc, info = self.env.step(a)
                done = bool(term or trunc)
                out.append((self.episode_index(), pack_for_queue(obs) if first else None, np.asarray(a, np.float32),
                            float(r), pack_for_queue(nxt), bool(term), bool(trunc), took, self.version,
                            {"success": bool(info.get("success", False))} if done else None))
                self.obs, self.steps = nxt, self.steps + 1
                if done:
                    self.obs, self.k = None, self.k + 1
                    break
        except BaseException:
            self.close()  # a fault: stop the arm (the real backend's close) before anything else
            raise
        now = time.perf_counter()
        self.rate, self.t_rate = len(out) / max(now - self.t_rate, 1e-9), now
        self.seq += 1
        return {"actor": self.index, "seq": self.seq - 1, "steps": out, "rate": self.rate,
                "node": self.node() if self.steps == len(out) else None,  # the first chunk says where it runs
                "overruns": int(getattr(self.raw.backend, "step_overruns", 0) or 0)}

    def close(self):
        if self.interv is not None and hasattr(self.interv, "close"):
            self.interv.close()
        if self.raw.backend is not None:
            self.raw.close()


class Fleet:
    """The learner's side of N EnvActors: creates them (one CPU each, `resources` on top, e.g. {"robot": 1}: the
    real-robot actor goes to the node that has the arm), keeps IN_FLIGHT collect calls per actor, hands back whole
    episodes, restarts and deadlines (module docstring). `say` prints one line (the progress bar's write)."""

    def __init__(self, n: int, env_kwargs: dict, symmetry: bool, agent_cfg: dict, weights: dict, seed: int,
                 episode0: int = 0, random_steps: int = 0, intervene: str | None = None,
                 resources: dict | None = None, actor_timeout: float = 60.0, say=print):
        remote = ray.remote(num_cpus=1, resources=resources or None, max_restarts=MAX_RESTARTS,
                            max_task_retries=0)(EnvActor)
        self.version, self.weights_ref = 0, ray.put(weights)
        self.init_ref = self.weights_ref  # a restarted actor is built from it again: keep it alive
        per_actor = -(-random_steps // n)
        self.actors = [remote.remote(i, n, env_kwargs, symmetry, agent_cfg, self.weights_ref, 0, seed, episode0,
                                     per_actor, intervene) for i in range(n)]
        self.n, self.episode0, self.timeout, self.say = n, episode0, actor_timeout, say
        self.incarnation, self.restarts, self.restarting, self.retry = [0] * n, [0] * n, [False] * n, set()
        self.next_seq, self.early = [0] * n, [{} for _ in range(n)]  # chunk order per actor
        self.started = [False] * n                     # a first chunk arrived (before it: STARTUP_S to start)
        self.pending = [[] for _ in range(n)]         # the open episode's steps of each actor
        self.last_k = [-1] * n                         # the last episode index seen from each actor (its own k)
        self.heard = [time.monotonic()] * n
        self.rates = [float("nan")] * n
        self.overruns = [0] * n
        self.inflight: dict = {}                       # ObjectRef -> (actor, incarnation)
        for i in range(n):
            for _ in range(IN_FLIGHT):
                self._submit(i)

    def _submit(self, i: int):
        ref = self.actors[i].collect.remote(CHUNK, self.version, [self.weights_ref])
        self.inflight[ref] = (i, self.incarnation[i])

    def push_weights(self, weights: dict):
        """New weights into the object store (version + 1); each actor picks them up at its next chunk."""
        self.weights_ref, self.version = ray.put(weights), self.version + 1

    def _restarted(self, i: int, err: BaseException):
        """Actor i's current incarnation failed: count a restart, drop its open episode, queue calls to the next one
        (Ray restarts it; calls made while it restarts fail with ActorUnavailableError and are made again)."""
        self.incarnation[i] += 1
        self.restarts[i] += 1
        self.restarting[i], self.started[i] = True, False
        self.next_seq[i], self.early[i], self.overruns[i] = 0, {}, 0   # the new incarnation counts afresh
        dropped = len(self.pending[i])
        self.pending[i] = []
        if self.restarts[i] > MAX_RESTARTS:
            raise ActorGone(f"actor {i} died {self.restarts[i]} times (Ray restarts it at most {MAX_RESTARTS}); "
                            f"last: {type(err).__name__}")
        self.say(f"train.py: actor {i} died ({type(err).__name__}); Ray restarts it (restart {self.restarts[i]} of "
                 f"at most {MAX_RESTARTS}); its unfinished episode ({dropped} steps) was dropped")
        for ref, (j, _) in list(self.inflight.items()):
            if j == i:
                del self.inflight[ref]
        self.heard[i] = time.monotonic()
        self._resume(i)

    def _resume(self, i: int):
        """Calls to a restarted actor: go on after the cut-off episode (never replayed), then IN_FLIGHT collects."""
        k_next = (self.last_k[i] - self.episode0 - i) // self.n + 1 if self.last_k[i] >= 0 else 1
        self.actors[i].skip_to.remote(k_next)
        for _ in range(IN_FLIGHT - sum(1 for j, _ in self.inflight.values() if j == i)):
            self._submit(i)

    def _take(self, i: int, chunk: dict) -> list:
        """One chunk of actor i, in order, into its open episode -> the episodes it completed (whole: from a first
        observation to a last step)."""
        done = []
        if not self.started[i] and chunk["node"]:
            self.say(f"train.py: actor {i} runs on {chunk['node']}")
        self.restarting[i], self.started[i] = False, True
        if chunk["overruns"] > self.overruns[i]:  # a paced backend (the robot) missed its 10 Hz beat
            self.say(f"train.py: actor {i} missed its 10 Hz step period {chunk['overruns']} time(s) so far")
        self.heard[i], self.rates[i], self.overruns[i] = time.monotonic(), chunk["rate"], chunk["overruns"]
        for st in chunk["steps"]:
            self.last_k[i] = max(self.last_k[i], st[0])
            if self.pending[i] and self.pending[i][-1][0] != st[0]:  # a new episode before the old one ended
                self.pending[i] = []
            self.pending[i].append(st)
            if st[9] is not None:                     # the episode's last step: whole if it has its first obs
                if self.pending[i][0][1] is not None:
                    done.append((i, self.pending[i]))
                self.pending[i] = []
        return done

    def poll(self, wait_s: float = 0.0) -> list[tuple[int, list]]:
        """Chunks that have arrived (the first may take up to wait_s) -> the episodes they finished, as (actor,
        steps). Raises ActorSilent when an actor has sent nothing for actor_timeout seconds."""
        done = []
        for i in sorted(self.retry):
            self._resume(i)
        self.retry.clear()
        ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=wait_s) if self.inflight else ([], [])
        if ready:
            more, _ = ray.wait([r for r in self.inflight if r not in ready], num_returns=len(self.inflight) - 1,
                               timeout=0) if len(self.inflight) > 1 else ([], [])
            ready = ready + more
        for ref in ready:
            if ref not in self.inflight:                   # an earlier incarnation's call, dropped by _restarted
                continue
            i, inc = self.inflight.pop(ref)
            try:
                chunk = ray.get(ref)
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as e:
                if inc != self.incarnation[i]:
                    continue
                if self.restarting[i] and isinstance(e, ray.exceptions.ActorUnavailableError):
                    self.retry.add(i)                     # still restarting: call again on the next poll
                else:
                    self._restarted(i, e)
                continue
            if inc != self.incarnation[i]:
                continue
            self.early[i][chunk["seq"]] = chunk
            while self.next_seq[i] in self.early[i]:              # chunks in the order the actor made them
                done += self._take(i, self.early[i].pop(self.next_seq[i]))
                self.next_seq[i] += 1
            self._submit(i)
        now = time.monotonic()
        for i in range(self.n):
            if now - self.heard[i] > (self.timeout if self.started[i] else max(self.timeout, STARTUP_S)):
                raise ActorSilent(f"actor {i} sent no transitions for {now - self.heard[i]:.0f} s (--actor-timeout "
                                  f"{self.timeout:g}); it is hung, stopped or its node is unreachable")
        return done

    def close(self):
        """Stop every actor (their envs close: the arm stops)."""
        for a in self.actors:
            try:
                ray.get(a.close.remote(), timeout=10)
            except Exception:  # a dead or hung actor: killed below
                pass
            ray.kill(a, no_restart=True)
        self.actors, self.inflight = [], {}


def store_episode(store: EpisodeStore, steps: list, actor: int):
    """An episode's steps from an actor into the buffers (policy steps online, intervened ones demo)."""
    for (_, o, a, r, o2, term, trunc, took, ver, _) in steps:
        obs = unpack_from_queue(o) if o is not None else None
        store.add(obs, a, r, unpack_from_queue(o2), term, trunc, took, actor, ver)


def learn(cfg, agent, online, demo, sampler, state, progress, env_kwargs: dict, on_episode, on_checkpoint,
          resources: dict | None = None) -> BaseException | None:
    """The learner loop over a Fleet of cfg.actors actors until cfg.steps env steps are stored (whole episodes: the
    last can overshoot by up to an episode per actor). on_episode(ep_return, ep_len, success, sps, extra) logs an
    episode (extra: actor, policy_version, interventions, intervention_steps); on_checkpoint() saves. -> the
    KeyboardInterrupt that stopped it (Ctrl-C, SIGTERM, SIGHUP) or None; ActorSilent / ActorGone propagate after
    every actor was stopped."""
    fleet = Fleet(cfg.actors, env_kwargs, cfg.symmetry, dataclasses.asdict(agent.cfg), _cpu_weights(agent), cfg.seed,
                  state["episode"], max(0, cfg.random_steps - state["step"]),
                  cfg.intervene if cfg.intervene != "none" else None, resources, cfg.actor_timeout, progress.write)
    store = EpisodeStore(online, demo)
    m, learner_steps, interrupted = {}, 0, None
    try:
        while state["step"] < cfg.steps:
            ready = sampler.ready(cfg.training_starts)
            for i, steps in fleet.poll(0.0 if ready else 0.5):
                before = state["step"]
                with one_step():  # a stop signal waits for the whole episode to be stored and counted
                    store_episode(store, steps, i)
                    state["step"] += len(steps)
                    n_int, n_steps = store.end_episode()
                progress.add("step", len(steps))
                on_episode(sum(s[3] for s in steps), len(steps), steps[-1][9]["success"], fleet.rates[i],
                           {"actor": i, "policy_version": steps[-1][8], "interventions": n_int,
                            "intervention_steps": n_steps, **m})
                if state["step"] // cfg.checkpoint_every > before // cfg.checkpoint_every:
                    with one_step():
                        on_checkpoint()
            if sampler.ready(cfg.training_starts):
                with one_step():
                    m = agent.update([sampler.sample() for _ in range(cfg.utd)])
                learner_steps += 1
                if learner_steps % cfg.weights_every == 0:
                    fleet.push_weights(_cpu_weights(agent))
    except KeyboardInterrupt as e:
        interrupted = e
    finally:
        fleet.close()
        online.end_episode()
        if demo is not None:
            demo.end_episode()
    return interrupted


def _cpu_weights(agent) -> dict:
    return {k: v.detach().cpu().clone() for k, v in _policy_weights(agent).items()}
