"""bench.py — measures the project's speed and memory goals and prints them as tables.

Each section registers row functions with @section; `python bench.py` runs all, `--only env,learner` a subset.
Rows are (what, value, unit, goal/note). Numbers are wall-clock on this machine; nothing here is a test.
"""
import argparse
import dataclasses
import time
import warnings

import gymnasium as gym
import numpy as np
import torch
import torch.multiprocessing as tmp

import actors
import agents
import encoders
import env
import fast
import interventions
import replay
import sim

SECTIONS = {}  # name -> list of row-producing functions


def section(name):
    """Register a function returning a list of (what, value, unit, note) rows under a section name."""
    def deco(fn):
        SECTIONS.setdefault(name, []).append(fn)
        return fn
    return deco


def best_time(fn, n, warmup=1):
    """Fastest of n timed calls after warmup (s): the least disturbed by other processes on 2 shared cores."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def print_table(title, rows):
    print(f"\n## {title}\n")
    print("| what | value | unit | goal / note |")
    print("|---|---:|---|---|")
    for what, value, unit, note in rows:
        v = f"{value:,.2f}" if isinstance(value, float) else str(value)
        print(f"| {what} | {v} | {unit} | {note} |")


# ==== env ====
ENV_OBS_SETS = [("state",), ("state", "rgb"), ("state", "depth"), ("state", "voxel")]


def _env_best_mean(fn, n=20, batches=5):
    """(wall s, cpu s) per call of fn(): best batch mean over `batches` batches of n calls. The CPU time of this
    process is what one idle core would need; the wall time on 2 shared cores includes the other processes' load."""
    fn()
    best_w = best_c = float("inf")
    for _ in range(batches):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            fn()
        best_w = min(best_w, (time.perf_counter() - t0) / n)
        best_c = min(best_c, (time.process_time() - c0) / n)
    return best_w, best_c


def _env_stepper(e, seed=0):
    """A step function with small random actions that resets when an episode ends (reset cost excluded)."""
    rng = np.random.default_rng(seed)
    e.reset(seed=seed)
    state = {"n": 0}

    def step():
        a = rng.uniform(-0.3, 0.3, 7).astype(np.float32)
        a[2] = 0.3 if state["n"] % 20 < 10 else -0.3   # hover over the box, in and out of view
        _, _, term, trunc, _ = e.step(a)
        state["n"] += 1
        if term or trunc:
            e.reset()
    return step


@section("env")
def env_rows():
    rows = []

    def row(what, wc, note=""):
        w, c = wc
        rows.append((what, c * 1e3, "ms cpu", f"{w * 1e3:.1f} ms wall{'; ' + note if note else ''}"))
    for keys in ENV_OBS_SETS:
        e = env.BoxPickEnv(obs=keys, seed=0)
        w, c = _env_best_mean(_env_stepper(e))
        note = "; goal <= 5 ms/step (bar 10 ms) with voxels" if "voxel" in keys else ""
        rows.append((f"env steps/s, obs={'+'.join(keys)}", 1.0 / c, "steps/s (cpu)",
                     f"{c * 1e3:.1f} ms cpu, {w * 1e3:.1f} ms wall per step{note}"))
        e.close()
    e = env.BoxPickEnv(obs=("state",), seed=0)
    b = e.unwrapped.backend
    step = _env_stepper(e)
    for _ in range(5):
        step()
    st = b.state()
    b.set_target(st.pos, st.quat)
    row("physics + control per env step (10 ticks x 2 substeps @ 200 Hz)", _env_best_mean(lambda: b.advance(10)),
        "torque control, contacts, suction model")
    row("render camera 1, 128 px (rgb obs)", _env_best_mean(lambda: b.frames(True, False, False)), "TinyRenderer")
    row("render 2 cameras, 128 px + stereo noise (depth obs)", _env_best_mean(lambda: b.frames(False, True, False)))
    fr = b.frames(False, False, True)
    row(f"render 2 cameras, {sim.VOXEL_RENDER_PX} px + noise + deproject (voxel clouds)",
        _env_best_mean(lambda: b.frames(False, False, True)), f"{sum(len(p) for p in fr['points'])} points")
    row("voxelize (numpy) 50x50x40", _env_best_mean(lambda: env.voxelize(fr["points"])))
    row("seal check (48 rays)", _env_best_mean(lambda: b.seal_check()), "rayTestBatch + numpy")
    row("reset (restore, IK teleport, 0.15 s settle)", _env_best_mean(lambda: e.reset(), n=5, batches=3))
    e.close()
    return rows


# ==== end env ====

# ==== encoders ====
ENC_BATCH = 128   # learner batch (reference §9)
ENC_INPUTS = {"resnet18": (128, 128, 3), "resnet10": (128, 128, 3), "depth": (2, 128, 128, 1),
              "depth-pretrained": (2, 128, 128, 1),
              "voxnet": (50, 50, 40), "voxnet-pretrained": (50, 50, 40), "pointnet": (50, 50, 40)}


def _enc_input(kind, b):
    g = torch.Generator().manual_seed(0)
    shape = (b, *ENC_INPUTS[kind])
    if kind in ("voxnet", "voxnet-pretrained", "pointnet"):       # a box surface a few cm below the cup, ~2% occupied
        x = torch.zeros(shape, dtype=torch.uint8)
        x[:, :, :, 25:27] = 1
        x[:, 40:, :, 25:] = 0
        return x
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)




@section("encoders")
def encoder_rows():
    """Per encoder: params, B=1 forward (eval, no_grad) and B=128 forward+backward (train), in fp32 contiguous,
    fp32 channels_last, bf16 autocast + channels_last, and the B=1 forward in fp64 (evaluate.py's default) in the
    policies' layout. Fastest of a few repetitions (2 shared cores)."""
    torch.manual_seed(0)
    threads = 1  # 1 thread for every row: with 2 threads on the 2 shared cores, B=128 times swung 3x between runs
    prev_threads = torch.get_num_threads()
    rows = []
    for kind in encoders.ENCODER_KINDS:
        variants = [("fp32", dict(amp=False, channels_last=False)), ("fp32+cl", dict(amp=False, channels_last=True)),
                    ("bf16+cl", dict(amp=True, channels_last=True))]
        if kind == "pointnet":
            variants = [("fp32", dict(amp=False)), ("bf16", dict(amp=True))]
        for name, kw in variants:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                enc = encoders.make_encoder(kind, allow_random=True, **kw)
            if name == variants[0][0]:
                tr, fr = encoders.param_counts(enc)
                rows.append((f"{kind} params trainable / frozen", f"{tr:,} / {fr:,}", "",
                             f"obs `{enc.obs_key}` -> {enc.out_dim}"))
            x1, xb = _enc_input(kind, 1), _enc_input(kind, ENC_BATCH)
            enc.eval()
            torch.set_num_threads(1)                    # actor processes run 1 thread (env-scout §4)
            with torch.no_grad():
                t1 = best_time(lambda: enc(x1), n=10, warmup=2)
            torch.set_num_threads(threads)
            enc.train()

            def step():
                enc.zero_grad(set_to_none=True)
                enc(xb).square().mean().backward()
            tb = best_time(step, n=2, warmup=1)
            rows.append((f"{kind} {name} fwd B=1 (1 thread)", t1 * 1e3, "ms", "actor step"))
            rows.append((f"{kind} {name} fwd+bwd B={ENC_BATCH} ({threads} thread)", tb * 1e3, "ms",
                         "reference style.md (2 threads): 637 fp32 -> 443 cl -> 342 bf16+cl"
                         if kind == "voxnet" else ""))
            if name == ("fp32" if kind == "pointnet" else "fp32+cl"):   # the layout the policies run in
                enc.double().eval()                     # as agents.LoadedPolicy evaluates (precision fp64)
                torch.set_num_threads(1)
                with torch.no_grad():
                    t64 = best_time(lambda: enc(x1), n=5, warmup=1)
                torch.set_num_threads(threads)
                rows.append((f"{kind} {name.replace('fp32', 'fp64')} fwd B=1 (1 thread)", t64 * 1e3, "ms",
                             f"evaluation (fp64): {t64 / t1:.1f}x the fp32 row above"))
    torch.set_num_threads(1)
    xv, xd = _enc_input("voxnet", ENC_BATCH), _enc_input("depth", ENC_BATCH)
    rows.append((f"random_shift_3d B={ENC_BATCH} (50x50x40 uint8)",
                 best_time(lambda: encoders.random_shift_3d(xv), n=5, warmup=1) * 1e3, "ms", "pad 3, zeros"))
    rows.append((f"random_shift_2d B={ENC_BATCH} (2x128x128x1 uint8)",
                 best_time(lambda: encoders.random_shift_2d(xd), n=5, warmup=1) * 1e3, "ms", "pad 4, replicate"))
    torch.set_num_threads(prev_threads)
    return rows
# ==== end encoders ====

# ==== learner ====


def _ln_filled(agents, shapes, n=600, seed=0):
    """A replay buffer of n random transitions (voxels ~5 % occupied) with episodes of 50."""
    rng = np.random.default_rng(seed)
    buf = replay.ReplayBuffer(shapes, n + n // 50 + 2, seed)

    def obs():
        o = {"state": rng.normal(size=27).astype(np.float32)}
        for k, s in shapes.items():
            if k == "voxel":
                o[k] = (rng.random(s) < 0.05).astype(np.uint8)
            elif k != "state":
                o[k] = rng.integers(0, 256, s, dtype=np.uint8)
        return o
    o = obs()
    for t in range(n):
        o2 = obs()
        buf.add(o, rng.uniform(-1, 1, 7), float(rng.normal()), o2, False, t % 50 == 49)
        o = o2
    return buf


LN_SHAPES = {"state": {"state": (27,)}, "rgb": {"state": (27,), "rgb": (128, 128, 3)},
             "depth": {"state": (27,), "depth": (2, 128, 128, 1)}, "voxel": {"state": (27,), "voxel": (50, 50, 40)}}


@section("learner")
def learner_rows():
    """Learner speed at the reference batch/UTD (voxel-serl.md §9): one learner step = utd-1 critic-only updates +
    1 critic+actor+temperature update, each on a fresh batch sampled from the replay buffer (sampling, bit-unpacking
    and augmentation included). Fastest of a few repetitions; then this project's SAC vs stable-baselines3's SAC
    with the same nets/batch/E=2 side by side; then bytes per stored transition."""
    rows = []
    torch.set_num_threads(1)  # 1 thread: on 2 shared cores, 2 OpenMP threads per process oversubscribe and collapse
    threads = torch.get_num_threads()
    cases = [("SAC state (E=10, B=2048, UTD 8)", "state", "none", 2048, 3),
             ("SAC state (E=10, B=128, UTD 8)", "state", "none", 128, 5),
             ("DrQ depth (B=128, UTD 8)", "depth", "depth", 128, 1),
             ("DrQ voxel scratch (B=128, UTD 8)", "voxel", "voxnet", 128, 1),
             ("DrQ voxel pretrained (B=128, UTD 8)", "voxel", "voxnet-pretrained", 128, 1),
             ("DrQ voxel scratch (B=32, UTD 2; CPU protocol)", "voxel", "voxnet", 32, 2),
             ("RLPD voxel pretrained, conv3 trains on the cached max-pool, no aug. (B=128, UTD 8)", "voxel",
              "voxnet-pretrained", 128, 2),
             ("RLPD voxel, all convs frozen, cached trunk, no aug. (B=128, UTD 8)", "voxel", "voxnet-pretrained",
              128, 5),
             ("RLPD depth, sim-pretrained CNN, all convs frozen, cached trunk, no aug. (B=128, UTD 8)", "depth",
              "depth-pretrained", 128, 5)]
    for name, obs, enc, batch, n in cases:
        keys = ("state",) if obs == "state" else ("state", obs)
        cached = "cached" in name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            acfg = agents.AgentConfig(obs_keys=keys, encoder=enc, batch_size=batch, allow_random=True,
                                      freeze_encoder="all convs frozen" in name, augment=not cached)
            ag = agents.SACAgent(acfg, "cpu")
        buf = _ln_filled(agents, LN_SHAPES[obs], 300 if obs != "state" else 2100)
        if cached:  # the cache fills the first time each slot is sampled: fill it before timing (the steady state)
            assert replay.attach_trunk_cache(ag, buf)
            buf.sample(len(buf) * 20)
        sam = replay.Sampler(buf, None, batch)
        t_c = best_time(lambda: ag._critic_step(sam.sample()), n)             # critic-only update
        t_f = best_time(lambda: ag.update([sam.sample()]), n)                 # critic + actor + temperature
        utd = 2 if "UTD 2" in name else 8
        t_step = (utd - 1) * t_c + t_f
        note = (f"{threads} thread, incl. sampling" + (f"; {buf.bytes_per_transition():,.0f} B/slot with the cache"
                                                       if cached else " + augmentation"))
        rows.append((f"{name}: critic updates/s", 1.0 / t_c, "1/s", note))
        rows.append((f"{name}: learner steps/s", 1.0 / t_step, "1/s",
                     f"= 1 / ({utd - 1}*{1e3 * t_c:.0f} + {1e3 * t_f:.0f} ms)"))
    rows += _ln_sb3_rows()
    for obs, shapes in LN_SHAPES.items():
        b = replay.ReplayBuffer(shapes, 4).bytes_per_transition()
        naive = 2 * sum(4 * int(np.prod(s)) for s in shapes.values())
        note = "goal <= 15 KB" if obs == "voxel" else ""
        rows.append((f"bytes / stored transition, {obs}", int(b), "B",
                     f"{note}; naive float32 obs + next obs: {naive:,} B".lstrip("; ")))
    return rows


def _ln_sb3_rows(batch=256, n=30):
    """Same nets (256x256), batch, E=2 critics, UTD 1 (one critic + actor + temperature update per call)."""
    rows = []
    cfgs = [("ours, E=2, plain MLP (= SB3 nets)", dict(layer_norm=False, dropout=0.0)),
            ("ours, E=2, LayerNorm + dropout (reference nets)", dict())]
    t_ours = {}
    for name, kw in cfgs:
        ag = agents.SACAgent(agents.AgentConfig(ensemble=2, subsample=2, batch_size=batch, **kw), "cpu")
        sam = replay.Sampler(_ln_filled(agents, LN_SHAPES["state"], 2100), None, batch)
        t_ours[name] = best_time(lambda: [ag.update([sam.sample()]) for _ in range(10)], 3) / 10
    try:
        from stable_baselines3 import SAC
        from stable_baselines3.common.logger import configure
    except ImportError:
        return [("SB3 SAC update", float("nan"), "1/s", "stable-baselines3 not installed")]

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (27,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (7,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(27, np.float32), {}

        def step(self, a):
            return np.zeros(27, np.float32), 0.0, False, False, {}
    model = SAC("MlpPolicy", Dummy(), batch_size=batch, learning_starts=0, device="cpu", seed=0,
                policy_kwargs=dict(net_arch=[256, 256]), buffer_size=5000)
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    for _ in range(2100):
        model.replay_buffer.add(rng.normal(size=(1, 27)).astype(np.float32),
                                rng.normal(size=(1, 27)).astype(np.float32),
                                rng.uniform(-1, 1, (1, 7)).astype(np.float32), np.zeros(1, np.float32),
                                np.zeros(1, bool), [{}])
    t_sb3 = best_time(lambda: model.train(gradient_steps=10, batch_size=batch), 3) / 10
    rows.append((f"SB3 SAC update (B={batch}, 256x256, 2 critics)", 1.0 / t_sb3, "1/s", "stable-baselines3 " +
                 __import__("stable_baselines3").__version__ + ", 1 thread (both)"))
    for name, t in t_ours.items():
        rows.append((f"this project's SAC update, {name}", 1.0 / t, "1/s", f"{t_sb3 / t:.2f}x SB3 (goal 2x)"))
    # the floor under both: an update's hidden-layer matmuls (B x 256 x 256, forward and backward) cannot go away
    x, w = torch.randn(batch, 256), torch.randn(256, 256)
    g = best_time(lambda: [x @ w for _ in range(100)], 3) / 100
    rows.append((f"one {batch}x256x256 fp32 matmul", 1e3 * g, "ms",
                 f"an update needs 16 (SB3: 18): >= {16e3 * g:.1f} ms even with zero overhead, at most "
                 f"{t_sb3 / (16 * g):.1f}x SB3"))
    return rows
# ==== end learner ====

# ==== async ====
def _as_actor_rate(agent, env_kw, busy: bool, steps: int, random_steps: int = 0):
    """(median env steps/s, learner steps, step overruns) of the actor process while this process idles or runs
    learner updates of `agent` (its own config: batch, UTD) on what the actor sends."""
    ctx = tmp.get_context("spawn")
    q, stop, lock, version = ctx.Queue(maxsize=256), ctx.Event(), ctx.Lock(), ctx.Value("i", 0)
    shared = actors.shared_policy_weights(agent)
    p = ctx.Process(target=actors.run_actor, daemon=True, args=(env_kw, False, dataclasses.asdict(agent.cfg), shared,
                                                                 version, lock, q, stop, 0, 0, steps, random_steps))
    p.start()
    buf = replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, steps + 200)
    sam = replay.Sampler(buf, None, agent.cfg.batch_size)
    rates, n_upd, overruns, done = [], 0, 0, False
    while not done:
        for msg in actors.actor_messages(q, 0.05 if not busy or len(buf) < 16 else 0.0):
            if msg[0] == "done":
                done = True
                break
            if msg[0] == "rate":
                rates.append(msg[1])
                overruns = msg[2]
            else:
                actors.store_actor_transition(buf, msg)
        if busy and len(buf) >= 16 and not done:
            agent.update([sam.sample() for _ in range(agent.cfg.utd)])
            n_upd += 1
            if n_upd % 10 == 0:
                actors.push_policy_weights(agent, shared, version, lock)
    p.join(timeout=10)
    return float(np.median(rates[1:] if len(rates) > 2 else rates)), n_upd, overruns


@section("async")
def async_rows():
    """train.py --async on the sim, state + voxel obs, everything at 1 thread. Unpaced (the sim as fast as it can):
    the env alone vs the actor process (with uniform random actions = no inference, and with B=1 DrQ-voxel
    inference) while the learner idles or runs the CPU protocol (B=32, UTD 2). Paced at 10 Hz like the robot
    (realtime=True): the actor's rate while the learner runs the paper's learner (B=128, UTD 8)."""
    torch.set_num_threads(1)
    n = 400
    env_kw = dict(backend="pybullet", obs=("state", "voxel"), boxes="seen", seed=0)
    e = env.BoxPickEnv(**env_kw)
    obs, _ = e.reset(seed=0, options={"box_index": 0})
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for i in range(n):
        obs, _, term, trunc, _ = e.step(rng.uniform(-1, 1, 7).astype(np.float32))
        if term or trunc:
            obs, _ = e.reset(seed=i)
    env_rate = n / (time.perf_counter() - t0)
    e.close()
    cpu = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", batch_size=32, utd=2),
                          "cpu")
    t_act = best_time(lambda: cpu.act(obs), 30)
    rnd, _, _ = _as_actor_rate(cpu, env_kw, True, n, random_steps=n)
    idle, _, _ = _as_actor_rate(cpu, env_kw, False, n)
    busy, n_upd, _ = _as_actor_rate(cpu, env_kw, True, n)
    paper = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", batch_size=128, utd=8),
                            "cpu")
    paced, n_paper, over = _as_actor_rate(paper, dict(env_kw, realtime=True), True, 150)
    return [("env alone (state + voxel obs, random actions, in-process)", env_rate, "steps/s", "1 thread"),
            ("actor process, random actions (no inference), learner busy", rnd, "steps/s",
             f"{rnd / env_rate:.2f}x env alone: the process + queue + learner cost (goal >= 0.9)"),
            ("B=1 DrQ-voxel policy inference (actor's act)", 1e3 * t_act, "ms", "bf16, space-to-depth conv1"),
            ("actor process, policy, learner idle", idle, "steps/s", f"{idle / env_rate:.2f}x env alone"),
            ("actor process, policy, learner busy (DrQ voxel B=32 UTD 2)", busy, "steps/s",
             f"{busy / env_rate:.2f}x env alone (inference included), {busy / idle:.2f}x idle; {n_upd} learner steps"),
            ("paced at 10 Hz (realtime=True, as the robot): actor, learner busy (B=128 UTD 8)", paced, "steps/s",
             f"goal >= 9 (10 Hz within 10 %); {over} missed beats in 150 steps; {n_paper} learner steps"),
            ("(2 cores shared by everything on this machine)", float(torch.get_num_threads()), "learner threads", "")]
# ==== end async ====


# ==== fleet ====
def _fl_rates(agent, env_kw, n_actors: int, steps: int, learn: bool) -> tuple[float, float, float, float]:
    """(env steps/s collected by n_actors Ray actors, learner steps/s meanwhile, per-actor chunk rate, the learner's s
    per stored transition: unpack + buffer) over `steps`
    env steps, timed from the first chunk (actor start-up excluded); the learner updates on what arrives."""
    import fleet
    fl = fleet.Fleet(n_actors, env_kw, False, dataclasses.asdict(agent.cfg), fleet._cpu_weights(agent), 0)
    buf = replay.ReplayBuffer({k: v for k, v in {"state": (27,), "voxel": (50, 50, 40)}.items()
                               if k in env_kw["obs"]}, steps + 200 * n_actors)
    store = interventions.EpisodeStore(buf)
    sam = replay.Sampler(buf, None, agent.cfg.batch_size)
    got, n_upd, t0, t_store = 0, 0, None, 0.0
    try:
        while got < steps:
            for i, ep in fl.poll(0.0 if t0 is not None and learn and len(buf) >= 16 else 0.05):
                if t0 is None:
                    t0 = time.perf_counter()
                    continue  # the first episode's steps span the start-up: not counted
                t_s = time.perf_counter()
                fleet.store_episode(store, ep, i)
                store.end_episode()
                t_store += time.perf_counter() - t_s
                got += len(ep)
            if learn and t0 is not None and len(buf) >= 16:
                agent.update([sam.sample() for _ in range(agent.cfg.utd)])
                n_upd += 1
                if n_upd % 10 == 0:
                    fl.push_weights(fleet._cpu_weights(agent))
        dt = time.perf_counter() - t0
        return got / dt, n_upd / dt, float(np.nanmedian(fl.rates)), t_store / max(got, 1)
    finally:
        fl.close()


@section("fleet")
def fleet_rows():
    """train.py --actors N on this machine: env steps/s collected by 1 and 2 Ray actors (state + voxel obs, B=1
    DrQ-voxel inference, 1 thread each) and the learner's steps/s (DrQ voxel B=32 UTD 2, 1 thread) while they run;
    the learner alone for reference. Embedded Ray, 2 CPUs."""
    import fleet
    torch.set_num_threads(1)
    started = fleet.init_ray(None, num_cpus=2)
    try:
        env_kw = dict(backend="pybullet", obs=("state", "voxel"), boxes="seen", seed=0)
        agent = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", batch_size=32,
                                                   utd=2), "cpu")
        rows = []
        for n in (1, 2):
            sps, ups, per, t_st = _fl_rates(agent, env_kw, n, 300, True)
            rows += [(f"{n} actor{'s' if n > 1 else ''}: env steps/s collected, learner busy", sps, "steps/s",
                      f"{per:.1f} steps/s per actor (median of the last chunks); storing: {1e3 * t_st:.2f} ms per "
                      f"transition"),
                     (f"{n} actor{'s' if n > 1 else ''}: learner steps/s meanwhile (B=32 UTD 2)", ups, "steps/s",
                      f"{1e3 / max(ups, 1e-9):.0f} ms per learner step")]
        buf = replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, 600)
        rng = np.random.default_rng(0)
        o = {"state": np.zeros(27, np.float32), "voxel": np.zeros((50, 50, 40), np.uint8)}
        for t in range(300):
            o2 = {"state": rng.normal(size=27).astype(np.float32),
                  "voxel": (rng.random((50, 50, 40)) < 0.02).astype(np.uint8)}
            buf.add(o, rng.uniform(-1, 1, 7), 0.0, o2, False, t % 100 == 99)
            o = o2
        sam = replay.Sampler(buf, None, 32)
        t_upd = best_time(lambda: agent.update([sam.sample() for _ in range(2)]), 10)
        rows.append(("learner alone, no actors (B=32 UTD 2)", 1 / t_upd, "steps/s", f"{1e3 * t_upd:.0f} ms per step"))
        return rows
    finally:
        if started:
            fleet.shutdown_ray()
# ==== end fleet ====


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated sections to run (default: all): " + ", ".join(SECTIONS))
    args = ap.parse_args()
    fast.reuse_freed_memory()  # as train.py does
    names = [s for s in args.only.split(",") if s] or list(SECTIONS)
    unknown = [s for s in names if s not in SECTIONS]
    if unknown:
        raise SystemExit(f"bench.py: unknown section(s) {unknown}; choose from {list(SECTIONS)}")
    for name in names:
        rows = []
        for fn in SECTIONS[name]:
            rows += fn()
        print_table(name, rows)


if __name__ == "__main__":
    main()
