"""test_all.py — the project's tests (pytest). One section per concern; each asserts real behaviour.

Run: .venv/bin/python -m pytest -q -p no:dash test_all.py
"""
import glob
import os

import numpy as np
import pytest


# ==== env ====
def _env_mod():
    import env
    return env


def _env_bt(e, obs, max_steps=40, suck_steps=3):
    """Straight down, suck on contact (force z < -3 N), then lift; returns the list of infos."""
    infos, phase, n = [], "down", 0
    for _ in range(max_steps):
        s = obs["state"]
        a = np.zeros(7, np.float32)
        if phase == "down":
            a[2] = 1.0
            if s[11] < -3.0:
                phase = "suck"
        if phase == "suck":
            a[2], a[6] = 1.0, 1.0
            n += 1
            if s[8] > 0.5 or n > suck_steps:
                phase = "up"
        if phase == "up":
            a[:] = 0.0
            a[2] = -1.0
        obs, r, term, trunc, info = e.step(a)
        info["reward"] = r
        infos.append(info)
        if term or trunc:
            break
    return infos


@pytest.mark.filterwarnings("ignore:.*infinity")  # the 27-D state is unbounded by design
def test_env_check_env_all_keys():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    env = _env_mod()
    e = env.BoxPickEnv(obs=("state", "rgb", "depth", "voxel"), seed=0, render_mode="rgb_array")
    check_env(e, skip_render_check=True)
    assert e.render().shape == (240, 320, 3)
    o, info = e.reset(seed=3)
    assert set(o) == {"state", "rgb", "depth", "voxel"}
    assert o["depth"].shape == (2, 128, 128, 1) and o["voxel"].shape == (50, 50, 40) and o["rgb"].dtype == np.uint8
    assert set(np.unique(o["voxel"])) <= {0, 1} and o["voxel"].sum() > 100  # the box top is in the grid
    assert o["depth"].max() > 0
    for k in ("success", "grasped", "pressure_kpa", "seal", "seal_fail", "box", "force_truncated", "step"):
        assert k in info
    e.close()
    g = gym.make("SuctionSERL/BoxPick-v0", obs=("state",), boxes="unseen")
    o, info = g.reset(seed=0)
    assert o["state"].shape == (27,) and info["box"] == "green_large" and g.unwrapped.n_boxes == 5
    g.close()


def test_env_plain_box_seal_then_success():
    env = _env_mod()
    e = env.BoxPickEnv(obs=("state",), boxes=[env.BoxSpec("plain", (0.25, 0.20, 0.15), mass=0.8)], seed=0)
    o, _ = e.reset(seed=0, options={"box_index": 0, "start_offset": [0, 0, 0, 0, 0, 0]})
    infos = _env_bt(e, o)
    assert any(i["seal"] for i in infos) and infos[-1]["success"] and infos[-1]["grasped"]
    assert infos[-1]["reward"] > 90 and -100 < infos[-1]["pressure_kpa"] < -30
    assert infos[-1]["seal_fail"] == "" and not infos[-1]["force_truncated"]
    assert "reward_terms" in infos[-1] and infos[-1]["reward_terms"]["goal"] == 100.0
    st = e.unwrapped.privileged()
    assert st["tool_pos"][2] > st["start_pos"][2] + 0.01
    e.close()


def test_env_reward_terms_and_success_by_hand():
    """reward(): the paper's terms (voxel-serl §2) by hand; at the goal no step/suction terms; is_success()."""
    env = _env_mod()
    from scipy.spatial.transform import Rotation as R
    a, last = np.full(7, 0.5, np.float32), np.zeros(7, np.float32)
    start, turned = R.identity(), R.from_rotvec([0.3, 0, 0])           # sin^2(0.15) = 0.0223 > the 0.005 free
    pos, start_pos = np.array([0.08, -0.01, 0.3]), np.zeros(3)         # 3 cm beyond the free 5 cm in x
    r, t = env.reward(a, last, pos, turned, start_pos, start, -1.0, False, True)
    want = {"action_cost": 0.1 * 7 * 0.25, "action_diff_cost": 0.1 * 7 * 0.25, "step_cost": 0.1, "goal": 0.0,
            "orientation_cost": 25 * (np.sin(0.15) ** 2 - 0.005), "position_cost": 10 * 0.03, "suction_reward": 0.0,
            "suction_cost": 3.0, "truncation_cost": 10.0}
    assert set(t) == set(env.REWARD_TERMS) and all(np.isclose(t[k], v) for k, v in want.items()), t
    assert np.isclose(r, -sum(want.values()))
    r, t = env.reward(a, a, start_pos, start, start_pos, start, 1.0, False, False)
    assert np.isclose(r, 0.3 - 0.175 - 0.1) and t["action_diff_cost"] == 0.0 and t["suction_reward"] == 0.3
    r, t = env.reward(a, a, start_pos, start, start_pos, start, 1.0, True, False)
    assert np.isclose(r, 100 - 0.175) and t["step_cost"] == t["suction_reward"] == t["suction_cost"] == 0.0
    assert env.is_success(True, 0.4, 0.02) and not env.is_success(False, 0.4, 0.02)
    assert not env.is_success(True, 0.05, 0.02) and not env.is_success(True, 1.0, 0.02)   # no vacuum / open valve
    assert not env.is_success(True, 0.4, 0.01)                                            # not 1 cm up yet


@pytest.fixture(scope="module")
def _env_fail_env():
    env = _env_mod()
    B = env.BoxSpec
    boxes = [B("hole", (0.25, 0.20, 0.15), hole=(0.0, 0.0, 0.02, 0.02)),
             B("tie", (0.25, 0.20, 0.15), zip_ties=[(0.0, 0.0)]),
             B("plain", (0.25, 0.20, 0.15)),
             B("tilt30", (0.25, 0.20, 0.15), friction=0.9, tilt=30.0),
             B("heavy", (0.25, 0.20, 0.15), mass=6.0)]
    e = env.BoxPickEnv(obs=("state",), boxes=boxes, seed=0)
    yield e
    e.close()


@pytest.mark.parametrize("box,offset,reason", [(0, [0, 0, 0], "hole"), (1, [0, 0, 0], "zip_tie"),
                                               (2, [0.12, 0, 0], "edge"), (3, [0, 0, 0], "tilt")])
def test_env_seal_fails_and_says_why(_env_fail_env, box, offset, reason):
    e = _env_fail_env
    o, _ = e.reset(seed=0, options={"box_index": box, "start_offset": list(offset) + [0, 0, 0]})
    infos = _env_bt(e, o, max_steps=22)
    assert not any(i["seal"] or i["grasped"] or i["success"] for i in infos)
    assert reason in [i["seal_fail"] for i in infos], [i["seal_fail"] for i in infos]


def _env_synthetic_hits(depth_fn, ring_kind=None, disc_kind=None):
    """Seal hits on a synthetic surface under a cup at the origin with axis +z: each ray hits at z = depth_fn(x, y)."""
    import sim
    hits = []
    for xy, kind in zip(sim.seal_ray_pattern(), (ring_kind, disc_kind)):
        depth = np.array([depth_fn(x, y) for x, y in xy], float)
        points = np.column_stack([xy, np.where(np.isfinite(depth), depth, 0.0)])
        hits.append(sim.RayHits(depth, points, np.array(kind if kind is not None else ["top"] * len(xy))))
    return hits


def test_env_seal_classification_on_synthetic_hits():
    """classify_seal is pure numpy: a flat top seals, and each failure is named (no pybullet anywhere)."""
    import sim
    ax = np.array([0.0, 0.0, 1.0])
    n_ring, n_disc = sim.SEAL_RING_N, sim.SEAL_DISC_N

    def classify(depth_fn, rigidity=1.0, ring_kind=None, disc_kind=None):
        return sim.classify_seal(*_env_synthetic_hits(depth_fn, ring_kind, disc_kind), ax, rigidity)

    assert classify(lambda x, y: 0.001) == (True, 1.0, "")                          # flat, square on, rigid
    ok, q, fail = classify(lambda x, y: 0.001 + x * np.tan(np.radians(6.0)))       # 6 deg: half the seal angle
    assert ok and fail == "" and abs(q - (1 - 0.15 * 0.25)) < 1e-6
    assert classify(lambda x, y: 0.001, rigidity=0.5)[1] == 0.85 + 0.15 * 0.5       # softer box: lower quality
    assert classify(lambda x, y: 0.010) == (False, 0.0, "no_contact")               # lip 1 cm above the surface
    assert classify(lambda x, y: 0.005 + x * np.tan(np.radians(10.0)))[2] == "no_contact"   # touches only on one side
    off = ["top"] * (n_ring - 1) + ["off"]
    assert classify(lambda x, y: 0.001, ring_kind=off) == (False, 0.0, "edge")
    assert classify(lambda x, y: 0.001, disc_kind=["top"] * (n_disc - 1) + ["hole"])[2] == "hole"
    assert classify(lambda x, y: 0.001, disc_kind=["top"] * (n_disc - 1) + ["tie"])[2] == "zip_tie"
    r_in = sim.CUP_RADIUS - 0.002                                                  # inside the ring: disc rays only
    assert classify(lambda x, y: 0.001 if np.hypot(x, y) > r_in or x < 0.006 else np.inf)[2] == "hole"   # a miss
    assert classify(lambda x, y: 0.001 if np.hypot(x, y) > r_in or x < 0.006 else 0.007)[2] == "hole"    # deeper
    assert classify(lambda x, y: 0.001 if np.hypot(x, y) > r_in or abs(y) > 0.002 else 0.0)[2] == "zip_tie"  # strap
    tilted = lambda x, y: 0.001 + x * np.tan(np.radians(15.0))                     # noqa: E731
    assert classify(tilted)[2] == "tilt" and classify(tilted, rigidity=0.0)[0]     # a very soft box: 20 deg
    wavy = lambda x, y: 0.001 + 0.0015 * np.sign(np.sin(6 * np.arctan2(y, x)))     # noqa: E731  (3 mm steps)
    assert classify(wavy)[2] == "leak" and classify(wavy, rigidity=0.0)[0]        # very soft: plane tol 3 mm


def test_env_seal_ray_kinds_and_hold_ratio_without_pybullet():
    """Where each ray landed (box frame) and the hold limits of a sealed cup; sim imports without pybullet."""
    import subprocess
    import sys

    import sim
    box = sim.BoxSpec("b", (0.2, 0.2, 0.1), hole=(0.05, 0.0, 0.02, 0.02), zip_ties=[(-0.05, 0.0)])
    xy = np.array([[0, 0], [0, -0.05], [0.05, 0], [0.3, 0], [0.0995, 0], [0.1002, 0], [0.05, 0.001], [0, 0.01]])
    hit_z = np.array([0.05, 0.0513, 0.0, 0.0, 0.05, 0.03, 0.03, -0.011])
    on_box = np.array([True, True, False, False, True, True, True, True])
    hit = np.column_stack([xy, hit_z])
    kinds = sim.ray_kinds(box, on_box, hit, np.column_stack([xy, np.full(8, 0.08)]),
                          np.column_stack([xy, np.full(8, 0.02)]))
    assert kinds.tolist() == ["top", "tie", "hole", "off", "top", "off", "hole", "off"]
    assert sim.hold_ratio(np.zeros(3), np.zeros(3), 40.0) == 0.0
    assert sim.hold_ratio(np.array([0, 0, 40.0]), np.zeros(3), 40.0) == np.inf      # the pull takes all the vacuum
    assert np.isclose(sim.hold_ratio(np.array([4.0, 0, 5.0]), np.zeros(3), 10.0), 4.0 / (sim.CUP_MU * 5.0))
    tau = sim.CUP_BEND * sim.CUP_RADIUS * 10.0                                     # the peel moment at capacity
    assert np.isclose(sim.hold_ratio(np.zeros(3), np.array([0, tau, 0]), 10.0), 1.0)
    assert np.isclose(sim.hold_ratio(np.zeros(3), np.array([0, 0, 0.06]), 10.0), 0.06 / (sim.CUP_MU * 0.15))
    code = ("import sys; sys.modules['pybullet'] = None; import numpy as np, sim; "
            "h = [sim.RayHits(np.full(len(p), 1e-3), np.column_stack([p, np.full(len(p), 1e-3)]), "
            "np.array(['top'] * len(p))) for p in sim.seal_ray_pattern()]; "
            "print(sim.classify_seal(*h, np.array([0, 0, 1.0]), 1.0))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.path.dirname(__file__))
    assert out.returncode == 0 and out.stdout.strip() == "(True, 1.0, '')", out.stderr


def test_env_gripper_read_back_in_free_air(_env_fail_env):
    """Pumping on nothing: ~0 kPa, status -1 (sucking, nothing: suction cost) until the grip timeout, then 0."""
    e = _env_fail_env
    o, _ = e.reset(seed=0, options={"box_index": 2, "start_offset": [0] * 6})
    o, r, *_, info = e.step(np.array([0, 0, 0, 0, 0, 0, 1], np.float32))
    assert o["state"][7] == 0.0 and o["state"][8] == -1.0 and info["seal_fail"] == "no_contact"
    assert -1.0 < info["pressure_kpa"] <= 0.0 and r < -3.0
    for _ in range(10):
        o, *_ = e.step(np.zeros(7, np.float32))
    assert o["state"][8] == 0.0  # EPick gOBJ 3 after the 1 s grip timeout


def test_env_heavy_box_drops_during_lift(_env_fail_env):
    e = _env_fail_env
    o, _ = e.reset(seed=0, options={"box_index": 4, "start_offset": [0] * 6})
    infos = _env_bt(e, o, max_steps=25)
    sealed = [k for k, i in enumerate(infos) if i["grasped"]]
    assert sealed, "the 6 kg box should seal first"
    assert not infos[-1]["grasped"] and not any(i["success"] for i in infos)
    assert infos[-1]["seal_fail"] == "leak"
    assert e.unwrapped.privileged()["box_pos"][2] < 0.1  # still on the floor


def test_env_plus_x_moves_along_start_x_for_any_yaw():
    env = _env_mod()
    from scipy.spatial.transform import Rotation as R
    e = env.BoxPickEnv(obs=("state",), boxes=[env.BoxSpec("plain", (0.3, 0.3, 0.15))], seed=0)
    for yaw in (0.0, 0.8, np.pi / 2, -2.0):
        o, _ = e.reset(seed=0, options={"box_index": 0, "start_offset": [0, 0, 0, 0, 0, yaw]})
        p0 = e.unwrapped.privileged()
        for _ in range(3):
            o, *_ = e.step(np.array([1, 0, 0, 0, 0, 0, 0], np.float32))
        pos = o["state"][12:15] / 100.0
        assert pos[0] > 0.025 and abs(pos[1]) < 0.15 * pos[0] and abs(pos[2]) < 0.15 * pos[0], (yaw, pos)
        world = e.unwrapped.privileged()["tool_pos"] - p0["start_pos"]
        sx = R.from_quat(p0["start_quat"]).apply([1.0, 0, 0])
        assert world @ sx / np.linalg.norm(world) > 0.97
        assert np.allclose(o["state"][0:7], [1, 0, 0, 0, 0, 0, 0])
    e.close()


def test_env_mrp_round_trip_and_rotation_action():
    env = _env_mod()
    from scipy.spatial.transform import Rotation as R

    import controller
    rots = R.random(50, random_state=0)
    back = R.from_mrp(env._mrp(rots))
    assert np.allclose((back * rots.inv()).magnitude(), 0, atol=1e-9)
    assert np.all(np.linalg.norm(env._mrp(rots), axis=1) <= 1 + 1e-9)
    for k in range(20):
        a, b = R.random(random_state=k), R.random(random_state=100 + k)
        assert np.allclose(controller.rotvec_error(a.as_quat(), b.as_quat()), (a * b.inv()).as_rotvec(), atol=1e-9)
    e = env.BoxPickEnv(obs=("state",), boxes=[env.BoxSpec("plain", (0.3, 0.3, 0.15))], seed=0)
    o, _ = e.reset(seed=0, options={"box_index": 0, "start_offset": [0, 0, 0, 0, 0, 0.4]})
    for _ in range(4):  # +yaw about the start z: ~0.1 rad per step
        o, *_ = e.step(np.array([0, 0, 0, 0, 0, 1, 0], np.float32))
    rel = R.from_mrp(o["state"][15:18] / 10.0).as_rotvec()
    assert rel[2] > 0.2 and abs(rel[0]) < 0.05 and abs(rel[1]) < 0.05, rel
    e.close()


def _env_iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max((a | b).sum(), 1)


def test_env_voxel_and_state_rotation_statement():
    """Starting with yaw +90 deg turns the scene by -90 deg about the start z: voxel ~ rot90(voxel, -1) (up to the
    cameras' own viewpoints: they turn with the tool) and state 3-vectors rotate by Rz(-90) for the same world
    motion."""
    env = _env_mod()
    box = env.BoxSpec("asym", (0.26, 0.20, 0.15), hole=(-0.03, 0.02, 0.025, 0.02), zip_ties=[(0.025, 0.0)])
    e = env.BoxPickEnv(obs=("state", "voxel"), boxes=[box], seed=0, camera_noise=False)
    out = {}
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # +90 deg about z
    for k, yaw in ((0, 0.0), (1, np.pi / 2)):
        o, _ = e.reset(seed=0, options={"box_index": 0, "start_offset": [0.09, 0.0, 0, 0, 0, yaw]})
        a = np.array([0.5, 0.3, 1.0, 0, 0, 0, 0], np.float32)
        a[:3] = np.linalg.matrix_power(rz.T, k) @ a[:3]   # same world motion in both episodes
        for _ in range(2):
            o, *_ = e.step(a)
        out[k] = o
    v0, v1 = out[0]["voxel"], out[1]["voxel"]
    assert v0.sum() > 500
    # footprint of what lies below the lip (the box top with its edge in view; the cup itself is above index 8)
    f0, f1 = v0[:, :, 8:].any(2), v1[:, :, 8:].any(2)
    assert 0.5 < f0.mean() < 0.95  # the box edge is in view
    ious = [_env_iou(np.rot90(f0, k, axes=(0, 1)), f1) for k in range(4)]
    assert int(np.argmax(ious)) == 3 and ious[3] > 0.9, ious  # k = -1 == 3
    p0, p1 = out[0]["state"][12:15], out[1]["state"][12:15]
    assert np.allclose(rz.T @ p0, p1, atol=0.15), (p0, p1)  # cm
    assert np.allclose(rz.T @ out[0]["state"][21:24], out[1]["state"][21:24], atol=0.6)
    e.close()


def test_env_same_seed_same_actions_same_obs():
    env = _env_mod()
    acts = np.random.default_rng(0).uniform(-1, 1, (6, 7)).astype(np.float32)
    acts[:, 6] = [0, 0, 1, 1, 0, -1]

    def run(e, seed):
        o, _ = e.reset(seed=seed)
        obs, rews = [o], []
        for a in acts:
            o, r, *_ = e.step(a)
            obs.append(o)
            rews.append(r)
        return obs, rews
    e1 = env.BoxPickEnv(obs=("state", "depth", "voxel"), seed=0)
    e2 = env.BoxPickEnv(obs=("state", "depth", "voxel"), seed=0)
    a, ra = run(e1, 5)
    b, rb = run(e2, 5)
    c, rc = run(e1, 5)   # and the same env again
    assert ra == rb == rc
    for x, y, z in zip(a, b, c):
        for k in x:
            assert np.array_equal(x[k], y[k]) and np.array_equal(x[k], z[k]), k
    d, _ = run(e2, 6)
    assert not np.array_equal(d[0]["depth"], a[0]["depth"])  # another seed, another episode
    with pytest.raises(ValueError, match="action"):
        e1.step(np.full(7, np.nan, np.float32))
    e1.close()
    e2.close()


def test_env_bad_box_json_one_clear_error(tmp_path):
    env = _env_mod()
    p = tmp_path / "boxes.json"
    p.write_text('[{"name": "a", "size": [0.2, 0.2, 0.1], "colour": [1, 0, 0]}]')
    with pytest.raises(ValueError, match=r"boxes\.json.*'colour'"):
        env.load_boxes(str(p))
    p.write_text("[{not json")
    with pytest.raises(ValueError, match=r"boxes\.json"):
        env.load_boxes(str(p))
    p.write_text('[{"name": "a"}]')
    with pytest.raises(ValueError, match=r"boxes\.json.*'size'"):
        env.load_boxes(str(p))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        env.load_boxes(str(tmp_path / "nope.json"))
    p.write_text('[{"name": "a", "size": [0.2, 0.2, 0.1], "mass": 1.0, "zip_ties": [[0.0, 45.0]]}]')
    boxes = env.load_boxes(str(p))
    assert boxes[0].zip_ties == [(0.0, 45.0)] and boxes[0].mass == 1.0
    assert len(env.load_boxes("seen")) == 10 and len(env.load_boxes("unseen")) == 5


def test_env_realtime_paces_steps_like_the_robot():
    """realtime=True: a metronome at 10 Hz; the caller's work between steps is absorbed, a too-slow caller is
    counted."""
    import time
    env = _env_mod()
    e = env.BoxPickEnv(obs=("state",), seed=0, realtime=True)
    e.reset(seed=0)
    a = np.zeros(7, np.float32)
    e.step(a)
    t0 = time.monotonic()
    for _ in range(3):
        time.sleep(0.03)                       # the policy's own work, well inside the 100 ms period
        e.step(a)
    dt = time.monotonic() - t0
    assert 0.25 < dt < 0.5 and e.unwrapped.backend.step_overruns == 0  # 3 beats of 0.1 s (+- the return jitter)
    time.sleep(0.15)                           # longer than a period: one overrun, and the beat restarts
    e.step(a)
    assert e.unwrapped.backend.step_overruns == 1
    e.close()


def test_env_box_sets_match_the_paper():
    env = _env_mod()
    seen, unseen = env.BOX_SETS["seen"], env.BOX_SETS["unseen"]
    assert len(seen) == 10 and len(unseen) == 5
    assert sum(1 for b in seen if b.zip_ties) == 2 and sum(1 for b in seen if b.dent > 0) == 1
    assert sum(1 for b in seen if b.hole) == 1
    assert any(b.tilt for b in unseen) and any(b.hole and b.zip_ties for b in unseen)
    assert any(b.name in env.START_ANGLE_ERROR for b in unseen)
    assert len({b.color for b in seen + unseen}) == 15


def test_env_obs_helpers():
    env = _env_mod()
    d = np.array([[0.0, 0.05, 0.19, 0.21]], np.float32)
    u = env.depth_to_uint8(d)
    assert u[0, 0] == 0 and u[0, 3] == 0 and u[0, 1] > u[0, 2] > 0  # invalid/beyond = 0, near = bright
    pts = np.array([[-0.049, -0.049, -0.0099], [0.0499, 0.0, 0.0], [0.2, 0, 0], [0, 0, 0.0699]], np.float32)
    g = env.voxelize(pts)
    assert g.shape == (50, 50, 40) and g.sum() == 3 and g[0, 0, 0] == 1 and g[49, 25, 5] == 1 and g[25, 25, 39] == 1
    z = np.zeros((4, 6), np.float32)
    z[1, 5], z[3, 0] = 0.2, 0.1
    pc = env.deproject(z, fx=100.0, fy=100.0, cx=2.5, cy=1.5)   # camera frame: x right, y down, z forward
    assert np.allclose(pc, [[(5 - 2.5) * 0.002, (1 - 1.5) * 0.002, 0.2], [-2.5 * 0.001, 1.5 * 0.001, 0.1]])
    assert env.pressure_register(0.0) == 0.0 and abs(env.pressure_register(-60.0) - 40 / 98) < 1e-9
    assert env.grip_status(0, -0.2) == -1.0 and env.grip_status(3, 0.0) == 0.0 and env.grip_status(0, -30) == 1.0
    assert env.STATE_LAYOUT["force"] == slice(9, 12) and env.STATE_LAYOUT["ang_vel"] == slice(24, 27)


def test_env_kwargs_list_matches_box_pick_env_signature():
    """backend.ENV_KWARGS (what real_robot.py's CLI strips from --env-kw) is exactly BoxPickEnv's own keywords."""
    import inspect

    import backend
    env = _env_mod()
    own = set(inspect.signature(env.BoxPickEnv.__init__).parameters) - {"self", "kw"}
    assert set(backend.ENV_KWARGS) == own


def test_env_depth_noise_scales_with_camera_noise():
    import sim
    z = np.full((256, 128), 0.15, np.float32)                         # one (H, W) image, as each camera's
    z[:, 64:] = 0.12                                                   # a 3 cm step: a depth edge at column 64
    rms = 0.15 ** 2 * sim.D405_SUBPIXEL / (sim.D405_F_NATIVE * sim.D405_BASELINE)   # ~0.23 mm at 15 cm
    assert np.array_equal(sim.d405_noise(z, np.random.default_rng(0), 0.0), z)      # 0 = the exact render
    stats = {}
    for k in (1.0, 4.0):
        n = sim.d405_noise(z, np.random.default_rng(0), k)
        flat = n[:, 8:56]                                              # away from the edge
        valid = flat > 0
        stats[k] = (float((flat[valid] - 0.15).std()), 1 - valid.mean(), (n[:, 64] == 0).mean())
        assert abs(stats[k][0] / (k * rms) - 1) < 0.1                  # the RMS scales (0.1 mm steps add ~1 %)
        assert abs(stats[k][1] - k * sim.DEPTH_DROPOUT) < 0.01         # so does the random dropout
    assert stats[4.0][2] == 1.0 and 0.45 < stats[1.0][2] < 0.6            # and the drops at the edge (0.5 -> 1)
    for bad in (-1.0, float("nan"), float("inf"), "loud", None):
        with pytest.raises(ValueError, match="camera_noise must be a finite scale"):
            sim.SimBackend([], camera_noise=bad)


def test_env_controller_law_and_suction_logic():
    import controller
    c = controller.ImpedanceController(controller.ControllerConfig())
    st = controller.RobotState(np.zeros(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), np.zeros(3),
                               np.zeros(3))
    c.reset(st)
    c.set_target([1.0, 0, -0.01], [0, 0, 0, 1.0])
    raw = controller.ImpedanceController(controller.ControllerConfig(max_force_n=np.inf, max_torque_nm=np.inf))
    raw.reset(st)
    raw.set_target([1.0, 0, -0.01], [0, 0, 0, 1.0])
    w = raw.wrench(st)
    assert np.isclose(w[0], 15000 * 0.05) and np.isclose(w[2], -150.0) and not raw.truncated  # |e| <= Delta
    w = c.wrench(st)                                   # the same law, capped at 150 N with its direction kept
    assert np.isclose(np.linalg.norm(w[:3]), 150.0) and np.isclose(w[0] / w[2], 750.0 / -150.0)
    c.set_target([0, 0, 0], [0, 0, 0, 1.0])
    st.ang_vel = np.array([0, 0, 5.0])                 # spinning: damping alone would give 110 N m, capped at 20
    assert np.isclose(c.wrench(st)[5], -20.0)
    st.ang_vel = np.zeros(3)
    for _ in range(100):  # pushing into something with 30 N: low-pass base-z force > 20 N -> truncated
        st.force = np.array([0, 0, 30.0])
        c.wrench(st)
    assert c.truncated
    s = controller.SuctionLogic()
    assert s.tick(1.0, -1.0, 0.0) == "grip" and s.tick(1.0, -1.0, 1.0) is None  # 2 s re-grip timeout
    assert s.tick(1.0, 0.0, 2.1) == "grip" and s.tick(1.0, 1.0, 5.0) is None    # status >= 0.5: no grip
    assert s.tick(-1.0, 0.0, 5.0) is None and s.tick(-1.0, 1.0, 5.0) == "release"
    assert s.tick(0.3, -1.0, 9.0) is None


# ==== end env ====

# ==== robustness: perturbations, hard tier, stats ====
def _rb_env(**kw):
    import env
    return env.BoxPickEnv(**{"obs": ("state",), "boxes": "seen", **kw})


def test_rb_spec_parse_and_errors():
    import perturb
    p = perturb.parse("ft_bias=3,ft_noise,gains=0.5:5,latency=1")
    assert p == {"ft_bias": 3.0, "ft_noise": 1.0, "gains": (0.5, 5.0), "latency": 1.0}
    assert perturb.parse("default").keys() >= {"ft_bias", "gains", "friction", "mass", "latency", "extrinsics"}
    assert perturb.parse("") == perturb.parse("clean") == perturb.parse(None) == {}
    assert perturb.parse(perturb.to_text(p)) == p
    for bad, says in (("ft_bais=3", "unknown perturbation 'ft_bais'"), ("gains=0", "gains='0'"),
                      ("ft_bias=3:4", "LO:HI only"), ("latency=1.5", "integer"), ("mass=x", "mass='x'"),
                      ("friction=nan", "friction='nan'")):
        with pytest.raises(ValueError, match=says):
            perturb.parse(bad)
    with pytest.raises(ValueError, match="unknown perturbation"):
        _rb_env(perturb="wind=3")


def test_rb_default_randomization_covers_every_suite_range():
    import perturb
    default = perturb.parse("default")
    for spec in perturb.SUITE:
        for name, v in perturb.parse(spec).items():
            if name in ("no_tare", "stale"):        # switches, not ranges: the default draws neither (the arm zeroes)
                continue
            assert name in default, f"{spec}: {name} is not randomized by default"
            lo, hi = default[name] if isinstance(default[name], tuple) else (None, default[name])
            if name in perturb.SCALE_KINDS:         # a factor: the default's LO:HI must contain it
                assert lo <= v <= hi, (spec, default[name])
            else:                                    # a +- range: the default's must reach it
                assert hi >= v, (spec, default[name])


def test_rb_ft_bias_is_zeroed_at_the_start_unless_no_tare_and_same_seed_same_draw():
    clean, e, raw = _rb_env(), _rb_env(perturb="ft_bias=3"), _rb_env(perturb="ft_bias=3,no_tare")
    try:
        o0, _ = clean.reset(seed=4)
        o1, _ = e.reset(seed=4)
        o2, _ = raw.reset(seed=4)
        d1 = e.draw
        assert np.array_equal(d1.force_bias, raw.draw.force_bias)
        # no_tare: at reset the tool frame is the start frame, so force and torque move by the tool-frame bias
        assert np.allclose(o2["state"][9:12] - o0["state"][9:12], d1.force_bias, atol=1e-5)
        assert np.allclose((o2["state"][18:21] - o0["state"][18:21]) / 10, d1.torque_bias, atol=1e-5)
        assert np.all(np.abs(d1.force_bias) <= 3) and np.abs(d1.force_bias).max() > 0.1
        assert np.array_equal(o2["state"][12:18], o0["state"][12:18])      # the pose itself is untouched
        # the zero at the start (zeroFtSensor, as the real backend's reset) removes the constant bias, step by step
        a = np.array([0.3, -0.2, -1.0, 0, 0, 0.2, 0], np.float32)
        for _ in range(12):
            assert np.allclose(o1["state"], o0["state"], atol=1e-5)
            (o0, r0, *_), (o1, r1, *_) = clean.step(a), e.step(a)
            assert r0 == r1                                                # rewards stay the truth
        raw.reset(seed=5)
        assert not np.allclose(raw.draw.force_bias, d1.force_bias)
        o3, _ = raw.reset(seed=4)
        assert np.array_equal(raw.draw.force_bias, d1.force_bias) and np.array_equal(o3["state"], o2["state"])
    finally:
        clean.close()
        e.close()
        raw.close()


def test_rb_ft_drift_grows_from_the_zero_in_the_tool_frame():
    from scipy.spatial.transform import Rotation as R

    import perturb
    d = perturb.draw(perturb.parse("ft_drift=1.5,ft_bias=3"), np.random.default_rng(3))
    assert np.all(np.abs(d.force_drift) <= 1.5 / 10) and np.abs(d.force_drift).max() > 0.01
    sm = perturb.SensorModel(d, None, 0.1)
    q = R.from_rotvec([0, 0, 0.7]).as_quat()
    f = np.array([sm.ft(np.zeros(3), np.zeros(3), q)[0] for _ in range(101)])
    assert np.allclose(f[0], 0.0)                                         # the first reading is the zero
    assert np.allclose(f[100], R.from_quat(q).apply(d.force_drift * 10.0))  # 1.5 N at most after the 10 s episode
    assert np.allclose(f[50], f[100] / 2)                                 # linear


def test_rb_sensor_noise_lag_and_pressure():
    import perturb
    d = perturb.draw(perturb.parse("ft_noise=1,no_tare,pressure_bias=1,pressure_noise=1"), np.random.default_rng(0))
    sm = perturb.SensorModel(d, np.random.default_rng(1), 0.1)
    q = np.array([0, 0, 0, 1.0])
    f = np.array([sm.ft(np.zeros(3), np.zeros(3), q)[0] for _ in range(2000)])
    assert abs(f.std() - 1.0) < 0.05 and abs(f.mean()) < 0.08                # sigma 1 N white noise
    tared = perturb.SensorModel(perturb.draw(perturb.parse("ft_noise=1"), np.random.default_rng(0)),
                                np.random.default_rng(1), 0.1)
    ft = np.array([tared.ft(np.zeros(3), np.zeros(3), q)[0] for _ in range(2000)])
    assert np.array_equal(ft[0], np.zeros(3)) and np.allclose(ft, f - f[0])  # zeroed on a noisy first sample
    p = np.array([sm.pressure(-20.0) for _ in range(2000)])
    assert abs(p.mean() - (-20.0 + d.pressure_bias)) < 0.08 and abs(p.std() - 1.0) < 0.05 and abs(d.pressure_bias) <= 1
    lag = perturb.SensorModel(perturb.draw(perturb.parse("ft_lag=0.1"), np.random.default_rng(0)), None, 0.1)
    lag.ft(np.zeros(3), np.zeros(3), q)
    step = [lag.ft(np.array([0, 0, 10.0]), np.zeros(3), q)[0][2] for _ in range(3)]
    a = 1 - np.exp(-1.0)                                                       # dt = tau: 63 % per step
    assert np.allclose(step, [10 * a, 10 * (1 - (1 - a) ** 2), 10 * (1 - (1 - a) ** 3)])


def test_rb_ft_filter_lowpasses_only_the_ft_dims_the_same_in_env_demos_and_policy(tmp_path, _hd_demos):
    """agents.FTFilter (train --ft-filter): white noise on the F/T dims shrinks to sqrt(alpha / (2 - alpha)), a step
    rises 1 - (1 - alpha)^n, the other 21 dims pass unchanged; the training env's wrapper, the demo conversion and
    a loaded policy see the same filtered states."""
    torch, agents = _ag_setup()
    import episodes
    import replay
    filt, rng = agents.FTFilter(0.3), np.random.default_rng(0)
    a = 1 - np.exp(-1 / 3.0)                                                       # 10 Hz, tau 0.3 s
    xs = rng.normal(size=(4000, 27)).astype(np.float32)
    ys = np.array([filt.obs({"state": x})["state"] for x in xs])
    ft = agents.FT_DIMS
    rest = np.setdiff1d(np.arange(27), ft)
    assert np.array_equal(ys[:, rest], xs[:, rest]) and np.array_equal(ys[0], xs[0])
    assert np.allclose(ys[1000:, ft].std(0), np.sqrt(a / (2 - a)), rtol=0.1)      # 0.41 of the noise is left
    filt.reset()
    step = np.zeros(27, np.float32)
    filt.obs({"state": step})
    z = [filt.obs({"state": step + 10 * (np.arange(27) == 11)})["state"][11] for _ in range(3)]
    assert np.allclose(z, [10 * (1 - (1 - a) ** n) for n in (1, 2, 3)], atol=1e-5)
    x0 = xs[0].copy()
    assert agents.FTFilter(0.0).obs({"state": x0})["state"] is x0                # tau 0: the identity
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="ft_filter must be a time constant"):
            agents.FTFilter(bad)
    # the training env: the wrapper's states are the raw env's through one filter per episode
    import gymnasium
    seen = []

    class Tap(gymnasium.Wrapper):
        def reset(self, **kw):
            o, i = self.env.reset(**kw)
            seen.append([o["state"]])
            return o, i

        def step(self, act):
            o, *rest_ = self.env.step(act)
            seen[-1].append(o["state"])
            return (o, *rest_)
    e = agents.agent_env(Tap(_env_mod().make_env("pybullet", ("state",), "seen", 0, {"perturb": "ft_noise=1"})),
                         0.3)
    try:
        for ep in range(2):
            got = [e.reset(seed=ep)[0]["state"]] + [e.step(np.r_[0, 0, -0.3, 0, 0, 0, 0])[0]["state"] for _ in range(4)]
            f = agents.FTFilter(0.3)
            assert np.allclose(got, [f.obs({"state": s})["state"] for s in seen[-1]])
    finally:
        e.close()
    # the demo conversion: each episode through its own filter
    d = episodes.load_demos(_hd_demos)
    raw, lp = replay.buffer_from_demos(d, ("state",)), replay.buffer_from_demos(d, ("state",), ft_filter=0.3)
    assert np.array_equal(raw.valid, lp.valid) and np.array_equal(raw.action, lp.action)
    o = 0
    for T in d["episode_lengths"]:
        f = agents.FTFilter(0.3)
        want = [f.obs({"state": s})["state"] for s in raw.obs["state"][o:o + T + 1]]
        assert np.allclose(lp.obs["state"][o:o + T + 1], want)
        o += T + 1
    assert not np.allclose(lp.obs["state"][:o, ft], raw.obs["state"][:o, ft])
    # a loaded policy filters the raw states itself (unless its env does: ft_filter=False), reset per episode
    _, _, payload = _hd_state_policy(tmp_path, ft_filter=0.3)
    pol = agents.load_policy(str(tmp_path))
    plain = agents.LoadedPolicy("sac", pol.cfg, payload["encoder"], payload["actor"], False, "cpu", ft_filter=False)
    for _ in range(2):
        pol.reset(seed=0)
        f = agents.FTFilter(0.3)
        for x in xs[:5]:
            assert np.allclose(pol.act({"state": x}), plain.act(f.obs({"state": x})), atol=1e-6)


def test_rb_tare_over_n_readings_shrinks_the_zeros_noise_by_sqrt_n():
    """env kw ft_tare_samples: the zero is the mean of N readings at rest, so the noise it leaves as the episode's
    offset is sigma / sqrt(N) (N = 1: the first reading, exactly zero, sigma 1 N left); the tared bias stays removed."""
    import perturb
    q = np.array([0, 0, 0, 1.0])
    for n, sigma in ((1, 1.0), (100, 0.1)):
        offsets = []
        for ep in range(600):
            d = perturb.draw(perturb.parse("ft_bias=3,ft_noise=1"), np.random.default_rng([ep, 1]))
            sm = perturb.SensorModel(d, np.random.default_rng([ep, 2]), 0.1, tare_samples=n)
            first = sm.ft(np.zeros(3), np.zeros(3), q)[0]
            assert n > 1 or np.array_equal(first, np.zeros(3))
            offsets.append(d.force_bias - sm.zero[0])                  # what every later reading is off by
        offsets = np.array(offsets)
        assert np.allclose(offsets.std(0), sigma, rtol=0.15) and np.all(np.abs(offsets.mean(0)) < 3 * sigma / 20)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="ft_tare_samples must be an integer >= 1"):
            perturb.SensorModel(perturb.Draw(), None, 0.1, bad)


def test_rb_gains_friction_mass_change_the_sim():
    e = _rb_env(perturb="gains=5,friction=0.3,mass=0.3")
    try:
        e.reset(seed=2)
        b, d = e.backend, e.draw
        assert (b.ctrl.cfg.kp, b.ctrl.cfg.kd) == (5 * 3000.0, 5 * 300.0) and b.ctrl.cfg.kp_rot == 100.0
        info = b.p.getDynamicsInfo(b.box_ids[b.cur], -1)
        spec = b.boxes[b.cur]
        assert np.isclose(info[0], spec.mass * d.mass) and np.isclose(info[1], spec.friction * d.friction)
        assert 0.7 <= d.mass <= 1.3 and 0.7 <= d.friction <= 1.3 and d.mass != 1.0
    finally:
        e.close()
    e = _rb_env(perturb="gains=0.5:5")
    try:
        g = set()
        for s in range(6):
            e.reset(seed=s)
            g.add(round(e.backend.ctrl.cfg.kp / 3000.0, 6))
        assert len(g) == 6 and min(g) >= 0.5 and max(g) <= 5
    finally:
        e.close()


def test_rb_stiff_gains_get_a_finer_physics_step_and_stop_after_a_move():
    """x5 gains (kd 1500 N s/m) ran away at ~0.1 m/s after a move when integrated at 200 Hz (kd * dt 7.5 kg against
    the tool's few kg); the backend now steps them at 400 Hz and the arm stops as it does with the sim's gains."""
    import sim
    assert [sim.physics_substeps(kd) for kd in (300.0, 750.0, 1500.0, 3300.0)] == [2, 2, 4, 9]
    moved = []
    for g, substeps in (("1", 2), ("5", 4)):
        e = _rb_env(perturb=f"gains={g}")
        try:
            e.reset(seed=0)
            b = e.backend
            assert b.substeps == substeps and np.isclose(b.p.getPhysicsEngineParameters()["fixedTimeStep"],
                                                         1.0 / (100 * substeps))
            assert np.isclose(b.ctrl.alpha, 1 - 0.9 ** (1 / substeps))   # the low-pass keeps its 100 Hz constant
            x0 = b.state().pos.copy()
            for t in range(10):
                e.step(np.array([1.0 if t < 4 else 0.0, 0, 0, 0, 0, 0, 0]))
            st = b.state()
            assert np.linalg.norm(st.lin_vel) < 2e-3 and np.linalg.norm(st.ang_vel) < 2e-2, (g, st.lin_vel)
            moved.append(st.pos[0] - x0[0])
        finally:
            e.close()
    assert moved[0] > 0.02 and abs(moved[1] - moved[0]) < 0.003, moved   # the same move along +x, then still


def test_rb_latency_delays_the_action_one_tick():
    e = _rb_env(perturb="latency=1")
    try:
        e.reset(seed=0)
        b = b0 = e.backend
        assert not b.pump
        old = b.ctrl.target_pos.copy()
        new = old + np.array([0.0, 0.0, 0.01])
        b.set_target(new, b.ctrl.target_quat)
        b.suction(1.0)
        b.advance(1)
        assert np.array_equal(b.ctrl.target_pos, old) and not b.pump      # tick 1: the old target, no grip yet
        b.advance(1)
        assert np.array_equal(b0.ctrl.target_pos, new) and b.pump         # tick 2: the new target, the grip
    finally:
        e.close()


def test_rb_stale_frame_is_the_previous_observation():
    acts = [np.array([0.3, -0.2, 0.8, 0, 0, 0.5, 0], np.float32)] * 3
    runs = []
    for spec in ("", "stale"):
        e = _rb_env(obs=("state", "depth"), perturb=spec)
        try:
            obs = [e.reset(seed=7)[0]] + [e.step(a)[0] for a in acts]
        finally:
            e.close()
        runs.append(obs)
    clean, stale = runs
    assert np.array_equal(stale[0]["depth"], clean[0]["depth"])
    for t in (1, 2, 3):
        assert np.array_equal(stale[t]["depth"], clean[t - 1]["depth"])          # one control step old
        assert np.array_equal(stale[t]["state"], clean[t]["state"])              # the state is fresh
    assert not np.array_equal(clean[2]["depth"], clean[3]["depth"])


def test_rb_extrinsics_move_the_fused_points_and_clean_is_bit_identical():
    out = {}
    for spec in (None, "clean", "extrinsics=0", "extrinsics=2"):
        e = _rb_env(obs=("state", "voxel"), perturb=spec)
        try:
            o = [e.reset(seed=3)[0]]
            o += [e.step(np.array([0, 0, 1.0, 0, 0, 0, 0], np.float32))[0] for _ in range(3)]
        finally:
            e.close()
        out[spec] = o
    for spec in ("clean", "extrinsics=0"):
        assert all(np.array_equal(a[k], b[k]) for a, b in zip(out[None], out[spec]) for k in ("state", "voxel"))
    moved = [int((a["voxel"] != b["voxel"]).sum()) for a, b in zip(out[None], out["extrinsics=2"])]
    assert min(moved) > 50, moved
    assert all(np.array_equal(a["state"], b["state"]) for a, b in zip(out[None], out["extrinsics=2"]))


def test_rb_stats_match_scipy():
    import scipy.stats as ss

    import stats
    for k in (0, 1, 15, 29, 30):
        ci = ss.binomtest(k, 30).proportion_ci(method="wilson")
        assert np.allclose(stats.wilson(k, 30), (ci.low, ci.high), atol=1e-12)
    x = np.random.default_rng(0).random(17)
    assert np.isclose(stats.iqm(x), ss.trim_mean(x, 0.25)) and stats.iqm([1, 2, 3, 100]) == 2.5
    lo, hi = stats.bootstrap_ci([0.8, 0.9, 1.0], n_boot=4000)
    assert 0.8 <= lo < 0.9 < hi <= 1.0 and stats.bootstrap_ci([0.5] * 3) == (0.5, 0.5)
    assert stats.fmt_rate(30, 30) == "100.0 [88.6, 100.0]"
    with pytest.raises(ValueError):
        stats.wilson(3, 2)


def test_rb_evaluate_seed_groups_and_suite_table():
    import evaluate
    assert evaluate.seed_group("runs/sac-depth-depth-pretrained-frozen-s2") == "sac-depth-depth-pretrained-frozen"
    assert evaluate.seed_group("out/bt_seen-s3.json") == "bt_seen" and evaluate.seed_group("expert") == "expert"

    def res(k, n=10):
        return {"success_rate": k / n, "episodes": n, "rows": [{"success": i < k} for i in range(n)]}
    t = evaluate.seeds_table([("d-s1", res(8), res(6)), ("d-s2", res(10), res(7)), ("d-s3", res(9), None)])
    row = [ln for ln in t.splitlines() if ln.startswith("| d |")][0]
    assert "| 3 |" in row and "90.0 [" in row and "65.0 [" in row
    cells = [dict(policy="bt", perturb=sp, boxes="seen", result=res(k)) for sp, k in (("clean", 9), ("gains=5", 3))]
    t = evaluate.suite_table(cells, ("bt",), ("clean", "gains=5"), ("seen",))
    assert "| `gains=5` | 30.0 [10.8, 60.3] |" in t and "BT: seen" in t


def test_rb_sensitivity_extrinsics_move_only_the_fused_grid(capsys):
    """--sensitivity replays the expert under camera perturbations: the extrinsics error reaches the fused voxel grid
    (and the two 3-D trunks) but not the per-camera depth and RGB images; a stale frame changes the images too."""
    import evaluate
    args = evaluate.parse_args(["--episodes", "1", "--no-progress"])
    ext, stale = evaluate.input_sensitivity("seen", args, ("extrinsics=2", "stale"))
    assert ext["depth_change"] == ext["rgb_change"] == ext["trunk_depth"] == ext["trunk_rgb"] == 0.0
    assert ext["voxel_change"] > 0.1 and ext["trunk_voxel"] > 0.01 and ext["trunk_pointnet"] > 0.01, ext
    assert stale["depth_change"] > 1.0 and stale["trunk_depth"] > 0.0 and stale["voxel_change"] > 0.1, stale
    assert "| `extrinsics=2` | " in evaluate.sensitivity_table([ext, stale])
    with pytest.raises(SystemExit):
        evaluate.input_sensitivity("seen", args, ("gains=2",))
    assert "--sensitivity: gains is not a camera perturbation" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--sensitivity", "stale", "--perturb", "stale", "--episodes", "1"])
    assert "--sensitivity compares its own specs" in capsys.readouterr().err


def test_rb_sensitivity_sensor_noise_reaches_only_its_dims(capsys):
    """--sensitivity sensor replays the expert under sensor perturbations: F/T noise changes the six F/T dims and not
    the gripper's, the pressure noise the reverse; the tared bias leaves the reading as it was; and Fz, which carries
    the contact and the load, keeps a clean spread above the noise where the other F/T dims do not."""
    import evaluate
    args = evaluate.parse_args(["--episodes", "2", "--no-progress"])
    spread, bias, ft, pres = evaluate.state_sensitivity("seen", args, ("ft_bias=3", "ft_noise=1", "pressure_noise=1"))
    f_t = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
    assert spread["Fz"] > 1.0 and all(bias[n] < 1e-6 for n in evaluate.SENSOR_DIMS), (spread, bias)
    assert all(ft[n] > 0 for n in f_t) and ft["pressure"] == ft["grip"] == 0.0, ft
    assert ft["Fz"] < 1.0 < min(ft["Fx"], ft["Fy"], ft["Tz"]), ft
    assert pres["pressure"] > 0 and all(pres[n] == 0.0 for n in f_t), pres
    assert "| `ft_noise=1` | 0.00 | 0.00 |" in evaluate.sensitivity_table([spread, bias, ft, pres])
    with pytest.raises(SystemExit):
        evaluate.state_sensitivity("seen", args, ("stale",))
    assert "--sensitivity: stale is not a sensor perturbation" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--sensitivity", "ft_noise=1;stale", "--episodes", "1"])
    assert "one kind per run (these are camera, sensor)" in capsys.readouterr().err


def test_rb_hard_boxes_load_and_bad_fields_are_one_line(tmp_path):
    import json

    import backend
    boxes = backend.load_boxes("boxes_hard.json")
    assert len(boxes) == 10 and {b.surface for b in boxes} == set(backend.SURFACES) - {"matte"} | {"matte"}
    assert any(b.neighbor_gap == 0.0 for b in boxes) and any(b.wrinkles > 0 for b in boxes)
    assert all(0.0002 <= t[3] <= 0.0005 for b in boxes for t in b.tapes)          # 0.2-0.5 mm steps
    assert all(0.0002 <= lb[4] <= 0.0005 for b in boxes for lb in b.labels)
    good = {"name": "b", "size": [0.2, 0.2, 0.1]}
    for bad, says in (({"surface": "shiny"}, "surface must be one of matte, textureless, dark, glossy"),
                      ({"tapes": [[0, 0, 0.048]]}, "tapes must be a list of [offset_m, yaw_deg, width_m, thick"),
                      ({"tapes": [[0, 0, 0.048, 0.01]]}, "tapes entry [0.0, 0.0, 0.048, 0.01]: width/size > 0"),
                      ({"wrinkles": 0.02}, "wrinkles must be a height range in 0..0.005 m"),
                      ({"neighbor_gap": -0.01}, "neighbor_gap must be in 0..0.05 m"),
                      ({"start_error": [0.02]}, "start_error must be (xy_m, deg) or null"),
                      ({"start_shift": [0.5, 0]}, "start_shift must be within 0.1 m")):
        path = tmp_path / "b.json"
        path.write_text(json.dumps([dict(good, **bad)]))
        with pytest.raises(ValueError, match=r"box 0: BoxSpec 'b': " + __import__("re").escape(says)) as ex:
            backend.load_boxes(str(path))
        assert "\n" not in str(ex.value)


def test_rb_seal_model_refuses_a_straddle_of_the_gap():
    import env
    e = env.BoxPickEnv(obs=("state",), boxes="boxes_hard.json")
    try:
        i = [b.name for b in e.boxes].index("dark_gap_1cm")
        spec = e.boxes[i]
        results = {}
        for where, dx in (("gap", 0.0), ("centre", -spec.start_shift[0])):   # tool x = box x at the start
            e.reset(seed=0, options={"box_index": i, "start_offset": [dx, 0, 0.0395, 0, 0, 0]})  # lip on the top
            b = e.backend
            nb = b.neighbor_ids[i]
            gap = (np.asarray(b.p.getBasePositionAndOrientation(nb)[0]) - b.privileged()["box_pos"])[:2]
            assert np.isclose(np.linalg.norm(gap), spec.size[0] + spec.neighbor_gap, atol=5e-4)
            results[where] = b.seal_check()
        assert results["gap"][:1] == (False,) and results["gap"][2] == "edge", results
        assert results["centre"][0], results
    finally:
        e.close()


def test_rb_hard_tier_puts_the_crease_and_the_tilt_under_a_blind_descent():
    import env
    e = env.BoxPickEnv(obs=("state",), boxes="boxes_hard.json")
    try:
        names = [b.name for b in e.boxes]
        for name in ("wrinkled_soft", "wrinkled_glossy_error"):                 # the estimate on a 3.4-3.6 mm crease
            i = names.index(name)
            spec = e.boxes[i]
            seals = {}
            for where, dx in (("estimate", 0.0), ("centre", -spec.start_shift[0])):
                e.reset(seed=0, options={"box_index": i, "start_offset": [dx, 0, 0.0395, 0, 0, 0]})  # lip on top
                seals[where] = e.backend.seal_check()
            assert not seals["estimate"][0] and seals["centre"][0], (name, seals)
        tilted = [b.name for b in e.boxes if b.tilt >= 8]
        assert len(tilted) == 4 and all(e.boxes[names.index(n)].neighbor_gap is None for n in tilted)
    finally:
        e.close()


def test_rb_hard_surfaces_hole_only_the_top_and_start_error():
    import surfaces
    rng = np.random.default_rng(0)
    z = np.full((64, 64), 0.15, np.float32)
    z[:, 40:] = 0.20                                                           # the top (near) beside the floor
    top = np.zeros_like(z, bool)
    top[:, :40] = True
    tape = np.zeros_like(top)
    tape[:, 10:20] = True
    out = surfaces.surface_failures(z, top, tape, "dark", rng)
    assert np.all(out[:, 41:] == z[:, 41:])                                     # the floor keeps its depth
    lost = (out[:, :39] == 0).mean()
    assert 0.3 < lost < 0.6 and (out[:, 10:20] == 0).mean() > lost              # holes, more on the tape
    mixed = out[:, 39:41][(out[:, 39:41] > 0.151) & (out[:, 39:41] < 0.199)]
    assert mixed.size > 5                                                       # flying pixels at the edge
    assert np.array_equal(surfaces.surface_failures(z, top, np.zeros_like(top), "matte", rng), z)
    h = surfaces.wrinkle_heights("w", 0.003)
    assert h.shape == surfaces.WRINKLE_TILES and h[2, 1] == 0 and h.min() >= -0.003 and len(np.unique(h)) == 15
    import env
    e = env.BoxPickEnv(obs=("state",), boxes="boxes_hard.json")
    try:
        i = [b.name for b in e.boxes].index("big_start_error")
        errs = [e._start_error(i, {}) for _ in range(200)]
        xy = np.array([d[0][:2] for d in errs])
        ang = np.degrees(np.array([d[1].as_rotvec() for d in errs]))
        assert np.abs(xy).max() <= 0.02 and np.abs(xy).max() > 0.018 and np.abs(ang).max() <= 10.0 + 1e-9
        assert np.abs(ang).max() > 9.5
    finally:
        e.close()

def test_rb_train_randomize_reaches_only_the_training_env():
    import train
    cfg = train.TrainConfig(obs="state", randomize="default")
    tr, ev = train.make_env(cfg, "seen", 0, randomize=True), train.make_env(cfg, "seen", 0)
    try:
        assert set(tr.unwrapped.perturb) >= {"ft_bias", "gains", "latency"} and ev.unwrapped.perturb == {}
        tr.reset(seed=1)
        assert tr.unwrapped.draw is not None and 0.5 <= tr.unwrapped.backend.ctrl.cfg.kp / 3000.0 <= 5
    finally:
        tr.close()
        ev.close()


def test_rb_randomize_demos_records_the_expert_under_the_spec_in_its_own_file(tmp_path, monkeypatch):
    """--randomize-demos: the demos are recorded under --randomize (each episode its own draw, here a 3 N F/T bias
    the zero removes and 1 N noise it does not), in a file keyed like --env-kw '{"perturb": SPEC}', the meta naming
    the spec; without it the demos stay clean. Given without --randomize, or with --demos, one BadConfig line."""
    import json

    import episodes
    import train
    monkeypatch.chdir(tmp_path)
    spec = "ft_bias=3,ft_noise=1"
    clean = train.config_for("sac-state", n_demos=2, randomize=spec)
    noisy = train.config_for("sac-state", n_demos=2, randomize=spec, randomize_demos=True)
    via_kw = train.config_for("sac-state", n_demos=2, env_kw=json.dumps({"perturb": spec}))
    assert train.default_demo_path(clean) == os.path.join("demos", "state_2.npz")
    assert train.default_demo_path(noisy) == train.default_demo_path(via_kw) != train.default_demo_path(clean)
    os.makedirs("demos")
    d = {}
    for name, cfg in (("clean", clean), ("noisy", noisy)):
        d[name] = episodes.load_demos(train.record_demos(cfg, train.default_demo_path(cfg)))
    assert d["noisy"]["meta"]["env"] == {"obs": ["state"], "perturb": spec}
    assert "perturb" not in d["clean"]["meta"]["env"]
    train.check_demo_meta(noisy, train.default_demo_path(noisy), d["noisy"]["meta"])    # found again, not re-recorded
    with pytest.raises(ValueError, match="env kwargs"):
        train.check_demo_meta(noisy, train.default_demo_path(noisy), d["clean"]["meta"])
    force = {k: v["obs"]["state"][:, 9:12] for k, v in d.items()}                 # the F/T force in the start frame
    assert min(len(f) for f in force.values()) > 5
    # the expert starts in free air: clean F/T reads ~0 before contact, the noisy one carries its 1 N noise
    assert np.abs(force["clean"][:3]).max() < 0.2 and np.abs(force["noisy"][:3]).max() > 0.3
    for bad, msg in ((dict(randomize_demos=True), "give --randomize SPEC too"),
                     (dict(randomize=spec, randomize_demos=True, demos="demos/state_2.npz"), "takes no --demos")):
        with pytest.raises(train.BadConfig, match=msg):
            train.check_config(train.config_for("sac-state", **bad))
# ==== end robustness ====


# ==== hardening: inputs, fuzz ====
import json as _hd_json  # noqa: E402
import subprocess as _hd_sp  # noqa: E402
import sys as _hd_sys  # noqa: E402


def test_harden_reset_options_refused_by_name_before_any_ik(monkeypatch):
    """Every reset option is checked first: one ValueError naming it, and a NaN start offset never reaches pybullet's
    IK (it hung there). Valid options give the numbers they gave (np types and lists alike)."""
    import sim
    env = _env_mod()
    e = env.BoxPickEnv(obs=("state",), seed=0)
    ref, _ = e.reset(seed=0, options={"box_index": 2, "start_offset": [0.01, 0, 0, 0, 0, 0.3]})
    same, _ = e.reset(seed=0, options={"box_index": np.int64(2), "start_offset": np.array([0.01, 0, 0, 0, 0, 0.3])})
    assert np.array_equal(ref["state"], same["state"])
    calls = []
    monkeypatch.setattr(sim.SimBackend, "_ik", lambda self, *a: calls.append(a))
    bad = [({"start_offset": [float("nan"), 0, 0, 0, 0, 0]}, "reset: start_offset must be .*finite"),
           ({"start_offset": [0, 0, 0, 0, float("inf"), 0]}, "start_offset"),
           ({"start_offset": [0] * 5}, "start_offset"), ({"start_offset": "abcdef"}, "start_offset"),
           ({"start_offset": [0, 0, 0, True, 0, 0]}, "start_offset"),
           ({"start_offset": [0, 0, 0, 0, 0, 1e300]}, r"start_offset must have .*6\.28 rad"),
           ({"start_offset": [2.0, 0, 0, 0, 0, 0]}, r"start_offset must have \|dx\|"),
           ({"box_index": 1.0}, "box_index must be an integer"), ({"box_index": True}, "box_index must be an integer"),
           ({"box_index": "1"}, "box_index must be an integer"),
           ({"box_index": 10}, r"box_index 10 out of range 0\.\.9"),
           ({"box_index": -1}, "box_index -1 out of range"), ({"boxindex": 0}, "unknown option 'boxindex'"),
           ([0, 1], "options must be a dict")]
    for opts, msg in bad:
        with pytest.raises(ValueError, match=msg):
            e.reset(seed=0, options=opts)
    assert calls == []                                   # refused before the scene or the arm moved
    with pytest.raises(ValueError, match="SimBackend.reset: the start pose must be finite"):
        sim.SimBackend.reset(e.backend, [np.nan, 0, 0.3], [0, 0, 0, 1])   # the backend's own guard
    e.close()


def test_harden_env_numbers_and_closed_env():
    """BoxPickEnv's own numbers (a NaN start error would also reach the IK) and step/reset after close()."""
    env = _env_mod()
    for kw, msg in ((dict(start_xy_error=float("nan")), "start_xy_error must be a finite number >= 0, got nan"),
                    (dict(start_rot_error=-0.1), "start_rot_error must be"), (dict(start_xy_error="a"), "start_xy"),
                    (dict(rot_limit=[0.1, float("inf"), 0.2]), "rot_limit must be 3 finite numbers"),
                    (dict(rot_limit=[0.1, 0.1]), "rot_limit")):
        with pytest.raises(ValueError, match=msg):
            env.BoxPickEnv(obs=("state",), **kw)
    e = env.BoxPickEnv(obs=("state",), rot_limit=0.1, seed=0)     # one number: the same limit about each axis
    assert np.array_equal(e.rot_limit, [0.1, 0.1, 0.1])
    e.reset(seed=0)
    for bad in (None, "abcdefg", [0.0] * 6, [0, 0, 0, 0, 0, 0, float("nan")], [[0.0], [1.0]]):
        with pytest.raises(ValueError, match="step: action must be 7 finite numbers"):
            e.step(bad)
    e.close()
    with pytest.raises(RuntimeError, match=r"BoxPickEnv\.step: the env is closed"):
        e.step(np.zeros(7))
    with pytest.raises(RuntimeError, match=r"BoxPickEnv\.reset: the env is closed"):
        e.reset(seed=0)
    e.close()                                             # closing twice is fine


@pytest.mark.parametrize("field,value,msg", [
    ("mass", float("nan"), "mass must be a finite number, got nan"), ("size", [0.2, float("inf"), 0.1], "size"),
    ("size", [0.2, "x", 0.1], r"size must be 3 numbers .*each finite, got \[0\.2, 'x', 0\.1\]"),
    ("size", [0.2, 0.1], "size must be 3 numbers"), ("size", [0.2, -0.1, 0.1], "size must be 3 positive"),
    ("friction", "high", "friction must be a finite number, got 'high'"), ("friction", -0.1, "friction must be"),
    ("rigidity", 1.5, r"rigidity must be in 0\.\.1"), ("tilt", float("-inf"), "tilt"), ("dent", True, "dent"),
    ("color", [2, 0, 0], r"color must be \(r, g, b\), each in 0\.\.1"), ("color", "red", "color"),
    ("zip_ties", 3, "zip_ties must be a list"), ("zip_ties", [[0.0, None]], "zip_ties"),
    ("hole", [0, 0, 0.01], "hole must be"), ("hole", [0, 0, 0.0, 0.01], "hole must be"),
    ("name", 5, "name must be a non-empty string"), ("mass", 0, "mass must be > 0")])
def test_harden_box_json_field_named(tmp_path, field, value, msg):
    """A bad box field in a JSON box file (NaN and Infinity are JSON to Python): one ValueError naming the file, the
    box and the key."""
    env = _env_mod()
    box = {"name": "a", "size": [0.2, 0.2, 0.1], field: value}
    p = tmp_path / "boxes.json"
    p.write_text(_hd_json.dumps([box]))
    with pytest.raises(ValueError, match=r"boxes\.json: box 0: .*" + msg):
        env.load_boxes(str(p))
    with pytest.raises(ValueError, match=msg):
        env.BoxSpec(**box)


def test_harden_box_valid_fields_unchanged():
    """Valid specs keep their values: numbers as given, size/color/zip_ties/hole as float tuples."""
    env = _env_mod()
    b = env.BoxSpec("a", [1, 2, 3], mass=1, color=[0, 1, 0.5], zip_ties=[[0, 90]], hole=[0, 0, 1, 1], tilt=-80)
    assert b.size == (1.0, 2.0, 3.0) and b.mass == 1 and isinstance(b.mass, int) and b.color == (0.0, 1.0, 0.5)
    assert b.zip_ties == [(0.0, 90.0)] and b.hole == (0.0, 0.0, 1.0, 1.0) and b.tilt == -80
    assert [x.name for x in env.load_boxes("seen")] == [x.name for x in env.BOX_SETS["seen"]]


def test_harden_evaluate_env_kw_and_camera_noise_one_line(capsys):
    """evaluate.py: an unknown --env-kw key lists the valid ones; a key its own flags set, an out-of-range
    camera_noise, a bad env number, a non-JSON controller_cfg: each one line, exit 2, no traceback."""
    import evaluate
    cases = (('{"foo": 1}', "evaluate.py: error: --env-kw: unknown key 'foo' for backend 'pybullet' (valid: rot_limit, "
                            "start_xy_error, start_rot_error, camera_noise, perturb, ft_tare_samples, controller_cfg, "
                            "realtime)"),
             ('{"obs": ["state"]}', "evaluate.py: error: --env-kw: 'obs' is set by the script's own flag, not by "
                                    "--env-kw"),
             ('{"render_mode": "human"}', "evaluate.py: error: --env-kw: 'render_mode' is set by the script's own"),
             ('{"camera_noise": -1}', "evaluate.py: error: SimBackend: camera_noise must be a finite scale >= 0"),
             ('{"camera_noise": "loud"}', "evaluate.py: error: SimBackend: camera_noise must be a finite scale"),
             ('{"start_xy_error": "NaN"}', "evaluate.py: error: BoxPickEnv: start_xy_error must be a finite number"),
             ('{"controller_cfg": {}}', "evaluate.py: error: SimBackend: controller_cfg must be a "
                                        "controller.ControllerConfig"))
    for kw, want in cases:
        with pytest.raises(SystemExit) as ex:
            evaluate.main(["--policy", "bt", "--episodes", "1", "--env-kw", kw])
        err = capsys.readouterr().err.strip()
        assert ex.value.code == 2 and err.startswith(want) and len(err.splitlines()) == 1, (kw, err)
    env = _env_mod()
    assert set(env.env_kw_keys("pybullet")) == {"render_mode", "rot_limit", "start_xy_error", "start_rot_error",
                                                "camera_noise", "perturb", "ft_tare_samples", "controller_cfg",
                                                "realtime"}


def _hd_state_policy(tmp_path, **cfg_kw):
    torch, agents = _ag_setup()
    import files
    ag = agents.SACAgent(agents.AgentConfig(hidden=(16,), ensemble=2, **cfg_kw), "cpu")
    payload = agents.policy_payload("sac", ag, False)
    files.atomic_torch_save(payload, str(tmp_path / "policy.pt"))
    return torch, agents, payload


def test_harden_policy_file_odd_dicts_one_value_error(tmp_path, capsys):
    """agents.load_policy on a policy file holding an odd dict: one ValueError naming the file and what is wrong;
    evaluate.py prints it as one line."""
    torch, agents, good = _hd_state_policy(tmp_path)
    enc = {"net.w": torch.zeros(1)}
    odd = [({"policy": 3}, "'policy' is a int, not a dict"), ({"format": "x"}, "format 'x'"),
           ({**good, "actor": None}, "policy payload's 'actor' is a NoneType, not a dict"),
           ({k: v for k, v in good.items() if k not in ("agent", "actor")}, "policy payload lacks 'agent', 'actor'"),
           ({**good, "agent_config": [1]}, "'agent_config' is a list, not a dict"),
           ({**good, "agent_config": {**good["agent_config"], "hidden": "big"}}, "policy does not load"),
           ({**good, "agent_config": {**good["agent_config"], "state_mask": "nope"}}, "policy does not load"),
           ({**good, "encoder": enc}, r"policy does not load \(RuntimeError: Error\(s\) in loading state_dict"),
           ({**good, "actor": {"x": torch.zeros(2)}}, "policy does not load")]
    for i, (payload, msg) in enumerate(odd):
        path = tmp_path / f"odd{i}.pt"
        torch.save(payload, str(path))
        with pytest.raises(ValueError, match=rf"odd{i}\.pt: .*{msg}") as ex:
            agents.load_policy(str(path))
        assert "\n" not in str(ex.value)
    import evaluate
    with pytest.raises(SystemExit):
        evaluate.main(["--policy", str(tmp_path / "odd0.pt"), "--episodes", "1"])
    err = capsys.readouterr().err.strip()
    assert err.startswith("evaluate.py: error: --policy") and "odd0.pt" in err and len(err.splitlines()) == 1


def test_harden_policy_evaluates_fp64_by_default_and_bf16_only_when_asked(monkeypatch, tmp_path, capsys):
    """agents.load_policy computes in float64 unless asked (precision fp32 / bf16 / run = evaluate.py --precision),
    even where bf16 would run natively (here faked: fast._CPU_BF16 = True); the fp64 action is float32 and within
    float32 rounding of the fp32 one (the same function); train.py evaluates a snapshot of the training agent in fp64
    (agents.snapshot_policy) however the agent trains."""
    import fast
    torch, agents = _ag_setup()
    path = "policies/drq-voxel.pt"
    e = _env_mod().BoxPickEnv(obs=("state", "voxel"), seed=0)
    obs, _ = e.reset(seed=0, options={"box_index": 0})
    e.close()
    o = {k: torch.as_tensor(obs[k][None]) for k in ("state", "voxel")}
    monkeypatch.setattr(fast, "_CPU_BF16", False)          # a CPU without native bf16
    plain = agents.load_policy(path)
    assert plain.precision == "fp64" and all(p.dtype == torch.float64 for p in plain.encoder.parameters())
    want_a = plain.act(obs)
    want_f = agents.load_policy(path, precision="fp32").encoder(o)
    assert want_a.dtype == np.float32 and want_f.dtype == torch.float32
    assert np.abs(want_a - agents.load_policy(path, precision="fp32").act(obs)).max() < 1e-5
    monkeypatch.setattr(fast, "_CPU_BF16", True)           # a CPU with it
    assert np.array_equal(agents.load_policy(path).act(obs), want_a)
    assert torch.equal(agents.load_policy(path, precision="fp32").encoder(o), want_f)
    auto = agents.load_policy(path, precision="run")        # the run's config: bf16 wherever native
    assert auto.cfg.bf16 is None and not torch.equal(auto.encoder(o), want_f)
    assert not torch.equal(agents.load_policy(path, precision="bf16").encoder(o), want_f)
    with pytest.raises(ValueError, match="precision must be one of fp64, fp32, bf16, run"):
        agents.load_policy(path, precision="fp16")
    agent = agents.make_agent("drq", auto.cfg, seed=0)
    agent.encoder.load_state_dict(auto.encoder.state_dict())
    agent.actor.load_state_dict(auto.actor.state_dict())
    snap = agents.snapshot_policy("drq", agent)
    assert snap.precision == "fp64" and snap.sym is None and np.array_equal(snap.act(obs), want_a)
    assert agent.encoder.net.amp is None and next(agent.actor.parameters()).dtype == torch.float32   # untouched
    # evaluate.py: fp64 unless --precision says otherwise, and an fp32 / bf16 number names the CPU
    _hd_state_policy(tmp_path)
    import evaluate
    for flags, want in (([], "fp64"), (["--precision", "fp32"], "fp32 on "), (["--precision", "bf16"], "bf16 on ")):
        evaluate.main(["--policy", str(tmp_path), "--episodes", "1", "--no-progress",
                       "--json", str(tmp_path / "r.json")] + flags)
        res = _hd_json.loads((tmp_path / "r.json").read_text())
        assert res["precision"].startswith(want), res["precision"]
    out = capsys.readouterr().out
    assert out.count("precision: bf16 on ") == 1 and out.count("precision: fp32 on ") == 1 and "(native bf16)" in out
    # --precision auto (the default): fp64 in the sim, fp32 on the real arm (the 10 Hz control period)
    assert evaluate.parse_args(["--policy", "bt"]).precision == "fp64"
    assert evaluate.parse_args(["--policy", "bt", "--backend", "real"]).precision == "fp32"
    assert evaluate.parse_args(["--policy", "bt", "--backend", "real", "--precision", "fp64"]).precision == "fp64"


_ACTS_CODE = """import sys, numpy as np, agents
d = np.load(sys.argv[1])
obs = [{k: d[k][i] for k in ("state", "voxel", "depth")} for i in range(len(d["state"]))]
out = {}
for name in ("drq-voxel", "rlpd-voxel-frozen-sym-dr-fz", "rlpd-depth-frozen-dr"):
    for precision in ("fp64", "fp32"):
        pol = agents.load_policy("policies/" + name + ".pt", precision=precision)
        out[name + "." + precision] = np.stack([pol.act({k: o[k] for k in pol.cfg.obs_keys}) for o in obs])
np.savez(sys.argv[2], **out)
"""


def test_harden_fp64_policy_acts_the_same_whatever_kernels_the_cpu_picks(tmp_path):
    """The fp64 policies' actions are bit for bit the same when torch, oneDNN and MKL are held to their AVX2 kernels
    (ATEN_CPU_CAPABILITY, ONEDNN_MAX_CPU_ISA, MKL_ENABLE_INSTRUCTIONS), as a CPU without AVX-512 runs them: the
    voxel and depth policies on observations of 6 starts and their first steps. On an AVX-512 CPU the fp32 actions
    differ there (so the kernels did change); on an AVX2-only one both runs use the same kernels."""
    env_mod = _env_mod()
    e = env_mod.BoxPickEnv(obs=("state", "voxel", "depth"), seed=0)
    rows = []
    for i in range(6):
        o, _ = e.reset(seed=i, options={"box_index": i})
        rows.append(o)
        for _ in range(2):
            o, *_ = e.step(e.action_space.sample() * 0.5)
            rows.append(o)
    e.close()
    np.savez(tmp_path / "obs.npz", **{k: np.stack([r[k] for r in rows]) for k in ("state", "voxel", "depth")})
    here = os.path.dirname(os.path.abspath(__file__))
    acts = []
    for extra in ({}, {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}):
        out = tmp_path / f"acts{len(acts)}.npz"
        env = {**os.environ, "OMP_NUM_THREADS": "1", **extra}
        r = _hd_sp.run([_hd_sys.executable, "-c", _ACTS_CODE, str(tmp_path / "obs.npz"), str(out)], cwd=here,
                       env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        acts.append(dict(np.load(out)))
    for name, a in acts[0].items():
        assert a.shape == (18, 7) and np.isfinite(a).all() and a.std(0).max() > 0, name
        if name.endswith(".fp64"):
            assert np.array_equal(a, acts[1][name]), (name, np.abs(a - acts[1][name]).max())
            assert np.abs(a - acts[0][name[:-5] + ".fp32"]).max() < 1e-5, name   # the same function
    avx512 = False
    if os.path.exists("/proc/cpuinfo"):       # Linux; elsewhere the fp32 check is skipped
        with open("/proc/cpuinfo") as f:
            avx512 = " avx512f" in f.read()
    if avx512:
        assert any(not np.array_equal(a, acts[1][n]) for n, a in acts[0].items() if n.endswith(".fp32"))


def test_harden_env_creation_prints_nothing_to_stdout():
    """pybullet's 'argv[0]=' line (its C side, on a connect with an options string) is gone: creating, resetting,
    stepping and closing envs writes nothing to fd 1."""
    code = ("import env\nfor k in ('state', 'voxel'):\n    e = env.BoxPickEnv(obs=(k,))\n    e.reset(seed=0)\n"
            "    e.step([0] * 7)\n    e.close()\n")
    r = _hd_sp.run([_hd_sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                   cwd=os.path.dirname(os.path.abspath(__file__)))
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and "argv[0]=" not in r.stderr


# -- the fuzz test: random box JSONs, reset options and actions -> a valid episode or one ValueError naming the field
_HD_FUZZ_WORKER = r'''
import json, os, sys, tempfile, traceback
import numpy as np
import env
out = os.fdopen(int(sys.argv[1]), "w")
tmp = tempfile.mkdtemp()
for line in sys.stdin:
    case = json.loads(line)
    path = os.path.join(tmp, "boxes.json")
    with open(path, "w") as f:
        json.dump(case["boxes"], f)
    res, e = None, None
    try:
        e = env.BoxPickEnv(obs=("state",), boxes=path, seed=0)
        o, _ = e.reset(seed=case["seed"], options=case["options"])
        ok = bool(np.all(np.isfinite(o["state"])))
        n = 0
        for a in case["actions"]:
            o, r, term, trunc, _ = e.step(a)
            n += 1
            ok = ok and bool(np.all(np.isfinite(o["state"]))) and bool(np.isfinite(r))
            if term or trunc:
                break
        res = ["ok", n, ok]
    except ValueError as x:
        res = ["ValueError", str(x)]
    except Exception as x:
        res = ["other", f"{type(x).__name__}: {x}", traceback.format_exc()]
    finally:
        if e is not None:
            e.close()
    out.write(json.dumps(res) + "\n")
    out.flush()
'''


class _HdFuzzWorker:
    """One python process that runs fuzz cases one by one (env imported once); a case that takes longer than
    `timeout` s is a hang: the process is killed and the case reported."""

    def __init__(self, timeout=20.0):
        import queue
        import threading
        self.timeout, self.q = timeout, queue.Queue()
        r, w = os.pipe()              # results on their own pipe: pybullet's C side may print to stdout
        self.proc = _hd_sp.Popen([_hd_sys.executable, "-c", _HD_FUZZ_WORKER, str(w)], stdin=_hd_sp.PIPE,
                                 stdout=_hd_sp.DEVNULL, stderr=_hd_sp.DEVNULL, text=True, pass_fds=(w,),
                                 cwd=os.path.dirname(os.path.abspath(__file__)))
        os.close(w)
        self.res = os.fdopen(r)
        threading.Thread(target=lambda: [self.q.put(ln) for ln in self.res], daemon=True).start()

    def run(self, case):
        import queue
        self.proc.stdin.write(_hd_json.dumps(case) + "\n")
        self.proc.stdin.flush()
        try:
            return _hd_json.loads(self.q.get(timeout=self.timeout))
        except queue.Empty:
            self.close()
            return ["hang", f"no answer in {self.timeout} s"]

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _hd_strategies():
    """-> strategy of (case, bad, first_bad): case = {"boxes", "seed", "options", "actions"} as JSON, bad = the
    names a ValueError may name at the env's creation or reset (boxes are checked first, then the options), first_bad
    = the index of the first bad action (None: all valid)."""
    from hypothesis import strategies as st
    fin = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    junk = st.sampled_from([float("nan"), float("inf"), float("-inf"), "x", None, True, [], {}])
    vec = lambda n, lo, hi: st.lists(fin(lo, hi), min_size=n, max_size=n)
    rarely = st.sampled_from([False] * 5 + [True])         # hypothesis shrinks towards the first: valid
    good = {"size": vec(3, 0.05, 0.4), "mass": fin(0.05, 3.0), "color": vec(3, 0.0, 1.0), "friction": fin(0.0, 1.5),
            "rigidity": fin(0.0, 1.0), "dent": fin(0.0, 0.02), "tilt": fin(-30.0, 30.0),
            "zip_ties": st.lists(st.tuples(fin(-0.05, 0.05), fin(-180.0, 180.0)).map(list), max_size=2),
            "hole": st.one_of(st.none(), st.tuples(fin(-0.03, 0.03), fin(-0.03, 0.03), fin(0.005, 0.04),
                                                   fin(0.005, 0.04)).map(list))}
    bad_of = {"size": st.one_of(junk, vec(2, 0.1, 0.2), vec(3, -1.0, 0.0), st.lists(junk, min_size=3, max_size=3)),
              "mass": st.one_of(junk, fin(-5.0, 0.0)), "color": st.one_of(junk, vec(3, 1.01, 5.0), vec(4, 0, 1)),
              "friction": st.one_of(junk, fin(-5.0, -0.01)), "rigidity": st.one_of(junk, fin(1.01, 9.0)),
              "dent": st.one_of(junk, fin(-1.0, -0.001)), "tilt": junk,
              "zip_ties": st.one_of(st.sampled_from([3, "x", {}, [[0.0]], [[0.0, None]], [[float("nan"), 0.0]]])),
              "hole": st.one_of(st.sampled_from([float("nan"), "x", True, [], {}]), vec(3, 0.0, 0.1),
                                vec(4, -0.1, 0.0)),
              "name": st.sampled_from(["", 5, None, [], True])}

    @st.composite
    def box(draw, i):
        d, bad = {"name": f"box{i}", "size": draw(good["size"])}, set()
        for k in ("mass", "color", "friction", "rigidity", "zip_ties", "hole", "dent", "tilt"):
            if draw(st.booleans()):
                d[k] = draw(good[k])
        if d.get("hole") is not None and d.get("dent", 0) > 0:
            del d["dent"]                                   # either a hole or a dent
        if draw(rarely):                                      # some boxes get a bad field
            how = draw(st.sampled_from(sorted(bad_of) + ["unknown", "missing"]))
            if how == "unknown":
                d[draw(st.sampled_from(["colour", "weight", "Size"]))] = 1.0
                bad.add(next(k for k in d if k not in good and k != "name"))
            elif how == "missing":
                del d["size"]
                bad.add("size")
            else:
                d[how] = draw(bad_of[how])
                bad.add(how)
        return d, bad

    @st.composite
    def case(draw):
        boxes = [draw(box(i)) for i in range(draw(st.integers(1, 3)))]
        bad = set().union(*(b for _, b in boxes))
        n, obad, opts = len(boxes), set(), None
        kind = "bad" if draw(rarely) else draw(st.sampled_from(["good", "none"]))
        if kind != "none":
            opts = {}
            if draw(st.booleans()):
                opts["box_index"] = draw(st.integers(0, n - 1))
            if draw(st.booleans()):
                opts["start_offset"] = draw(vec(3, -0.02, 0.02)) + draw(vec(3, -0.2, 0.2))
        if kind == "bad":
            what = draw(st.sampled_from(["box_index", "start_offset", "unknown", "options"]))
            if what == "box_index":
                opts["box_index"] = draw(st.one_of(junk, st.sampled_from([n, -1, 1.5, "0"])))
            elif what == "start_offset":
                off = draw(vec(6, -0.02, 0.02))
                off[draw(st.integers(0, 5))] = draw(junk)
                opts["start_offset"] = draw(st.one_of(st.just(off), vec(5, 0, 0.01), junk,
                                                      st.just([5.0, 0, 0, 0, 0, 0])))
            elif what == "unknown":
                opts[draw(st.sampled_from(["box", "offset", "seed"]))] = 0
            else:
                opts = draw(st.sampled_from([[0], "box_index", 3]))
            obad = {what}
        actions, first_bad = [], None
        for t in range(5):
            if draw(rarely):
                actions.append(draw(st.one_of(junk, vec(6, -1, 1), st.just([0.0] * 6 + [float("nan")]),
                                              st.just(["a"] * 7))))
                first_bad = t if first_bad is None else first_bad
            else:
                actions.append(draw(vec(7, -1.5, 1.5)))
        return {"boxes": [b for b, _ in boxes], "seed": draw(st.integers(0, 2 ** 31 - 1)), "options": opts,
                "actions": actions}, bad or obad, first_bad

    return case()


def test_harden_fuzz_boxes_options_actions():
    """Property (hypothesis): random box JSONs (1-3 boxes, fields valid or not), reset options and 5 actions give
    either a valid episode (state obs, finite numbers; it may end before a bad action) or one ValueError naming a
    field that was bad: never a hang (each case under 20 s, in a worker process that is killed then) nor another
    exception. FUZZ_EXAMPLES sets the number of cases (CI: 60, a fixed sequence; FUZZ_RANDOM=1: a new one each run)."""
    from hypothesis import HealthCheck, given, settings
    worker = _HdFuzzWorker()
    seen = {"ok": 0, "ValueError": 0}

    @settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, database=None,
              derandomize=not os.environ.get("FUZZ_RANDOM"), suppress_health_check=list(HealthCheck))
    @given(_hd_strategies())
    def prop(cw):
        case, bad, first_bad = cw
        res = worker.run(case)
        assert res[0] in ("ok", "ValueError"), f"{res}\ncase: {_hd_json.dumps(case)}"
        seen[res[0]] += 1
        if not bad and first_bad is not None and res[0] == "ok":
            assert res[1] <= first_bad and res[2], f"a bad action was taken: {res}\ncase: {_hd_json.dumps(case)}"
        elif bad or first_bad is not None:
            bad = bad or {"action"}
            assert res[0] == "ValueError", f"expected a ValueError naming one of {sorted(bad)}, got {res}"
            assert any(b in res[1] for b in bad), f"ValueError does not name {sorted(bad)}: {res[1]}"
        else:
            assert res[0] == "ok" and res[2], f"a valid case failed: {res}\ncase: {_hd_json.dumps(case)}"

    try:
        prop()
    finally:
        worker.close()
    assert seen["ok"] > 3 and seen["ValueError"] > 3, seen        # both outcomes were exercised


# ==== end hardening: inputs, fuzz ====

# ==== encoders ====
import warnings  # noqa: E402


def _enc_setup():
    import torch
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return torch


_ENC_SHAPES = {"resnet18": (128, 128, 3), "resnet10": (128, 128, 3), "depth": (2, 128, 128, 1),
               "depth-pretrained": (2, 128, 128, 1),
               "voxnet": (50, 50, 40), "voxnet-pretrained": (50, 50, 40), "pointnet": (50, 50, 40)}


def _enc_make(kind, **kw):
    import encoders
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return encoders.make_encoder(kind, allow_random=True, **kw)


def test_enc_shapes_every_encoder():
    torch = _enc_setup()
    import encoders
    for kind, tail in _ENC_SHAPES.items():
        for kw in ([{}, {"pooling": "spatial_learned_embeddings"}] if kind.startswith("resnet") else [{}]):
            enc = _enc_make(kind, **kw)
            hi = 2 if enc.obs_key == "voxel" else 256
            x = torch.randint(0, hi, (3, *tail), dtype=torch.uint8)
            y = enc(x)
            assert enc.obs_key == encoders.OBS_KEY[kind]
            assert y.shape == (3, enc.out_dim) and y.dtype == torch.float32 and torch.isfinite(y).all(), kind
            assert enc.out_dim == (256 if kind.startswith("depth") else 128)
            assert y.abs().max() <= 1.0  # tanh bottleneck
            with pytest.raises(ValueError, match=kind):
                enc(torch.zeros(3, 7, 7, dtype=torch.uint8))
    with pytest.raises(ValueError, match="voxnet-pretrained"):
        encoders.make_encoder("vit")


def test_enc_depth_encoder_is_shared_across_cameras():
    torch = _enc_setup()
    enc = _enc_make("depth").eval()
    a = torch.randint(0, 256, (2, 1, 128, 128, 1), dtype=torch.uint8)
    b = torch.randint(0, 256, (2, 1, 128, 128, 1), dtype=torch.uint8)
    y = enc(torch.cat([a, b], 1))                      # one module, camera 0 then camera 1
    y_swapped = enc(torch.cat([b, a], 1))
    assert torch.allclose(y[:, :128], y_swapped[:, 128:], atol=1e-5)
    assert torch.allclose(y[:, 128:], y_swapped[:, :128], atol=1e-5)


def test_enc_random_shift_3d_moves_single_voxel_by_drawn_shift():
    torch = _enc_setup()
    import encoders
    b = 16
    x = torch.zeros(b, 50, 50, 40, dtype=torch.uint8)
    pos = torch.tensor([25, 20, 12]) + torch.arange(b)[:, None] % 3
    x[torch.arange(b), pos[:, 0], pos[:, 1], pos[:, 2]] = 1
    y, d = encoders.random_shift_3d(x, pad=3, generator=torch.Generator().manual_seed(1), return_shift=True)
    assert d.shape == (b, 3) and d.abs().max() <= 3 and len(set(map(tuple, d.tolist()))) > 1  # per-sample shifts
    assert y.dtype == torch.uint8 and y.shape == x.shape and int(y.sum()) == b
    got = y.flatten(1).argmax(1)
    want = pos + d
    assert torch.equal(got, want[:, 0] * 2000 + want[:, 1] * 40 + want[:, 2])
    # same generator seed -> same shift; a voxel at the border shifted outward disappears (zero padding)
    y2 = encoders.random_shift_3d(x, pad=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(y, y2)
    e = torch.zeros(64, 50, 50, 40, dtype=torch.uint8)
    e[:, 0, 0, 0] = 1
    ye, de = encoders.random_shift_3d(e, generator=torch.Generator().manual_seed(2), return_shift=True)
    assert torch.equal(ye.flatten(1).sum(1) == 1, (de >= 0).all(1))


def test_enc_random_shift_2d_moves_pixel_and_replicates_edges():
    torch = _enc_setup()
    import encoders
    for lead in ((8,), (8, 2)):
        x = torch.zeros(*lead, 32, 32, 3, dtype=torch.uint8)
        x[..., 16, 10, :] = 255
        y, d = encoders.random_shift_2d(x, pad=4, generator=torch.Generator().manual_seed(3), return_shift=True)
        assert d.shape == (*lead, 2) and d.abs().max() <= 4 and y.shape == x.shape
        flat_y, flat_d = y.reshape(-1, 32, 32, 3), d.reshape(-1, 2)
        assert len(set(map(tuple, flat_d.tolist()))) > 1
        for yi, di in zip(flat_y, flat_d):
            assert yi[16 + di[0], 10 + di[1]].tolist() == [255] * 3 and int(yi.sum()) == 3 * 255
    # replicate padding: a vertical ramp shifted down by dy repeats its first row dy times
    ramp = torch.arange(32, dtype=torch.float32).view(1, 32, 1, 1).expand(16, 32, 32, 1)
    y, d = encoders.random_shift_2d(ramp, pad=4, generator=torch.Generator().manual_seed(4), return_shift=True)
    for yi, (dy, dx) in zip(y, d.tolist()):
        assert torch.equal(yi[:, 0, 0], (torch.arange(32) - dy).clamp(0, 31).float())


def test_enc_random_shift_cells_moves_feature_cell_and_replicates_edges():
    torch = _enc_setup()
    import encoders
    b = 32
    x = torch.zeros(b, 3, 10, 10, 8)
    x[:, :, 5, 4, 3] = torch.arange(1.0, 4.0).view(1, 3)                   # one hot cell, all channels
    y, d = encoders.random_shift_cells(x, pad=1, generator=torch.Generator().manual_seed(0), return_shift=True)
    assert d.shape == (b, 3) and d.abs().max() <= 1 and len(set(map(tuple, d.tolist()))) > 1 and y.shape == x.shape
    for yi, di in zip(y, d.tolist()):
        assert yi[:, 5 + di[0], 4 + di[1], 3 + di[2]].tolist() == [1.0, 2.0, 3.0] and float(yi.sum()) == 6.0
    # replicate padding along each axis: a ramp shifted by +1 repeats its first value, by -1 its last
    for axis, n in ((2, 10), (3, 10), (4, 8)):
        shape = [1, 1, 1, 1, 1]
        shape[axis] = n
        ramp = torch.arange(float(n)).view(shape).expand(b, 2, 10, 10, 8)
        y, d = encoders.random_shift_cells(ramp, pad=1, generator=torch.Generator().manual_seed(axis),
                                           return_shift=True)
        for yi, di in zip(y, d[:, axis - 2].tolist()):
            want = (torch.arange(n) - di).clamp(0, n - 1).float()
            assert torch.equal(yi.movedim(axis - 1, -1)[0, 0, 0], want)
    with pytest.raises(ValueError, match="expected"):
        encoders.random_shift_cells(torch.zeros(2, 10, 10, 8))


def test_enc_frozen_parts_get_no_grad_and_stay_fixed():
    torch = _enc_setup()
    for kind, frozen_names in (("resnet18", ["trunk"]), ("voxnet-pretrained", ["conv1", "ln0", "conv2"])):
        enc = _enc_make(kind).train()
        frozen = {n: p.detach().clone() for n, p in enc.named_parameters() if n.split(".")[0] in frozen_names}
        buffers = {n: b.clone() for n, b in enc.named_buffers() if "running" in n}
        trainable = {n: p.detach().clone() for n, p in enc.named_parameters() if p.requires_grad}
        assert frozen and trainable and not any(p.requires_grad for n, p in enc.named_parameters() if n in frozen)
        assert all(not getattr(enc, n).training for n in frozen_names) and enc.training
        opt = torch.optim.Adam([p for p in enc.parameters() if p.requires_grad], lr=1e-2)
        tail = _ENC_SHAPES[kind]
        x = torch.randint(0, 2 if kind.startswith("vox") else 256, (4, *tail), dtype=torch.uint8)
        enc(x).square().mean().backward()
        assert all(p.grad is None for n, p in enc.named_parameters() if n in frozen)
        opt.step()
        params = dict(enc.named_parameters())
        assert all(torch.equal(params[n], v) for n, v in frozen.items())
        assert all(torch.equal(b, dict(enc.named_buffers())[n]) for n, b in buffers.items())  # BN stats untouched
        assert any(not torch.equal(params[n], v) for n, v in trainable.items())


def _tv_resnet18_state_dict(torch):
    """A state_dict in torchvision's resnet18 key layout (as in resnet18-f37072fd.pth), made up here."""
    import encoders
    g = torch.Generator().manual_seed(5)
    sd = {k: torch.randn(v.shape, generator=g) if v.is_floating_point() else v.clone()
          for k, v in encoders.ResNetTrunk().state_dict().items()}
    sd = {k: (v.abs() + 0.5 if k.endswith("running_var") else v) for k, v in sd.items()}
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    assert "layer2.0.downsample.0.weight" in sd and "bn1.num_batches_tracked" in sd
    return sd


def test_enc_torchvision_resnet18_weights_load(tmp_path, monkeypatch):
    torch = _enc_setup()
    import encoders
    sd = _tv_resnet18_state_dict(torch)
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(sd, path)
    enc = encoders.make_encoder("resnet18", pretrained=str(path))
    got = enc.trunk.state_dict()
    assert all(torch.equal(got[k], sd[k]) for k in got) and len(got) == len(sd) - 2
    # from torch hub's cache when no path is given
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "hub_home"))
    (tmp_path / "hub_home" / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(sd, tmp_path / "hub_home" / "hub" / "checkpoints" / "resnet18-f37072fd.pth")
    enc = encoders.make_encoder("resnet18")
    assert torch.equal(enc.trunk.layer4[1].conv2.weight, sd["layer4.1.conv2.weight"])
    # a wrong file says which keys
    del sd["layer3.0.conv1.weight"]
    torch.save(sd, path)
    with pytest.raises(ValueError, match="layer3.0.conv1.weight"):
        encoders.make_encoder("resnet18", pretrained=str(path))


def test_enc_missing_weights_give_clear_error(tmp_path, monkeypatch):
    _enc_setup()
    import encoders
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(encoders, "WEIGHTS_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="resnet18-f37072fd.pth"):
        encoders.make_encoder("resnet18")
    with pytest.raises(FileNotFoundError, match="resnet10.pt"):
        encoders.make_encoder("resnet10")
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "nope.npz"))
    monkeypatch.setattr(encoders, "VOXNET_SIM_WEIGHTS", str(tmp_path / "none.pt"))
    with pytest.raises(FileNotFoundError, match="pretrain.py voxnet"):
        encoders.make_encoder("voxnet-pretrained")
    encoders._WARNED.clear()
    with pytest.warns(UserWarning, match="RANDOM"):
        encoders.make_encoder("resnet18", allow_random=True)
    with pytest.raises(ValueError, match="takes no pretrained weights"):
        encoders.make_encoder("voxnet", pretrained=str(tmp_path / "x.pt"))


def test_enc_bf16_autocast_close_to_fp32_and_returns_fp32():
    torch = _enc_setup()
    import fast
    if not fast.bf16_supported("cpu"):
        pytest.skip("CPU without native bf16: autocast stays off")
    x = torch.zeros(2, 50, 50, 40, dtype=torch.uint8)
    x[:, :, :, 20:22] = 1
    x[1, 30:, :, 18:] = 1
    for kind in ("voxnet", "depth"):
        enc = _enc_make(kind, amp=False).eval()
        inp = x if kind == "voxnet" else torch.randint(0, 256, (2, 2, 128, 128, 1), dtype=torch.uint8)
        ref = enc(inp)
        enc.amp = True
        with torch.no_grad():
            y = enc(inp)
        assert y.dtype == torch.float32 and (y - ref).abs().max() < 0.1 and not torch.equal(y, ref)



def test_enc_fast_conv_stride2_equals_the_plain_conv():
    """fast.Conv3dStride2 (VoxNet's conv1, k5) and fast.Conv2dStride2 (the depth CNN's first conv, k3, of depth / 255)
    are the plain stride-2 conv of x / input_divisor: exactly in fp32 (the same op), and under bf16 autocast, where
    they run over 2x2(x2) blocks, within 2 % of the output's largest magnitude (a few bf16 ulps), also on odd sizes,
    with the weight gradient within 2 % of the plain one's largest."""
    torch = _enc_setup()
    import fast
    cases = [(fast.Conv3dStride2, torch.nn.Conv3d, 5, (50, 50, 40), 1.0),
             (fast.Conv3dStride2, torch.nn.Conv3d, 5, (21, 18, 15), 1.0),
             (fast.Conv2dStride2, torch.nn.Conv2d, 3, (128, 128), 255.0),
             (fast.Conv2dStride2, torch.nn.Conv2d, 3, (33, 30), 255.0)]
    for fast_conv, plain_conv, k, size, divisor in cases:
        conv, plain = fast_conv(1, 8, k, input_divisor=divisor), plain_conv(1, 8, k, 2)
        with torch.no_grad():
            conv.bias.normal_()
        plain.load_state_dict(conv.state_dict())                     # the same parameters under the same keys
        assert conv.stride == plain.stride and conv.padding == plain.padding
        x = (torch.rand(3, 1, *size) < 0.1).to(torch.uint8) * (255 if divisor != 1.0 else 1)
        ref = plain(x.float() / divisor)                             # fp32, plain layout
        assert torch.equal(conv(x), plain(x.float().div(divisor)))
        with torch.autocast("cpu", torch.bfloat16):
            y = conv(x)
        assert y.shape == ref.shape and y.dtype == torch.bfloat16
        assert (y.float() - ref).abs().max() < 0.02 * ref.abs().max()   # a few bf16 ulps
        g = torch.randn_like(ref)
        (ref * g).sum().backward()
        with torch.autocast("cpu", torch.bfloat16):
            (conv(x).float() * g).sum().backward()
        assert (conv.weight.grad - plain.weight.grad).abs().max() < 0.02 * plain.weight.grad.abs().max()
    with pytest.raises(ValueError, match="1 input channel"):
        fast.Conv2dStride2(3, 8, 3)


def test_enc_fast_channel_layer_norm_equals_layer_norm():
    """fast.ChannelLayerNorm is LayerNorm over the channel axis of (B, C, ...): exactly in fp32; a bf16 input stays
    bf16, within 2 % of the largest output magnitude of the fp32 LayerNorm of the same (bf16-rounded) input."""
    torch = _enc_setup()
    import fast
    ln = fast.ChannelLayerNorm(6)
    with torch.no_grad():
        ln.weight.normal_()
        ln.bias.normal_()
    x = torch.randn(2, 6, 5, 4, 3) * 3 + 1
    plain = torch.nn.functional.layer_norm(x.movedim(1, -1), (6,), ln.weight, ln.bias, ln.eps).movedim(-1, 1)
    assert torch.equal(ln(x), plain)
    xb = x.to(torch.bfloat16)
    ref = torch.nn.functional.layer_norm(xb.float().movedim(1, -1), (6,), ln.weight, ln.bias, ln.eps).movedim(-1, 1)
    with torch.autocast("cpu", torch.bfloat16):
        y = ln(xb)
    assert y.dtype == torch.bfloat16 and y.shape == x.shape
    assert (y.float() - ref).abs().max() < 0.02 * ref.abs().max()


def test_enc_fast_trunk_cache_dtype_and_layout_are_exact(monkeypatch):
    """fast.to_cache_dtype stores a float32 tensor of bf16 values as bf16 inside bf16 autocast only, exactly;
    fast.from_cache gives back the float32 tensor in the conv layout; and with them a bf16 encoder's
    forward_from_trunk(encode_trunk(x)) equals forward(x) bit for bit (VoxNet at its stop-gradient point, the depth
    CNN after its SLE readout)."""
    torch = _enc_setup()
    import fast
    t = torch.randn(4, 8, 10, 10, 8).to(torch.bfloat16).float()  # as autocast max-pools bf16 conv outputs: fp32
    assert fast.to_cache_dtype(t) is t and not fast.bf16_autocast_on(t.device)
    with torch.autocast("cpu", torch.bfloat16):
        assert fast.bf16_autocast_on(t.device)
        c = fast.to_cache_dtype(t)
    assert c.dtype == torch.bfloat16 and torch.equal(c.float(), t)
    fmt = fast.channels_last_format(3)
    back = fast.from_cache(c, fmt)
    assert back.dtype == torch.float32 and torch.equal(back, t) and back.is_contiguous(memory_format=fmt)
    assert fast.channels_last_format(2) == torch.channels_last and fmt == torch.channels_last_3d
    assert fast.channels_last_format(3, on=False) == torch.contiguous_format
    import encoders
    monkeypatch.setattr(fast, "_CPU_BF16", True)                   # the bf16 path even where bf16 is emulated
    for enc, tail, hi in ((encoders.VoxNet((8, 8, 4), frozen=True, amp=True), (50, 50, 40), 2),
                          (encoders.DepthEncoder(num_cameras=1, frozen=True, amp=True), (1, 128, 128, 1), 256)):
        x = torch.randint(0, hi, (2, *tail), dtype=torch.uint8)
        with torch.no_grad():
            y = enc.eval()(x)
            trunk = enc.encode_trunk(x)
            assert trunk.dtype == torch.bfloat16, enc.kind
            assert torch.equal(enc.forward_from_trunk(trunk), y), enc.kind


def test_enc_state_dict_keys_are_the_shipped_files_keys():
    """The layers keep their names: the shipped weights' state_dicts have exactly the encoders' keys and shapes."""
    torch = _enc_setup()
    import encoders
    for kind, path in (("voxnet-pretrained", encoders.VOXNET_SIM_WEIGHTS),
                       ("depth-pretrained", encoders.DEPTH_SIM_WEIGHTS)):
        shipped = torch.load(path, weights_only=True)["state_dict"]
        own = encoders.make_encoder(kind).state_dict()
        assert list(own) == list(shipped), kind
        assert all(own[k].shape == shipped[k].shape for k in own), kind


def test_enc_voxnet_npz_and_pt_weights_load(tmp_path):
    torch = _enc_setup()
    import encoders
    rng = np.random.default_rng(0)
    z = {"voxnet/conv1/conv3d/kernel:0": rng.normal(size=(5, 5, 5, 1, 64)),
         "voxnet/conv1/conv3d/bias:0": rng.normal(size=64),
         "voxnet/conv2/conv3d/kernel:0": rng.normal(size=(3, 3, 3, 64, 64)),
         "voxnet/conv2/conv3d/bias:0": rng.normal(size=64),
         "voxnet/conv3/conv3d/kernel:0": rng.normal(size=(2, 2, 2, 64, 128)),
         "voxnet/conv3/conv3d/bias:0": rng.normal(size=128)}
    for i in (1, 2, 3):
        for k in ("beta", "gamma", "moving_mean", "moving_variance"):
            z[f"voxnet/conv{i}/batch_normalization/{k}:0"] = rng.normal(size=64 if i < 3 else 128)
    z = {k: v.astype(np.float32) for k, v in z.items()}
    np.savez(tmp_path / "c-11.npz", **z)
    enc = encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "c-11.npz"))
    k1 = z["voxnet/conv1/conv3d/kernel:0"]
    assert np.allclose(enc.conv1.weight[7, 0, 1, 2, 3].item(), k1[1, 2, 3, 0, 7])       # DHWIO -> OIDHW
    assert np.allclose(enc.conv2.weight[5, 9, 0, 1, 2].item(), z["voxnet/conv2/conv3d/kernel:0"][0, 1, 2, 9, 5])
    assert enc.conv3.weight.shape == (32, 64, 2, 2, 2)                                  # first 32 of 128
    assert np.allclose(enc.conv3.weight[31, 63, 1, 0, 1].item(), z["voxnet/conv3/conv3d/kernel:0"][1, 0, 1, 63, 31])
    assert np.allclose(enc.conv3.bias.detach().numpy(), z["voxnet/conv3/conv3d/bias:0"][:32])
    assert np.allclose(enc.ln0.bias.detach().numpy(), z["voxnet/conv1/batch_normalization/beta:0"])
    assert np.allclose(enc.ln1.weight.detach().numpy(), z["voxnet/conv2/batch_normalization/gamma:0"])
    # our .pt round trip (trunk layers; the Dense head starts fresh unless load_head)
    enc.save_pt(str(tmp_path / "v.pt"), meta={"note": "test"})
    enc2 = encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "v.pt"))
    sd1, sd2 = enc.state_dict(), enc2.state_dict()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1 if not k.startswith("head."))
    assert not torch.equal(sd1["head.0.weight"], sd2["head.0.weight"])
    bad = dict(z)
    del bad["voxnet/conv2/conv3d/bias:0"]
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="voxnet/conv2/conv3d/bias:0"):
        encoders.make_encoder("voxnet-pretrained", pretrained=str(tmp_path / "bad.npz"))


def test_enc_shipped_voxnet_weights_are_the_default():
    torch = _enc_setup()
    import encoders
    obj = torch.load(encoders.VOXNET_SIM_WEIGHTS, weights_only=True)
    assert obj["format"] == "suction-serl-voxnet-v1" and obj["widths"] == [64, 64, 32]
    meta = obj["meta"]
    # the command that made the shipped file, under its name then (pretraining is `python pretrain.py voxnet` now)
    assert meta["command"].startswith("python encoders.py pretrain-voxnet")
    assert meta["val_acc"] > meta["majority_baseline"]
    enc = encoders.make_encoder("voxnet-pretrained")              # no path: the shipped file
    assert torch.equal(enc.conv2.weight, obj["state_dict"]["conv2.weight"])
    assert torch.equal(enc.ln1.bias, obj["state_dict"]["ln1.bias"])


def test_enc_depth_pretraining_learns_and_the_frozen_depth_cnn_caches_exactly(tmp_path):
    """`pretrain.py depth`'s classifier learns a toy split; its weights load into depth-pretrained (convs + SLE, the
    Dense head fresh), where only the head trains and the replay buffers' trunk cache gives the full encoder's
    output."""
    torch = _enc_setup()
    import agents
    import encoders
    import pretrain
    import replay
    rng = np.random.default_rng(0)
    x = rng.integers(90, 110, (16, 2, 128, 128, 1)).astype(np.uint8)     # class 1: a raised block in both images
    y = np.arange(16) % 2
    x[y == 1, :, 40:88, 40:88] = 30
    enc, hist = pretrain.train_classifier(x, y, ["flat", "block"], encoder="depth", epochs=10, batch=4, lr=1e-3,
                                          val_frac=0.0, seed=0, progress=False)   # 40 steps: slow to start, then learns
    assert hist["loss"][-1] < 0.5 * hist["loss"][0] and hist["train_acc"][-1] > 0.9, hist
    enc.save_pt(str(tmp_path / "d.pt"), meta={"note": "test"})
    dp = encoders.make_encoder("depth-pretrained", pretrained=str(tmp_path / "d.pt"))
    sd, sd2 = enc.state_dict(), dp.state_dict()
    assert all(torch.equal(sd[k], sd2[k]) for k in sd if not k.startswith("head."))
    assert not torch.equal(sd["head.0.weight"], sd2["head.0.weight"])
    assert {n for n, p in dp.named_parameters() if p.requires_grad} == {n for n in sd2 if n.startswith("head.")}
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        encoders.make_encoder("depth-pretrained", pretrained=str(tmp_path / "nope.pt"))
    torch.save({"format": "something-else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="suction-serl-depth-v1"):
        encoders.make_encoder("depth-pretrained", pretrained=str(tmp_path / "bad.pt"))
    with pytest.raises(ValueError, match="depth images"):
        pretrain.train_classifier(x[:, 0], y, ["a", "b"], encoder="depth", epochs=1, progress=False)
    # in an agent: the trunk (convs + SLE) is cached per slot, equal to the full encoder; an update trains the head only
    cfg = agents.AgentConfig(obs_keys=("state", "depth"), encoder="depth-pretrained", pretrained=str(tmp_path / "d.pt"),
                             freeze_encoder=True, augment=False, ensemble=2, hidden=(16,), batch_size=4, lr=1e-2)
    ag = agents.SACAgent(cfg, "cpu")
    buf = replay.ReplayBuffer({"state": (27,), "depth": (2, 128, 128, 1)}, capacity=8, seed=0)
    imgs = {}
    for t in range(5):
        o = {"state": np.full(27, t, np.float32), "depth": x[t]}
        o2 = {"state": np.full(27, t + 0.5, np.float32), "depth": x[t + 8]}
        imgs[float(t)], imgs[t + 0.5] = x[t], x[t + 8]
        buf.add(o, np.zeros(7, np.float32), 0.0, o2, False, True)
    assert replay.attach_trunk_cache(ag, buf)
    b = buf.sample(16)["obs"]
    assert "depth" not in b and b["depth_trunk"].shape == (16, 2, 256)
    ag.encoder.eval()
    full = ag.encoder({"state": torch.as_tensor(b["state"]),
                       "depth": torch.as_tensor(np.stack([imgs[float(u)] for u in b["state"][:, 0]]))})
    cached = ag.encoder({k: torch.as_tensor(v) for k, v in b.items()})
    assert torch.allclose(full, cached, rtol=1e-5, atol=1e-5)
    before = {n: p.detach().clone() for n, p in ag.encoder.net.named_parameters()}
    ag.encoder.train()
    ag.update([replay.Sampler(buf, None, 4).sample() for _ in range(2)])
    now = dict(ag.encoder.net.named_parameters())
    assert all(torch.equal(now[n], v) for n, v in before.items() if not n.startswith("head."))
    assert not torch.equal(now["head.0.weight"], before["head.0.weight"])


def test_enc_shipped_depth_weights_are_the_default():
    torch = _enc_setup()
    import encoders
    obj = torch.load(encoders.DEPTH_SIM_WEIGHTS, weights_only=True)
    assert obj["format"] == "suction-serl-depth-v1" and (obj["num_cameras"], obj["image_size"]) == (2, 128)
    meta = obj["meta"]
    # the command that made the shipped file, under its name then (pretraining is `python pretrain.py depth` now)
    assert meta["command"].startswith("python encoders.py pretrain-depth")
    assert meta["val_acc"] > meta["majority_baseline"]
    enc = encoders.make_encoder("depth-pretrained")                # no path: the shipped file
    assert torch.equal(enc.convs[0].weight, obj["state_dict"]["convs.0.weight"])
    assert torch.equal(enc.pool[0].kernel, obj["state_dict"]["pool.0.kernel"])


def test_enc_pointnet_points_deterministic_and_empty_grid():
    torch = _enc_setup()
    enc = _enc_make("pointnet", max_points=64).eval()
    x = torch.zeros(3, 50, 50, 40, dtype=torch.uint8)
    x[1, 10, 10, 10] = 1
    x[2, :, :, 30] = 1                                # 2500 occupied > 64: capped
    pts, valid = enc.points(x)
    assert pts.shape == (3, 64, 3) and valid.sum(1).tolist() == [0, 1, 64]
    assert torch.equal(pts[2], enc.points(x)[0][2])  # deterministic choice
    assert (pts[valid].abs() <= 1).all()
    y = enc(x)
    assert torch.isfinite(y).all() and not torch.allclose(y[0], y[1]) and not torch.allclose(y[1], y[2])


def _write_off(path, verts, faces):
    with open(path, "w") as f:
        f.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
        f.writelines(f"{v[0]:.4f} {v[1]:.4f} {v[2]:.4f}\n" for v in verts)
        f.writelines(f"3 {a} {b} {c}\n" for a, b, c in faces)


def test_enc_modelnet_pretraining_runs_and_loss_falls(tmp_path):
    _enc_setup()
    from scipy.spatial.transform import Rotation

    import encoders
    import pretrain
    cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    cube_f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
              (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet_f = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    for cls, (v, f) in {"cube": (cube_v, cube_f), "tetrahedron": (tet_v, tet_f)}.items():
        (tmp_path / cls / "train").mkdir(parents=True)
        for i in range(6):
            rot = Rotation.from_euler("z", 15 * i, degrees=True).as_matrix()
            _write_off(tmp_path / cls / "train" / f"{cls}_{i}.off", (v * (1 + 0.2 * i)) @ rot.T, f)
    grids, labels, classes = pretrain.load_modelnet_folder(str(tmp_path), progress=False)
    assert grids.shape == (12, 50, 50, 40) and classes == ["cube", "tetrahedron"]
    assert labels.tolist() == [0] * 6 + [1] * 6
    assert (grids.reshape(12, -1).sum(1) > 100).all()
    enc, hist = pretrain.train_classifier(grids, labels, classes, widths=(8, 8, 4), epochs=6, batch=6,
                                          lr=3e-3, val_frac=0.0, seed=0, progress=False)
    assert hist["loss"][-1] < 0.7 * hist["loss"][0], hist["loss"]
    assert isinstance(enc, encoders.VoxNet) and enc.widths == (8, 8, 4)


def test_enc_under_cup_label_geometry():
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation
    down = Rotation.from_euler("x", 180, degrees=True)          # tool +z pointing down (world z up)

    def label(x, y, box=None, tool_rot=down, box_rot=Rotation.identity()):
        import pretrain
        box = box or SimpleNamespace(size=(0.30, 0.20, 0.10), hole=None, zip_ties=[], dent=0.0, tilt=0.0, rigidity=1.0)
        top = box_rot.apply([x, y, 0.05])                         # the tool 4 cm above the top point (x, y)
        priv = {"box": box, "box_pos": np.zeros(3), "box_quat": box_rot.as_quat(), "cup_radius": 0.015,
                "tool_pos": top + np.array([0, 0, 0.04]), "tool_quat": tool_rot.as_quat()}
        return pretrain.under_cup_label(priv)
    assert label(0.0, 0.0) == "flat" and label(0.14, 0.0) == "edge" and label(0.0, -0.09) == "edge"
    assert label(0.16, 0.0) == "off" and label(0.0, 0.2) == "off"
    holed = SimpleNamespace(size=(0.30, 0.20, 0.10), hole=(0.05, 0.0, 0.02, 0.02), zip_ties=[], dent=0.0, tilt=0.0,
                            rigidity=1.0)
    assert label(0.05, 0.0, holed) == "hole" and label(0.074, 0.0, holed) == "hole"
    assert label(0.09, 0.0, holed) == "flat"
    tied = SimpleNamespace(size=(0.30, 0.20, 0.10), hole=None, zip_ties=[(0.03, 0.0)], dent=0.0, tilt=0.0, rigidity=1.0)
    assert label(0.0, 0.03, tied) == "zip_tie" and label(0.0, 0.045, tied) == "zip_tie"
    assert label(0.0, 0.05, tied) == "flat"
    dented = SimpleNamespace(size=(0.30, 0.30, 0.10), hole=None, zip_ties=[], dent=0.01, tilt=0.0, rigidity=1.0)
    assert label(0.0, 0.0, dented) == "dent" and label(0.10, 0.10, dented) == "flat"
    assert label(0.0, 0.0, tool_rot=Rotation.from_euler("y", 15, degrees=True) * down) == "tilt"
    assert label(0.0, 0.0, tool_rot=Rotation.from_euler("y", 8, degrees=True) * down) == "flat"

def test_enc_pretrain_cli_info_and_one_line_errors(capsys):
    """`python pretrain.py info` prints one line per encoder kind; a bad flag value ends in one line naming it."""
    _enc_setup()
    import encoders
    import pretrain
    pretrain.main(["info"])
    rows = capsys.readouterr().out.splitlines()
    assert [r.split()[0] for r in rows] == list(encoders.ENCODER_KINDS) and all("trainable" in r for r in rows)
    with pytest.raises(SystemExit, match=r"pretrain.py: pretrain.py depth: --source must be sim, got 'modelnet'"):
        pretrain.main(["depth", "--source", "modelnet"])
    with pytest.raises(SystemExit, match="--root"):
        pretrain.main(["voxnet", "--source", "modelnet"])
# ==== end encoders ====

# ==== pretraining: procedural shapes ====
def _pt_box_scene(pos=(0.0, 0.0, 0.03), half=(0.02, 0.015, 0.01), floor_d=2.0):
    """One axis-aligned box in the tool frame, the floor out of view (2 m away) unless floor_d says otherwise."""
    import shapes
    return shapes.Scene("box", (shapes.Primitive("box", half, pos, tuple(map(tuple, np.eye(3)))),), (0.8, 0.2, 0.2),
                        (0.0, 0.0, 1.0), floor_d)


def test_pt_shapes_are_deterministic_from_the_seed():
    """The same seed gives the same objects and observations; sample i does not depend on the data set's size; the
    classes are balanced in order; another seed gives other objects."""
    import shapes
    x1, y1 = shapes.make_dataset(3, "voxel", seed=5, progress=False)
    x2, y2 = shapes.make_dataset(2, "voxel", seed=5, progress=False)
    assert np.array_equal(x1[:2], x2) and list(y1) == [0, 1, 2] and x1.shape == (3, 50, 50, 40)
    assert all(x1[i].sum() > 50 for i in range(3))                     # each object is seen
    x3, _ = shapes.make_dataset(2, "voxel", seed=6, progress=False)
    assert not np.array_equal(x1[:2], x3)
    s1, s2 = (shapes.random_scene(np.random.default_rng(1), "compound") for _ in range(2))
    assert s1 == s2 and 2 <= len(s1.prims) <= 3 and s1.label == "compound"
    with pytest.raises(ValueError, match="label must be one of"):
        shapes.random_scene(np.random.default_rng(1), "cone")


def test_pt_shapes_box_voxels_have_the_right_extent():
    """A 3.9 x 2.9 x 2 cm box whose top is 2.05 cm in front of the lip (edges inside voxels, not on their borders),
    exact renders: its voxels (2 mm, backend.voxelize's grid at VOXEL_LO) span exactly x 15..34, y 17..32, and start
    at z 15; the whole top face is seen; nothing lies outside the box."""
    import backend
    import shapes
    g = shapes.render(_pt_box_scene((0.0, 0.0, 0.0305), (0.0195, 0.0145, 0.01)), ("voxel",), camera_noise=0)["voxel"]
    i, j, k = np.nonzero(g)
    lo = backend.VOXEL_LO
    cell = lambda v, a: int(np.floor((v - lo[a]) / backend.VOXEL_SIZE))  # noqa: E731
    assert (i.min(), i.max()) == (cell(-0.0195, 0), cell(0.0195, 0)) == (15, 34)
    assert (j.min(), j.max()) == (cell(-0.0145, 1), cell(0.0145, 1)) == (17, 32)
    assert k.min() == cell(0.0205, 2) == 15 and k.max() <= cell(0.0405, 2)   # the top face, then the sides
    assert g[15:35, 17:33, 15].mean() > 0.95                              # the whole top face is seen


def test_pt_shapes_depth_of_a_plane_and_the_20cm_cap():
    """A plane square to camera 1's axis at 12 cm: every pixel's z-depth is 0.12 m (the sim's camera rays), the uint8
    image is depth_to_uint8(0.12) everywhere; at 25 cm the image is all 0 (beyond the 20 cm cap)."""
    import backend
    import shapes
    pos, rot, _ = shapes.camera_model()[0]
    axis = rot[:, 2]
    far_sphere = (shapes.Primitive("sphere", (0.01,), (0.0, 0.0, -1.0), tuple(map(tuple, np.eye(3)))),)
    for dist, want in ((0.12, int(backend.depth_to_uint8(np.float32(0.12)))), (0.25, 0)):
        scene = shapes.Scene("sphere", far_sphere, (1, 1, 1), tuple(axis), float(axis @ pos + dist))
        z, what, _ = shapes.cast(scene, pos, shapes.camera_rays(128)[0])
        assert np.allclose(z, dist, atol=1e-5) and (what == 2).all()
        d = shapes.render(scene, ("depth",), camera_noise=0)["depth"]
        assert d.shape == (2, 128, 128, 1) and d.dtype == np.uint8 and (d[0] == want).all()
    assert want == 0 and int(backend.depth_to_uint8(np.float32(0.12))) == 102


def test_pt_tiny_classifiers_learn_a_separable_two_class_set():
    """pretrain.train_classifier with the two new encoders on a trivially separable set: ResNet10 on red against
    blue images (32 px, for speed: the trunk pools whatever size it gets), PointNet on a blob near the lip against one
    far from it; the loss falls and the training accuracy ends at >= 0.9."""
    import torch
    torch.manual_seed(0)
    import pretrain
    rgb = np.zeros((12, 32, 32, 3), np.uint8)
    y = np.arange(12) % 2
    rgb[y == 0, ..., 0], rgb[y == 1, ..., 2] = 200, 200
    vox = np.zeros((12, 50, 50, 40), np.uint8)
    vox[y == 0, 20:30, 20:30, 2:8], vox[y == 1, 20:30, 20:30, 30:36] = 1, 1
    for enc_kind, x, epochs in (("resnet10", rgb, 4), ("pointnet", vox, 20)):
        enc, hist = pretrain.train_classifier(x, y, ["a", "b"], encoder=enc_kind, epochs=epochs, batch=6, lr=3e-3,
                                              val_frac=0.0, progress=False)
        assert hist["loss"][-1] < hist["loss"][0] and hist["train_acc"][-1] >= 0.9, (enc_kind, hist)
    with pytest.raises(ValueError, match="resnet10 takes"):
        pretrain.train_classifier(vox, y, ["a", "b"], encoder="resnet10", epochs=1, progress=False)


def test_pt_shipped_shape_weights_load_with_the_right_shapes():
    """The four shipped shape-pretrained files load into their encoders (the file's tensors, frozen trunk, cacheable),
    and each recipe frozen-<rep>-shapes points at its file."""
    import torch

    import encoders
    import recipes
    kinds = {"voxnet": "voxnet-pretrained", "depth": "depth-pretrained", "resnet10": "resnet10", "pointnet": "pointnet"}
    shape = {"voxnet": (1, 50, 50, 40), "depth": (1, 2, 128, 128, 1), "resnet10": (1, 128, 128, 3),
             "pointnet": (1, 50, 50, 40)}
    for name, path in encoders.SHAPES_WEIGHTS.items():
        assert os.path.getsize(path) < 12e6, path
        enc = encoders.make_encoder(kinds[name], pretrained=path).eval()
        sd = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
        own = enc.trunk.state_dict() if name == "resnet10" else enc.state_dict()
        key = next(k for k in sd if k.endswith("weight") and not k.startswith("head."))
        assert own[key].shape == sd[key].shape and torch.equal(own[key], sd[key].float()), (name, key)
        assert enc.trunk_frozen and enc(torch.zeros(shape[name], dtype=torch.uint8)).shape == (1, enc.out_dim)
    for rep, kind in (("depth", "depth-pretrained"), ("voxel", "voxnet-pretrained"), ("rgb", "resnet10"),
                      ("pointnet", "pointnet")):
        vals = recipes.recipe_values(f"frozen-{rep}-shapes")
        assert vals["encoder"] == kind and os.path.isfile(vals["pretrained"]) and not vals["augment"]


def test_pt_cli_bad_mode_bad_input_and_missing_file_give_one_line(tmp_path, capsys):
    """A bad mode, a bad flag value, an unreadable --data cache and a missing weights file each end in one line."""
    import encoders
    import pretrain
    with pytest.raises(SystemExit) as e:
        pretrain.main(["shapes-cone"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "invalid choice: 'shapes-cone'" in err and len(err.splitlines()) == 1
    for argv, msg in ((["--samples", "3"], "--samples must be >= 12"), (["--val-frac", "1"], "--val-frac"),
                      (["--out", str(tmp_path / "no" / "w.pt")], "does not exist")):
        with pytest.raises(SystemExit, match=msg):
            pretrain.main(["shapes-depth", *argv])
    for mode, enc in pretrain.SHAPES_MODES.items():                  # the default --out: the shapes files only
        assert pretrain.ShapesConfig().out_path(enc) == encoders.SHAPES_WEIGHTS[enc], mode
    assert not set(encoders.SHAPES_WEIGHTS.values()) & {encoders.VOXNET_SIM_WEIGHTS, encoders.DEPTH_SIM_WEIGHTS}
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(SystemExit, match="not a readable shapes cache"):
        pretrain.main(["shapes-pointnet", "--data", str(bad), "--out", str(tmp_path / "p.pt")])
    with pytest.raises(FileNotFoundError, match="pointnet: weights file not found") as e:
        encoders.make_encoder("pointnet", pretrained=str(tmp_path / "nope.pt"))
    assert len(str(e.value).splitlines()) == 1
def test_pt_ssl_masked_occupancy_learns_to_fill_blanked_blocks_and_loads(tmp_path):
    """The label-free objective: on grids of a plane at a random height (a block on half of them) the VoxNet learns
    to fill in blanked 1 cm blocks (held-out IoU there from ~0.13 after one epoch to > 0.2, where a copy of the input
    scores 0), the loss falls, and the file it writes loads into the frozen VoxNet with the trained conv weights; the
    shipped file loads through its recipe."""
    import torch

    import encoders
    import pretrain
    rng = np.random.default_rng(0)
    x = np.zeros((40, 50, 50, 40), np.uint8)
    for i in range(len(x)):
        h = rng.integers(8, 30)
        x[i, :, :, h] = 1
        if i % 2:
            x[i, 10:20, 10:40, h:h + 6] = 1
    mask = pretrain.block_mask(4, (50, 50, 40), 0.3, torch.Generator().manual_seed(0))
    assert mask.shape == (4, 50, 50, 40) and 0.15 < mask.float().mean() < 0.45
    assert torch.equal(mask[:, :5, :5, :5].flatten(1).all(1), mask[:, :5, :5, :5].flatten(1).any(1))  # whole blocks
    enc, h = pretrain.train_masked_occupancy(x, widths=(16, 16, 8), epochs=10, batch=8, lr=3e-3, seed=0,
                                             progress=False)
    assert h["loss"][-1] < 0.7 * h["loss"][0], h["loss"]
    assert h["val_iou_blanked"][-1] > max(0.2, 1.5 * h["val_iou_blanked"][0]), h["val_iou_blanked"]
    path = str(tmp_path / "ssl.pt")
    enc.save_pt(path, {"objective": "masked occupancy"})
    frozen = encoders.VoxNet((16, 16, 8), frozen=True, freeze_trunk=True, kind="voxnet-pretrained")
    assert frozen.load_pt(path)["objective"] == "masked occupancy"
    assert torch.equal(frozen.conv1.weight, enc.conv1.weight) and torch.equal(frozen.conv3.weight, enc.conv3.weight)
    import recipes
    vals = recipes.recipe_values("frozen-voxel-ssl")
    assert vals["pretrained"] == encoders.SSL_WEIGHTS and vals["encoder"] == "voxnet-pretrained"
    shipped = encoders.make_encoder("voxnet-pretrained", pretrained=vals["pretrained"], freeze_trunk=True)
    assert shipped.load_pt(vals["pretrained"])["objective"] == "masked occupancy (no labels)"


def test_pt_ssl_cli_one_line_errors(tmp_path):
    """ssl-voxnet's bad flag values and a damaged or wrong-shaped --data cache each end in one line, before any grid
    is generated or file written."""
    import pretrain
    out = str(tmp_path / "w.pt")
    for argv, msg in ((["--mask-ratio", "1.5"], "--mask-ratio must be in"), (["--samples", "3"], "--samples must"),
                      (["--out", str(tmp_path / "no" / "w.pt")], "does not exist")):
        with pytest.raises(SystemExit, match=msg):
            pretrain.main(["ssl-voxnet", "--out", out, *argv])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    for cmd in (["ssl-voxnet"], ["voxnet", "--source", "sim"]):     # one reader, one line, naming the command
        with pytest.raises(SystemExit, match=f"{cmd[0]}: .*bad.npz is not a readable observation cache"):
            pretrain.main([*cmd, "--data", str(bad), "--out", out])
    np.savez(tmp_path / "depth.npz", grids=np.zeros((12, 2, 128, 128, 1), np.uint8))
    with pytest.raises(SystemExit, match=r"not \(50, 50, 40\) grids"):
        pretrain.main(["ssl-voxnet", "--data", str(tmp_path / "depth.npz"), "--out", out])
    assert not os.path.exists(out)


# ==== end pretraining ====

# ==== agents ====
def _ag_setup():
    import torch
    torch.set_num_threads(1)
    torch.manual_seed(0)
    import agents
    return torch, agents


class _AgPointEnv:
    """Tiny continuous task for the SAC-learns test: a 2-D point (state[12:14]) driven by a[:2] towards the origin,
    reward -|p|, 20 steps. Random actions return about -16, a good policy about -3."""

    def __init__(self):
        import gymnasium as gym
        self.observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-np.inf, np.inf, (27,), np.float32)})
        self.rng = np.random.default_rng(0)

    def _obs(self):
        s = np.zeros(27, np.float32)
        s[12:14] = self.p
        return {"state": s}

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.p, self.t = self.rng.uniform(-1, 1, 2).astype(np.float32), 0
        return self._obs(), {}

    def step(self, a):
        self.p = np.clip(self.p + 0.15 * np.clip(a[:2], -1, 1), -2, 2).astype(np.float32)
        self.t += 1
        return self._obs(), -float(np.linalg.norm(self.p)), False, self.t >= 20, {}


def _ag_point_return(act, n=20):
    env, rets = _AgPointEnv(), []
    for i in range(n):
        o, _ = env.reset(seed=1000 + i)
        done, ret = False, 0.0
        while not done:
            o, r, te, tr, _ = env.step(act(o))
            ret, done = ret + r, te or tr
        rets.append(ret)
    return float(np.mean(rets))


def test_agents_batched_ensemble_equals_members():
    torch, agents = _ag_setup()
    import torch.nn.functional as Fn
    crit = agents.Critic(5, (8, 6), e=4, layer_norm=True, dropout=0.1).eval()
    with torch.no_grad():  # non-trivial LayerNorm params per member
        for n in crit.mlp.norms:
            n.weight.normal_()
            n.bias.normal_()
    feat, act = torch.randn(3, 5), torch.randn(3, 7)
    q = crit(feat, act)                                                     # (E, B)
    assert q.shape == (4, 3)
    x0 = torch.cat([feat, act], -1)
    for e in range(4):
        x = x0
        for lin, norm in zip(crit.mlp.linears, crit.mlp.norms):
            x = Fn.linear(x, lin.weight[e].T, lin.bias[e, 0])
            x = torch.tanh(Fn.layer_norm(x, x.shape[-1:], norm.weight[e, 0], norm.bias[e, 0]))
        qe = Fn.linear(x, crit.mlp.head.weight[e].T, crit.mlp.head.bias[e, 0])[:, 0]
        assert torch.allclose(q[e], qe, atol=1e-5)
    assert not torch.allclose(q[0], q[1])                                   # members really differ


def test_agents_state_masks_pass_exactly_their_dims():
    """Each named mask: the nets see the kept dims of the 27-D state, in order, and nothing of the others;
    no_force_torque drops the 6 F/T dims, normal_force keeps only Fz of them, lateral_force only Fx."""
    torch, agents = _ag_setup()
    from backend import STATE_LAYOUT
    L = {k: list(range(27))[v] for k, v in STATE_LAYOUT.items()}
    ft = set(L["force"] + L["torque"])
    expect = {"all": set(range(27)), "none": set(), "gripper": set(L["gripper"]),
              "no_force_torque": set(range(27)) - ft, "normal_force": set(range(27)) - ft | {L["force"][2]},
              "lateral_force": set(range(27)) - ft | {L["force"][0]},
              "gripper_force_pos": set(L["gripper"] + L["force"] + L["pos"])}
    assert set(agents.STATE_MASKS) == set(expect)
    x = torch.randn(3, 27)
    for name, kept in expect.items():
        if not kept:
            with pytest.raises(ValueError, match="gives no input"):
                agents.ObsEncoder(("state",), "none", name)
            continue
        enc = agents.ObsEncoder(("state",), "none", name)
        torch.testing.assert_close(enc({"state": x}), x[:, sorted(kept)])
    with pytest.raises(ValueError, match="unknown"):
        agents.state_mask_indices("no_ft")


# the learner's speed tricks (fast.py), each equal to the plain operation
def test_agents_fast_dropout_mask_is_dropout_with_that_mask():
    torch, agents = _ag_setup()
    import torch.nn.functional as Fn

    import fast
    x = torch.randn(4, 300, 257)
    p, pq = 0.1, 26 / 256                                                    # p quantised to 1/256
    torch.manual_seed(1)
    m = fast.dropout_mask(x, p)
    torch.manual_seed(1)
    m0 = fast.dropout_mask(x, p, scale=False)                                # the same draws, unscaled
    torch.manual_seed(1)                                                     # the draws: n / 8 int64, one byte each
    r = torch.randint(-2 ** 63, 2 ** 63 - 1, ((x.numel() + 7) // 8,), dtype=torch.int64)
    keep = r.view(torch.uint8)[:x.numel()].view(x.shape) >= 26
    assert m.shape == x.shape and m.dtype == x.dtype
    assert torch.equal(m0, keep.float()) and torch.equal(m != 0, keep)
    # x * mask is F.dropout(x, p') with that mask: the kept entries scaled by 1/(1-p') as F.dropout scales them
    plain = Fn.dropout(x, pq, training=True)
    kept = plain != 0
    assert torch.allclose(plain[kept], x[kept] / (1 - pq))
    assert torch.allclose((x * m)[keep], x[keep] / (1 - pq)) and bool(((x * m)[~keep] == 0).all())
    for k in (keep, kept):                                                   # each entry dropped with probability p'
        assert abs(1 - k.float().mean().item() - pq) < 0.003                 # 5.5 sigma of 308,400 draws
    # right before a LayerNorm the 1/(1-p') scale cancels: the unscaled mask gives the same output up to its eps
    assert torch.allclose(Fn.layer_norm(x * m0, (257,)), Fn.layer_norm(x * m, (257,)), atol=1e-5)


def test_agents_fast_ensemble_linear_shared_input_equals_each_member():
    torch, agents = _ag_setup()
    import fast
    x, w, b = torch.randn(5, 9), torch.randn(4, 9, 3), torch.randn(4, 1, 3)
    got = fast.ensemble_linear_shared_input(x, w, b)
    assert got.shape == (4, 5, 3)
    assert torch.allclose(got, torch.stack([x @ w[e] + b[e] for e in range(4)]), atol=1e-5)
    assert torch.allclose(got, torch.baddbmm(b, x.expand(4, -1, -1), w), atol=1e-5)
    lin = agents.EnsembleLinear(4, 9, 3)                                     # what the first critic layer calls
    assert torch.equal(lin(x), fast.ensemble_linear_shared_input(x, lin.weight, lin.bias))


def test_agents_fast_polyak_update_is_the_convex_combination():
    torch, agents = _ag_setup()
    import fast
    tau = 0.005
    target = [torch.randn(3, 4), torch.randn(7)]
    online = [torch.randn(3, 4, requires_grad=True), torch.randn(7, requires_grad=True)]
    lerp = [torch.lerp(t, p.detach(), tau) for t, p in zip(target, online)]
    convex = [(1 - tau) * t + tau * p.detach() for t, p in zip(target, online)]
    fast.polyak_update_(target, online, tau)
    assert all(torch.equal(t, want) for t, want in zip(target, lerp))       # each tensor: torch.lerp exactly
    assert all(torch.allclose(t, want, atol=1e-6) for t, want in zip(target, convex))
    assert not any(t.requires_grad for t in target)


def test_agents_fast_adam_equals_plain_adam():
    torch, agents = _ag_setup()
    import fast
    w0 = [torch.randn(5, 3), torch.randn(3)]
    a, b = [w.clone().requires_grad_() for w in w0], [w.clone().requires_grad_() for w in w0]
    opt_a, opt_b = fast.adam(a, 1e-2), torch.optim.Adam(b, lr=1e-2, foreach=False)  # b: the per-tensor loop
    for _ in range(5):
        grads = [torch.randn_like(w) for w in w0]
        for p, q, g in zip(a, b, grads):
            p.grad, q.grad = g.clone(), g.clone()
        opt_a.step()
        opt_b.step()
    assert all(torch.allclose(p, q, atol=1e-6) for p, q in zip(a, b)) and not torch.equal(a[0], w0[0])


def test_agents_fast_no_weight_grads_keeps_the_action_gradient():
    import contextlib
    torch, agents = _ag_setup()
    import fast
    crit = agents.Critic(5, (8,), e=3, layer_norm=True, dropout=0.0)
    params, feat = list(crit.parameters()), torch.randn(4, 5)

    def action_grad(no_weight_grads):
        a = torch.randn(4, 7, generator=torch.Generator().manual_seed(0)).requires_grad_()
        crit.zero_grad(set_to_none=True)
        with fast.no_weight_grads(params) if no_weight_grads else contextlib.nullcontext():
            crit(feat, a).mean().backward()
        return a.grad
    plain = action_grad(False)
    assert all(p.grad is not None for p in params)
    got = action_grad(True)
    assert torch.equal(got, plain) and all(p.grad is None for p in params)  # dQ/da alone, the same numbers
    assert all(p.requires_grad for p in params)                             # flags restored


def test_agents_td_target_and_losses_hand_computed():
    torch, agents = _ag_setup()
    cfg = agents.AgentConfig(ensemble=2, subsample=2, hidden=(8,), discount=0.99, init_temperature=0.01,
                             target_entropy=-7.0, backup_entropy=True)
    ag = agents.SACAgent(cfg, "cpu")

    class Stub(torch.nn.Module):
        def __init__(self, *outs):
            super().__init__()
            self.outs = outs

        def forward(self, *a, **k):
            return self.outs if len(self.outs) > 1 else self.outs[0]

    ag.actor = Stub(torch.zeros(2, 7), torch.tensor([-1.0, 2.0]))           # next action, logp'
    ag.critic_target = Stub(torch.tensor([[2.0, 5.0], [3.0, 1.0]]))         # (E, B): min over members [2, 1]
    ag.critic = Stub(torch.tensor([[1.0, 1.0], [2.0, 0.0]]))
    s = torch.zeros(2, 27)
    batch = {"obs": {"state": s}, "next_obs": {"state": s}, "action": torch.zeros(2, 7),
             "reward": torch.tensor([1.0, 0.0]), "mask": torch.tensor([1.0, 0.0])}
    loss, _, _ = ag.critic_loss(batch)
    # target_0 = 1 + 0.99 * (min(2, 3) - 0.01 * (-1)) = 2.9899 ; target_1 = 0 (mask 0: no bootstrap, no entropy)
    want = ((1 - 2.9899) ** 2 + (1 - 0.0) ** 2 + (2 - 2.9899) ** 2 + (0 - 0.0) ** 2) / 4
    assert abs(loss.item() - want) < 1e-4
    ag.actor = Stub(torch.zeros(2, 7), torch.tensor([-1.0, 3.0]))           # a, logp
    a_loss, t_loss, m = ag.actor_loss(torch.zeros(2, 27))
    # actor: mean_b(alpha * logp_b - mean_e Q_eb) = mean(0.01*-1 - 1.5, 0.01*3 - 0.5) ; alpha = softplus(param) = 0.01
    assert abs(a_loss.item() - ((-0.01 - 1.5) + (0.03 - 0.5)) / 2) < 1e-5
    # temperature: alpha * (entropy - target) = 0.01 * (-(mean logp) + 7) = 0.01 * (-1 + 7)
    assert abs(t_loss.item() - 0.01 * 6.0) < 1e-5
    assert abs(m["alpha"] - 0.01) < 1e-6


def test_agents_update_returns_metric_dicts_and_steps_the_critic_once_per_batch():
    import replay
    torch, agents = _ag_setup()
    rng = np.random.default_rng(0)
    online, demo = replay.ReplayBuffer({"state": (27,)}, 40), replay.ReplayBuffer({"state": (27,)}, 40)
    for buf in (online, demo):
        for t in range(30):
            buf.add({"state": rng.normal(size=27).astype(np.float32)}, rng.uniform(-1, 1, 7), float(rng.normal()),
                    {"state": rng.normal(size=27).astype(np.float32)}, False, t % 10 == 9)
    ag = agents.SACAgent(agents.AgentConfig(hidden=(16,), ensemble=3, batch_size=8, bc_weight=1.0), "cpu")
    sam = replay.Sampler(online, demo, 8)
    target0 = [p.detach().clone() for p in ag.critic_target.parameters()]
    m = ag.update([sam.sample() for _ in range(3)])                          # UTD 3
    assert list(m) == ["critic_loss", "q", "actor_loss", "entropy", "alpha", "bc_mse"]
    assert all(isinstance(v, float) and np.isfinite(v) for v in m.values()) and ag.updates == 3
    assert not any(torch.equal(p, q) for p, q in zip(ag.critic_target.parameters(), target0))  # Polyak moved it
    mc = ag.update_critic(sam.sample())
    assert set(mc) == {"critic_loss", "q"} and ag.updates == 4
    assert set(ag.update_actor(sam.sample(), torch.zeros(8, 27))) == {"actor_loss", "entropy", "alpha", "bc_mse"}


def test_agents_encoder_trained_by_critic_only():
    torch, agents = _ag_setup()
    cfg = agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", ensemble=2, hidden=(16,), batch_size=2)
    ag = agents.SACAgent(cfg, "cpu")
    obs = {"state": torch.randn(2, 27), "voxel": (torch.rand(2, 50, 50, 40) < 0.1).to(torch.uint8)}
    batch = {"obs": obs, "next_obs": obs, "action": torch.zeros(2, 7), "reward": torch.zeros(2), "mask": torch.ones(2)}
    loss, feat, _ = ag.critic_loss(batch)
    a_loss, _, _ = ag.actor_loss(feat.detach())
    a_loss.backward()
    enc = [p for p in ag.encoder.parameters() if p.requires_grad]
    assert enc and all(p.grad is None for p in enc)                         # the actor loss never reaches the encoder
    loss.backward()
    assert all(p.grad is not None for p in enc)                             # the critic loss trains it


@pytest.mark.parametrize("all_frozen", [True, False])
def test_agents_trunk_cache_is_exact_trains_only_the_head_and_follows_overwrites(all_frozen):
    """all_frozen: --freeze-encoder, the cache holds the flattened conv3 output and only the Dense head trains; else
    the paper's split, the cache holds the max-pool output (the stop-gradient point) and ln1/conv3/ln2 train too."""
    import replay
    torch, agents = _ag_setup()
    rng = np.random.default_rng(0)
    cfg = agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet-pretrained", freeze_encoder=all_frozen,
                             augment=False, ensemble=2, hidden=(16,), batch_size=4, lr=1e-2)
    ag = agents.SACAgent(cfg, "cpu")
    buf = replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, capacity=6, seed=0)
    grids = {}

    def obs(uid):
        g = (rng.random((50, 50, 40)) < 0.05).astype(np.uint8)
        s = np.zeros(27, np.float32)
        s[0] = uid
        grids[uid] = g
        return {"state": s, "voxel": g}
    prev = obs(0)
    for t in range(1, 5):
        nxt = obs(t)
        buf.add(prev, np.zeros(7, np.float32), 0.0, nxt, False, t == 4)
        prev = nxt
    assert replay.attach_trunk_cache(ag, buf)

    def check(batch_obs):  # cached features == the full encoder on the voxel grid each state id was stored with
        ag.encoder.eval()
        ids = batch_obs["state"][:, 0].astype(int)
        full = ag.encoder({"state": torch.as_tensor(batch_obs["state"]),
                           "voxel": torch.as_tensor(np.stack([grids[i] for i in ids]))})
        cached = ag.encoder({k: torch.as_tensor(v) for k, v in batch_obs.items()})
        # equal up to the conv kernels: fp32 oneDNN convs may round differently by batch size (a slot first seen
        # alone, batch 1, vs batch 64 here: 3e-6 on an AVX-512 CPU without AMX); a wrong slot would differ by ~1
        assert "voxel" not in batch_obs and torch.allclose(full, cached, rtol=1e-5, atol=1e-5)
        return set(ids)
    b = buf.sample(64)
    assert check(b["obs"]) | check(b["next_obs"]) == {0, 1, 2, 3, 4}
    # the storage itself is exact: a bf16 trunk output comes back as its 16 bits, on any CPU
    raw = replay.ReplayBuffer({"state": (27,), "img": (3,)}, capacity=6, seed=0)
    for t in range(4):
        nxt = {"state": np.full(27, t + 1, np.float32), "img": np.uint8([t + 1, 2 * t + 2, 3 * t + 4])}
        raw.add({"state": np.full(27, t, np.float32), "img": np.uint8([t, 2 * t, 3 * t + 1])}, np.zeros(7, np.float32),
                0.0, nxt, False, True)
    raw.attach_trunk_cache("img", lambda a: torch.as_tensor(a).mul(1.37).to(torch.bfloat16))
    rb = raw.sample(16)["obs"]
    u = rb["state"][:, 0]
    want = torch.as_tensor(np.stack([u, 2 * u, 3 * u + 1], 1)).mul(1.37).to(torch.bfloat16).float()
    assert "img" not in rb and torch.equal(torch.as_tensor(rb["img" + agents.TRUNK_SUFFIX]), want)
    prev = obs(10)                                                          # a new episode wraps the 6-slot ring:
    for t in range(11, 14):                                                 # slots of obs 0-4 are overwritten
        nxt = obs(t)
        buf.add(prev, np.zeros(7, np.float32), 0.0, nxt, False, t == 13)
        prev = nxt
    b = buf.sample(64)
    assert {10, 11, 12} <= check(b["obs"]) and check(b["next_obs"]) <= {1, 2, 3, 4, 11, 12, 13}
    # an update trains what lies after the cached prefix (and actor/critic) while the prefix stays as loaded
    net = ag.encoder.net
    trains = ("head",) if all_frozen else ("head", "ln1", "conv3", "ln2")
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    assert {n for n, p in net.named_parameters() if p.requires_grad} == {n for n in before if n.startswith(trains)}
    ag.encoder.train()
    ag.update([replay.Sampler(buf, None, 4).sample() for _ in range(2)])
    now = dict(net.named_parameters())
    assert all(torch.equal(now[n], v) for n, v in before.items() if not n.startswith(trains))
    assert all(not torch.equal(now[n], before[n]) for n in before if n.startswith(trains) and n.endswith("weight"))


def test_agents_trunk_cache_refused_where_wrong_and_used_for_resnets():
    import replay
    torch, agents = _ag_setup()
    rng = np.random.default_rng(0)
    # caching is refused where it would be wrong: augmentation on, or a trunk that trains
    for kw in (dict(encoder="voxnet-pretrained", freeze_encoder=True, augment=True),
               dict(encoder="voxnet", augment=False), dict(encoder="voxnet-pretrained", augment=True)):
        other = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), ensemble=2, hidden=(16,), **kw), "cpu")
        assert not replay.attach_trunk_cache(other, replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, 4))
    with pytest.raises(ValueError, match="freeze_encoder"):
        agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", freeze_encoder=True), "cpu")
    # trunk_shift (the cached max-pool features shifted): only where that cache exists, and never on raw voxels
    for kw in (dict(encoder="voxnet-pretrained", augment=True), dict(encoder="voxnet", augment=False),
               dict(encoder="voxnet-pretrained", augment=False, freeze_encoder=True)):
        with pytest.raises(ValueError, match="trunk_shift"):
            agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), trunk_shift=1, **kw), "cpu")
    with pytest.raises(ValueError, match="raw voxels"):
        agents.augment_obs({"voxel": torch.zeros(2, 50, 50, 40, dtype=torch.uint8)}, False, trunk_shift=1)
    t = torch.randn(6, 4, 10, 10, 8)
    s = torch.randn(6, 27)
    out = agents.augment_obs({"state": s, "voxel_trunk": t}, False, trunk_shift=1)
    assert out["state"] is s and not torch.equal(out["voxel_trunk"], t)
    import encoders
    cands = [encoders._shift_axis_replicate(encoders._shift_axis_replicate(encoders._shift_axis_replicate(
        t, torch.full((6,), i), 2), torch.full((6,), j), 3), torch.full((6,), k), 4)
        for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)]
    assert all(any(torch.equal(out["voxel_trunk"][n], c[n]) for c in cands) for n in range(6))  # each: a 1-cell shift
    # the ResNets are always frozen: without augmentation (agent sac on rgb) their 512x4x4 trunk output is cached too
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                                     # random weights
        rn = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "rgb"), encoder="resnet18", allow_random=True,
                                                augment=False, ensemble=2, hidden=(16,)), "cpu")
    rbuf = replay.ReplayBuffer({"state": (27,), "rgb": (128, 128, 3)}, 8)
    imgs = rng.integers(0, 256, (4, 128, 128, 3), dtype=np.uint8)
    for t in range(3):
        rbuf.add({"state": np.zeros(27, np.float32), "rgb": imgs[t]}, np.zeros(7, np.float32), 0.0,
                 {"state": np.zeros(27, np.float32), "rgb": imgs[t + 1]}, False, t == 2)
    assert replay.attach_trunk_cache(rn, rbuf)
    rn.encoder.eval()
    got = rbuf._gather(np.arange(4))
    assert got["rgb_trunk"].shape == (4, 512, 4, 4)
    assert torch.equal(rn.encoder({k: torch.as_tensor(v) for k, v in got.items()}),
                       rn.encoder({"state": torch.zeros(4, 27), "rgb": torch.as_tensor(imgs)}))


def test_agents_next_obs_across_episode_ends_and_wrap():
    import replay
    torch, agents = _ag_setup()
    buf = replay.ReplayBuffer({"state": (27,)}, capacity=7, seed=0)
    truth, uid = {}, 0

    def o(v):
        s = np.zeros(27, np.float32)
        s[0] = v
        return {"state": s}
    for ep, (T, end) in enumerate([(3, "trunc"), (2, "term"), (4, "trunc"), (1, "term")]):
        prev = o(uid := uid + 1)
        for t in range(T):
            nxt = o(uid := uid + 1)
            last = t == T - 1
            term, trunc = last and end == "term", last and end == "trunc"
            buf.add(prev, np.full(7, prev["state"][0] / 100, np.float32), float(prev["state"][0]), nxt, term, trunc)
            truth[float(prev["state"][0])] = (float(nxt["state"][0]), 0.0 if term else 1.0)
            prev = nxt
    b = buf.sample(200)
    seen = set()
    for s, ns, m, r, a in zip(b["obs"]["state"][:, 0], b["next_obs"]["state"][:, 0], b["mask"], b["reward"],
                              b["action"]):
        assert truth[float(s)] == (float(ns), float(m))                     # next obs of the same episode, right mask
        assert r == s and abs(a[0] - s / 100) < 1e-6
        seen.add(float(s))
    # obs ids 1..14; 7 slots keep the last two episodes (obs 8-12, 13-14): 4 + 1 transitions; the truncated one
    # keeps its final obs (12) as next obs, and no transition crosses from 12 to 13
    assert seen == {8.0, 9.0, 10.0, 11.0, 13.0} and len(buf) == 5
    assert truth[11.0] == (12.0, 1.0) and truth[13.0] == (14.0, 0.0)


def test_agents_symmetric_batch_split():
    torch, agents = _ag_setup()
    import replay

    def fill(buf, v, n):
        s = np.full(27, v, np.float32)
        for i in range(n):
            buf.add({"state": s}, np.zeros(7), 0.0, {"state": s}, False, True)
    online, demo = replay.ReplayBuffer({"state": (27,)}, 50), replay.ReplayBuffer({"state": (27,)}, 50)
    fill(demo, 2.0, 5)
    sam = replay.Sampler(online, demo, 10, "symmetric")
    assert (sam.sample_numpy()["obs"]["state"][:, 0] == 2.0).all()          # no online data yet: all demo
    fill(online, 1.0, 7)
    for _ in range(5):
        s = sam.sample_numpy()["obs"]["state"][:, 0]
        assert (s == 1.0).sum() == 5 and (s == 2.0).sum() == 5
    s = replay.Sampler(online, None, 10, "shared").sample()["obs"]["state"][:, 0]
    assert bool((s == 1.0).all())
    with pytest.raises(ValueError, match="demo sampling"):
        replay.Sampler(online, demo, 10, "fifty-fifty")


def test_agents_voxel_bitpack_roundtrip_and_bytes(tmp_path):
    import replay
    torch, agents = _ag_setup()
    rng = np.random.default_rng(0)
    buf = replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, 10)
    grids = [(rng.random((50, 50, 40)) < 0.1).astype(np.uint8) for _ in range(4)]
    for i in range(3):
        buf.add({"state": np.full(27, i, np.float32), "voxel": grids[i]}, np.zeros(7), 0.0,
                {"state": np.full(27, i + 1, np.float32), "voxel": grids[i + 1]}, False, i == 2)
    assert buf.bytes_per_transition() <= 15_000                             # goal: <= 15 KB per voxel transition
    assert buf.obs["voxel"].nbytes == 10 * 12_500                           # 1 bit per voxel
    buf.save(str(tmp_path / "b.npz"))
    buf2 = replay.ReplayBuffer.load(str(tmp_path / "b.npz"))
    for b in (buf, buf2):
        s = b.sample(20)
        for st, v, nv in zip(s["obs"]["state"][:, 0], s["obs"]["voxel"], s["next_obs"]["voxel"]):
            assert np.array_equal(v, grids[int(st)]) and np.array_equal(nv, grids[int(st) + 1])
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        replay.ReplayBuffer.load(str(tmp_path / "nope.npz"))


def _ag_scene_obs(rng):
    """A quadrant-I observation with every rotating block non-zero and an asymmetric voxel blob."""
    s = rng.normal(size=27).astype(np.float32)
    s[12:14] = [1.5, 0.5]
    vox = np.zeros((50, 50, 40), np.uint8)
    vox[30:40, 10:14, 3:9] = 1
    vox[5, 44, 20] = 1
    return {"state": s, "voxel": vox, "depth": rng.integers(0, 255, (2, 16, 16, 1)).astype(np.uint8)}


def test_agents_symmetry_maps_rotated_scene_to_same_obs():
    torch, agents = _ag_setup()
    import gymnasium as gym
    rng = np.random.default_rng(0)
    base = _ag_scene_obs(rng)
    a_canon = rng.uniform(-1, 1, 7).astype(np.float32)
    # np.rot90(axes=(0,1)) turns centred indices (u, v) -> (-v, u): the same direction as R90 acting on (x, y)
    one = np.zeros((50, 50, 40), np.uint8)
    one[30, 10, 0] = 1
    i, j, _ = np.argwhere(np.rot90(one, 1, axes=(0, 1)))[0]
    c = 24.5
    assert (i - c, j - c) == (-(10 - c), 30 - c)
    for j in range(4):                                                       # the scene turned by +90 deg * j
        scene = agents.rotate_obs(base, j)
        sym = agents.Symmetry(0)
        canon = sym.obs(scene)
        for k in base:
            assert np.allclose(canon[k], base[k], atol=1e-5), (j, k)      # same observation in every quadrant
        a_env = sym.action_to_env(a_canon)
        assert np.allclose(a_env, agents.rotate_action(a_canon, j), atol=1e-6)  # the action turns with the scene
        assert a_env[6] == a_canon[6]
        assert np.allclose(agents.rotate_obs(agents.rotate_obs(scene, 4 - j), j)["voxel"], scene["voxel"])
    assert agents.quadrant_k(agents.rotate_state(base["state"], 2)) == 2
    assert (agents.rotate_state(base["state"], 3)[[7, 8]] == base["state"][[7, 8]]).all()

    class Fake(gym.Env):
        observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-np.inf, np.inf, (27,), np.float32)})
        action_space = gym.spaces.Box(-1, 1, (7,), np.float32)

        def reset(self, seed=None, options=None):
            s = np.zeros(27, np.float32)
            return {"state": s}, {}

        def step(self, a):
            self.got = a
            s = np.zeros(27, np.float32)
            s[12:14] = [-1.0, -2.0]                                          # quadrant III -> k = 2
            return {"state": s}, 0.0, False, False, {}
    w = agents.SymmetryWrapper(Fake(), seed=3)
    ks = {w.reset(seed=s)[1]["symmetry_k"] for s in range(12)}
    assert ks == {0, 1, 2, 3}                                                # reset k drawn from the seeded RNG
    assert w.reset(seed=5)[1]["symmetry_k"] == w.reset(seed=5)[1]["symmetry_k"]
    o, _, _, _, info = w.step(np.zeros(7, np.float32))
    assert info["symmetry_k"] == 2 and np.allclose(o["state"][12:14], [1.0, 2.0])
    k0 = w.reset(seed=5)[1]["symmetry_k"]
    w.step(a_canon)
    assert np.allclose(w.unwrapped.got, agents.rotate_action(a_canon, -k0), atol=1e-6)


def test_agents_sac_learns_point_task():
    import replay
    torch, agents = _ag_setup()
    cfg = agents.AgentConfig(hidden=(64, 64), ensemble=2, subsample=2, utd=1, batch_size=64, lr=1e-3, dropout=0.0)
    ag = agents.SACAgent(cfg, "cpu", seed=0)
    buf = replay.ReplayBuffer({"state": (27,)}, 5000)
    sam = replay.Sampler(buf, None, 64)
    env, rng = _AgPointEnv(), np.random.default_rng(0)
    random_ret = _ag_point_return(lambda o: rng.uniform(-1, 1, 7).astype(np.float32))
    o, _ = env.reset(seed=0)
    for step in range(1500):
        a = rng.uniform(-1, 1, 7).astype(np.float32) if step < 200 else ag.act(o)
        o2, r, te, tr, _ = env.step(a)
        buf.add(o, a, r, o2, te, tr)
        o = env.reset()[0] if te or tr else o2
        if step >= 200:
            ag.update([sam.sample()])
    learned = _ag_point_return(lambda o: ag.act(o, deterministic=True))
    assert random_ret < -12 and learned > -7, (random_ret, learned)         # clearly better than random


def test_agents_bc_fits_demo_actions():
    import replay
    torch, agents = _ag_setup()
    cfg = agents.AgentConfig(hidden=(32, 32), layer_norm=False, dropout=0.0, squash=False, lr=3e-3, augment=False)
    ag = agents.BCAgent(cfg, "cpu")
    buf = replay.ReplayBuffer({"state": (27,)}, 300)
    rng = np.random.default_rng(0)
    for i in range(200):
        s = rng.normal(size=27).astype(np.float32)
        buf.add({"state": s}, np.clip([s[12], -s[13], 0.5, 0, 0, 0, 1.0], -1, 1), 0.0, {"state": s}, False, True)
    sam = replay.Sampler(buf, None, 64)
    for _ in range(400):
        ag.update([sam.sample()])
    s = np.zeros(27, np.float32)
    s[12:14] = [0.4, 0.3]
    assert np.allclose(ag.act({"state": s})[[0, 1, 2, 6]], [0.4, -0.3, 0.5, 1.0], atol=0.15), ag.act({"state": s})


def _ag_suction_demos(rng, n=320):
    """Synthetic demo states/actions shaped like the scripted expert's: smooth motion dims, one nearly constant but
    exactly predictable dim (a[5], like rz), and a rare, sharp suction decision a[6] = 1 iff 'force z' s[11] < -1.15
    (~12 % of steps; states within 0.25 of the threshold left out)."""
    s = rng.normal(size=(4 * n, 27)).astype(np.float32)
    s = s[np.abs(s[:, 11] + 1.15) > 0.25][:n]
    a = np.zeros((len(s), 7), np.float32)
    a[:, 0], a[:, 1] = 0.5 * np.tanh(s[:, 12]), -0.5 * np.tanh(s[:, 13])
    a[:, 2] = 0.3 * s[:, 14].clip(-2, 2)
    a[:, 5] = 0.01 * s[:, 13]
    a[:, 6] = s[:, 11] < -1.15
    return s, a


def test_agents_bc_std_floor_fits_rare_suction_decision():
    """BCAgent with the std floor 0.1 (train.py's BC default) turns suction on exactly at the demo's suction states;
    with the reference's 1e-5 the std absorbs the rare decision and the mean of a[6] stays far below 0.5 there."""
    import replay
    torch, agents = _ag_setup()
    s, a = _ag_suction_demos(np.random.default_rng(0))
    on = a[:, 6] > 0.5
    assert 0.08 < on.mean() < 0.2
    buf = replay.ReplayBuffer({"state": (27,)}, 1000, seed=0)
    for x, y in zip(s, a):
        buf.add({"state": x}, y, 0.0, {"state": x}, False, True)
    got = {}
    for floor in (0.1, 1e-5):
        cfg = agents.AgentConfig(hidden=(64, 64), layer_norm=False, dropout=0.0, squash=False, augment=False, lr=3e-3,
                                 state_mask="gripper_force_pos", bc_min_std=floor)
        ag = agents.BCAgent(cfg, "cpu", seed=0)
        sam = replay.Sampler(buf, None, 256)
        for _ in range(1500):
            m = ag.update([sam.sample()])
        got[floor] = np.array([ag.act({"state": x})[6] for x in s])
        assert np.isfinite(m["bc_loss"]) and np.isfinite(m["bc_mse"])
    fit = got[0.1]
    assert (fit[on] > 0.5).all() and (fit[~on] > 0.5).mean() < 0.02, (fit[on].min(), (fit[~on] > 0.5).mean())
    assert got[1e-5][on].mean() < 0.4, got[1e-5][on].mean()


def test_agents_bc_and_sac_state_defaults_and_paper_recipe():
    _ag_setup()
    import dataclasses

    import train
    cfg, _ = train.parse_config(["--agent", "bc", "--obs", "state"])
    assert (cfg.steps, cfg.batch_size, cfg.state_mask, cfg.bc_min_std) == (2000, 2048, "gripper_force_pos", 0.1)
    acfg = train.agent_config(cfg)
    assert (acfg.layer_norm, acfg.dropout, acfg.squash, acfg.bc_min_std) == (False, 0.0, False, 0.1)
    cfg, _ = train.parse_config(["--agent", "bc", "--obs", "state", "--recipe", "paper"])
    assert (cfg.steps, cfg.batch_size, cfg.state_mask, cfg.bc_min_std) == (5000, 2048, "all", 1e-5)
    cfg, _ = train.parse_config(["--agent", "bc", "--obs", "state", "--steps", "300", "--state-mask", "all"])
    assert (cfg.steps, cfg.state_mask) == (300, "all")                      # explicit flags win
    cfg, _ = train.parse_config(["--agent", "sac", "--obs", "state"])     # SAC on state: its CPU protocol
    assert (cfg.steps, cfg.batch_size, cfg.utd, cfg.updates_per_step, cfg.bc_weight) == (5000, 128, 4, 1.0, 4.0)
    cfg, _ = train.parse_config(["--recipe", "drq-voxel"])                  # the previous default is untouched
    assert (cfg.agent, cfg.steps, cfg.batch_size, cfg.utd, cfg.state_mask) == ("drq", 1000, 32, 2, "all")
    cfg, _ = train.parse_config([])                           # the default: the frozen depth CNN, 3000 env steps
    acfg = train.agent_config(cfg)
    assert (cfg.recipe, acfg.obs_keys, acfg.encoder, acfg.freeze_encoder, acfg.augment) == \
        ("cpu", ("state", "depth"), "depth-pretrained", True, False)
    assert (cfg.steps, cfg.eval_every, cfg.batch_size, cfg.utd, cfg.updates_per_step) == (3000, 500, 128, 4, 1.0)
    assert dataclasses.asdict(cfg) == dataclasses.asdict(train.parse_config(["--recipe", "frozen-depth", "--steps",
                                                                             "3000"])[0]) | {"recipe": "cpu"}
    cfg, _ = train.parse_config(["--freeze-encoder"])                        # frozen VoxNet: the SAC-state recipe
    acfg = train.agent_config(cfg)
    assert (acfg.encoder, acfg.freeze_encoder, acfg.augment, cfg.batch_size, cfg.utd, cfg.steps) == \
        ("voxnet-pretrained", True, False, 128, 4, 10_000)
    cfg, _ = train.parse_config(["--freeze-encoder", "--obs", "depth"])      # the same recipe on the depth CNN
    acfg = train.agent_config(cfg)
    assert (acfg.obs_keys, acfg.encoder, acfg.augment, cfg.batch_size, cfg.utd, cfg.steps) == \
        (("state", "depth"), "depth-pretrained", False, 128, 4, 10_000)
    # demos recorded under other sim kwargs (a noisier camera) get their own default file, the same kwargs the same one
    paths = [train.default_demo_path(train.parse_config(a)[0]) for a in
             (["--obs", "depth"], ["--obs", "depth", "--env-kw", '{"camera_noise": 10}'],
              ["--obs", "depth", "--env-kw", '{ "camera_noise":10 }'],
              ["--obs", "depth", "--env-kw", '{"camera_noise": 3}'])]
    assert paths[0] == os.path.join("demos", "depth_20.npz") and paths[1] == paths[2]
    assert len({paths[0], paths[1], paths[3]}) == 3 and paths[1].startswith(os.path.join("demos", "depth_20_"))


def test_agents_shipped_policies_load_and_pick_a_box():
    _ag_setup()
    import agents
    import episodes
    shipped = (("policies/drq-voxel.pt", False, "voxnet"),
               ("policies/rlpd-voxel-frozen.pt", True, "voxnet-pretrained"),
               ("policies/rlpd-voxel-frozen-sym.pt", True, "voxnet-pretrained"),
               ("policies/rlpd-depth-frozen.pt", True, "depth-pretrained"),
               ("policies/rlpd-depth-frozen-dr.pt", True, "depth-pretrained"),
               ("policies/rlpd-voxel-frozen-sym-dr-noft.pt", True, "voxnet-pretrained"),
               ("policies/rlpd-pointnet-frozen-dr-noft.pt", False, "pointnet"),
               ("policies/rlpd-depth-shapes-frozen-dr-fz.pt", True, "depth-pretrained"),
               ("policies/rlpd-voxel-frozen-sym-dr-fz.pt", True, "voxnet-pretrained"),
               ("policies/rlpd-voxel-frozen-sym-dr-fz-rdemos.pt", True, "voxnet-pretrained"),
               ("policies/rlpd-voxel-frozen-sym-dr.pt", True, "voxnet-pretrained"))
    assert sorted(p for p, _, _ in shipped) == sorted(glob.glob("policies/*.pt")), "a shipped policy is not listed"
    envs = {k: _env_mod().BoxPickEnv(obs=("state", k), boxes="seen", seed=0) for k in ("voxel", "depth")}
    try:
        for path, frozen, enc in shipped:
            pol = agents.load_policy(path)
            assert pol.cfg.freeze_encoder is frozen and pol.cfg.encoder == enc
            mask = "no_force_torque" if "-noft" in path else "normal_force" if "-fz" in path else "all"
            assert pol.cfg.state_mask == mask, path
            # = evaluate.py's first episode
            ep = episodes.rollout(pol, envs[pol.cfg.obs_keys[1]], seed=0, options={"box_index": 0})
            assert ep["success"], f"{path}: did not pick box 0 from seed 0 ({ep.get('reason')})"
    finally:
        for e in envs.values():
            e.close()


def test_agents_load_policy_roundtrip_and_errors(tmp_path):
    import files
    torch, agents = _ag_setup()
    cfg = agents.AgentConfig(hidden=(16,), ensemble=2)
    ag = agents.SACAgent(cfg, "cpu")
    files.atomic_torch_save(agents.policy_payload("sac", ag, True), str(tmp_path / "policy.pt"))
    pol = agents.load_policy(str(tmp_path))
    rng = np.random.default_rng(0)
    s = rng.normal(size=27).astype(np.float32)
    s[12:14] = [-0.5, 0.7]                                                   # quadrant II -> k = 3
    pol.reset(seed=0)
    a = pol.act({"state": s})
    assert a.shape == (7,) and a.dtype == np.float32
    want = agents.rotate_action(ag.act(agents.rotate_obs({"state": s}, 3), deterministic=True), -3)
    assert np.allclose(a, want, atol=1e-5)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt: not a readable policy"):
        agents.load_policy(str(tmp_path / "bad.pt"))
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        agents.load_policy(str(tmp_path / "missing.pt"))


def test_agents_load_policy_reads_no_pretrained_file(tmp_path, monkeypatch):
    """A policy file holds its encoder's weights: load_policy builds the architecture without looking for a
    pretrained file (none here: no RANDOM-weights warning, no FileNotFoundError) and acts as the saved agent."""
    import encoders
    import files
    torch, agents = _ag_setup()
    monkeypatch.setattr(encoders, "VOXNET_SIM_WEIGHTS", str(tmp_path / "none.pt"))
    monkeypatch.setattr(encoders, "WEIGHTS_DIR", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    rng = np.random.default_rng(0)
    for enc, key, shape in (("resnet10", "rgb", (128, 128, 3)), ("voxnet-pretrained", "voxel", (50, 50, 40))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")                                 # random "pretrained" weights
            ag = agents.SACAgent(agents.AgentConfig(obs_keys=("state", key), encoder=enc, allow_random=True,
                                                    augment=False, ensemble=2, hidden=(16,), bf16=False),
                                 "cpu", seed=0)   # fp32, as load_policy's default: on a bf16 CPU the two would differ
        files.atomic_torch_save(agents.policy_payload("sac", ag, False), str(tmp_path / f"policy-{enc}.pt"))
        encoders._WARNED.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("error")                                  # any warning fails the test
            pol = agents.load_policy(str(tmp_path / f"policy-{enc}.pt"))
        obs = {"state": rng.normal(size=27).astype(np.float32), key: rng.integers(0, 256, shape, dtype=np.uint8)}
        assert np.allclose(pol.act(obs), ag.act(obs, deterministic=True), atol=1e-5), enc


def test_agents_train_cli_help_and_bad_values(capsys, tmp_path, monkeypatch):
    _ag_setup()
    import train
    for argv, says in ((["--obs", "lidar"], "invalid choice: 'lidar'"), (["--utd", "two"], "invalid int value"),
                       (["--no-such-flag"], "unrecognized arguments"), (["--state-mask", "x"], "invalid choice"),
                       (["--preset", "paper"], "--preset is now --recipe")):
        with pytest.raises(SystemExit) as ex:
            train.main(argv)
        err = capsys.readouterr().err
        assert ex.value.code == 2 and says in err and err.startswith("train.py: error: ") and err.count("\n") == 1, err
    cfg, given = train.parse_config(["--recipe", "paper", "--agent", "sac", "--obs", "state", "--utd", "4"])
    assert (cfg.batch_size, cfg.utd, cfg.steps) == (2048, 4, 20_000) and given == {"recipe", "agent", "obs", "utd"}
    help_text = train.build_parser().format_help()
    assert "critic ensemble size" in help_text and "frozen-depth" in help_text
    sections = [help_text.index(f"\n{g}:\n") for g in ("env", "agent", "encoder", "protocol", "logging")]
    assert sections == sorted(sections)                                  # --help grouped, in this order
    assert help_text.index("--utd") > sections[1] and help_text.index("--freeze-encoder") > sections[2]
    with pytest.raises(SystemExit, match="train.py: .*no config.json"):
        train.main(["--resume", "/nonexistent/run"])
    # --resume takes the run's config: runtime flags may change, anything else is one clear line
    import dataclasses
    import json
    old_run = dict(dataclasses.asdict(train.TrainConfig(lr=1e-3, threads=1)), preset="cpu")  # written before recipes
    del old_run["recipe"]
    (tmp_path / "config.json").write_text(json.dumps(old_run))
    monkeypatch.setattr(train, "train", lambda c: c)
    got = train.main(["--resume", str(tmp_path), "--threads", "2", "--steps", "7"])
    assert (got.threads, got.steps, got.lr, got.resume) == (2, 7, 1e-3, str(tmp_path))
    with pytest.raises(SystemExit, match="only --steps, --threads, --device, --progress may be given with it, "
                                         "not --lr, --trunk-shift"):
        train.main(["--resume", str(tmp_path), "--lr", "0.1", "--trunk-shift", "1"])


# train.parse_config(argv) at commit 725a150 (before the recipes table: --preset and the implicit preset dicts),
# captured field by field: _OLD_DEFAULT is `python train.py`, each case the fields that differed from it
_OLD_DEFAULT = dict(agent="drq", obs="voxel", encoder="auto", pretrained=None, allow_random_weights=False,
                    symmetry=False, state_mask="all", demos=None, n_demos=20, boxes="seen", eval_boxes="seen",
                    backend="pybullet", env_kw="", steps=1000, seed=1, ensemble=10, subsample=2, hidden=(256, 256),
                    randomize="", ft_filter=0.0,   # added after 725a150 (--randomize, --ft-filter): the old behaviour
                    randomize_demos=False,         # added at c6c79ff (--randomize-demos): the old behaviour
                    layer_norm=True, dropout=0.1, discount=0.99, tau=0.005, init_temperature=0.01,
                    target_entropy=-7.0, backup_entropy=True, lr=0.0003, utd=2, batch_size=32, augment=True,
                    bf16=None, trunk_shift=0, freeze_encoder=False, demo_sampling="symmetric", buffer_capacity=100000,
                    training_starts=300, random_steps=0, updates_per_step=0.5, bc_warmstart=500,
                    bc_feature_dropout=0.5, critic_warmup=0, bc_nll_weight=0.01, bc_weight=4.0, bc_min_std=0.1,
                    eval_every=250, eval_episodes=10, final_eval_episodes=30, checkpoint_every=250, run_name=None,
                    runs_dir="runs", resume=None, device="auto", threads=0, progress=True, async_=False,
                    weights_every=10, plot=None, plot_out=None, baseline=None)
_OLD_DEFAULT.update(actors=0, ray_address=None, resources="", actor_timeout=60.0, intervene="none")  # added later
_OLD_CONFIGS = [  # (old argv, dict of the fields that differed, [argv giving it now; None = the old argv])
    ([],
     dict(),
     [["--recipe", "drq-voxel"]]),
    (["--preset", "paper"],
     dict(steps=20000, utd=8, batch_size=128, training_starts=500, updates_per_step=1.0, bc_warmstart=0,
          bc_feature_dropout=0.0, bc_weight=0.0, eval_every=2000, checkpoint_every=1000),
     [["--recipe", "paper"]]),
    (["--preset", "paper", "--agent", "sac", "--obs", "state"],
     dict(agent="sac", obs="state", steps=20000, utd=8, batch_size=2048, training_starts=500, updates_per_step=1.0,
          bc_warmstart=0, bc_feature_dropout=0.0, bc_weight=0.0, eval_every=2000, checkpoint_every=1000),
     [["--recipe", "paper", "--agent", "sac", "--obs", "state"]]),
    (["--preset", "paper", "--agent", "bc", "--obs", "state"],
     dict(agent="bc", obs="state", steps=5000, utd=8, batch_size=2048, training_starts=500, updates_per_step=1.0,
          bc_warmstart=0, bc_feature_dropout=0.0, bc_weight=0.0, bc_min_std=1e-05, eval_every=1000,
          checkpoint_every=1000),
     [["--recipe", "bc-paper"], ["--recipe", "paper", "--agent", "bc", "--obs", "state"]]),
    (["--agent", "sac", "--obs", "state"],
     dict(agent="sac", obs="state", steps=5000, utd=4, batch_size=128, updates_per_step=1.0, eval_every=500),
     [["--recipe", "sac-state"], None]),
    (["--agent", "bc", "--obs", "state"],
     dict(agent="bc", obs="state", state_mask="gripper_force_pos", steps=2000, batch_size=2048, eval_every=500,
          checkpoint_every=500),
     [["--recipe", "bc"], None]),
    (["--agent", "bc"],
     dict(agent="bc", state_mask="gripper_force_pos", steps=2000, batch_size=2048, eval_every=500,
          checkpoint_every=500),
     [["--recipe", "bc", "--obs", "voxel"], None]),
    (["--freeze-encoder"],
     dict(encoder="voxnet-pretrained", steps=10000, utd=4, batch_size=128, augment=False, freeze_encoder=True,
          updates_per_step=1.0, eval_every=500),
     [["--recipe", "frozen-voxel"], None]),
    (["--freeze-encoder", "--obs", "depth"],
     dict(obs="depth", encoder="depth-pretrained", steps=10000, utd=4, batch_size=128, augment=False,
          freeze_encoder=True, updates_per_step=1.0, eval_every=500),
     [["--recipe", "frozen-depth"], None]),
    (["--freeze-encoder", "--obs", "voxel", "--steps", "5000"],
     dict(encoder="voxnet-pretrained", steps=5000, utd=4, batch_size=128, augment=False, freeze_encoder=True,
          updates_per_step=1.0, eval_every=500),
     [["--recipe", "frozen-voxel", "--steps", "5000"], None]),
    (["--obs", "rgb"],
     dict(obs="rgb"),
     [["--recipe", "drq-voxel", "--obs", "rgb"], None]),
    (["--obs", "depth", "--encoder", "depth"],
     dict(obs="depth", encoder="depth"),
     [None]),
    (["--preset", "paper", "--agent", "sac", "--obs", "state", "--utd", "4"],
     dict(agent="sac", obs="state", steps=20000, utd=4, batch_size=2048, training_starts=500, updates_per_step=1.0,
          bc_warmstart=0, bc_feature_dropout=0.0, bc_weight=0.0, eval_every=2000, checkpoint_every=1000),
     [["--recipe", "paper", "--agent", "sac", "--obs", "state", "--utd", "4"]]),
    (["--preset", "paper", "--obs", "voxel", "--encoder", "voxnet-pretrained"],
     dict(encoder="voxnet-pretrained", steps=20000, utd=8, batch_size=128, training_starts=500, updates_per_step=1.0,
          bc_warmstart=0, bc_feature_dropout=0.0, bc_weight=0.0, eval_every=2000, checkpoint_every=1000),
     [["--recipe", "paper", "--obs", "voxel", "--encoder", "voxnet-pretrained"]]),
    (["--freeze-encoder", "--obs", "depth", "--symmetry", "--seed", "2"],
     dict(obs="depth", encoder="depth-pretrained", symmetry=True, steps=10000, seed=2, utd=4, batch_size=128,
          augment=False, freeze_encoder=True, updates_per_step=1.0, eval_every=500),
     [None]),
    (["--agent", "drq", "--obs", "voxel", "--trunk-shift", "1", "--encoder", "voxnet-pretrained", "--no-augment"],
     dict(encoder="voxnet-pretrained", augment=False, trunk_shift=1),
     [None]),
    (["--preset", "cpu", "--agent", "sac", "--obs", "state"],
     dict(agent="sac", obs="state", steps=5000, utd=4, batch_size=128, updates_per_step=1.0, eval_every=500),
     [["--recipe", "sac-state"]]),
    (["--preset", "paper", "--freeze-encoder", "--obs", "depth"],
     dict(obs="depth", steps=20000, utd=8, batch_size=128, freeze_encoder=True, training_starts=500,
          updates_per_step=1.0, bc_warmstart=0, bc_feature_dropout=0.0, bc_weight=0.0, eval_every=2000,
          checkpoint_every=1000),
     [["--recipe", "paper", "--freeze-encoder", "--obs", "depth"]]),
    (["--agent", "sac", "--obs", "voxel"],
     dict(agent="sac"),
     [None]),
    (["--agent", "sac", "--obs", "state", "--batch-size", "64", "--hidden", "64", "64"],
     dict(agent="sac", obs="state", steps=5000, hidden=(64, 64), utd=4, batch_size=64, updates_per_step=1.0,
          eval_every=500),
     [None, ["--recipe", "sac-state", "--batch-size", "64", "--hidden", "64", "64"]]),
]


def test_train_recipes_give_the_old_presets_configs_field_by_field():
    """Every command of the preset era, given its recipe (or as it was: the implied recipe), gives the same
    TrainConfig, field by field. One exception, said here: `--recipe paper` with agent sac/drq keeps the paper's
    bc_min_std 1e-5 where --preset paper left the CPU protocol's 0.1; only BCAgent reads that field (its paper
    recipe, bc-paper, sets 1e-5 as before)."""
    import dataclasses

    import train
    for old_argv, differs, new_argvs in _OLD_CONFIGS:
        for argv in new_argvs:
            want = dict(_OLD_DEFAULT, **differs)
            cfg, _ = train.parse_config(old_argv if argv is None else argv)
            got = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "recipe"}
            if cfg.recipe == "paper" and cfg.agent != "bc":
                assert (got.pop("bc_min_std"), want.pop("bc_min_std")) == (1e-5, 0.1), old_argv
            assert got == want, (old_argv, argv, {k: (want.get(k), v) for k, v in got.items() if want.get(k) != v})
    newer = {"cpu"} | {n for n in train.RECIPES if n.endswith(("-shapes", "-ssl"))}  # after the presets: no old command
    assert {n for _, _, argvs in _OLD_CONFIGS for a in argvs if a for n in a[1:2]} >= set(train.RECIPES) - newer


def test_cli_one_dataclass_gives_flags_groups_and_one_line_errors(capsys):
    import dataclasses
    from typing import Literal

    import cli

    @dataclasses.dataclass
    class Args:
        mode: Literal["a", "b"] = cli.doc("a", "which mode", "first")
        widths: tuple[int, ...] = cli.doc((4, 4), "layer widths", "second")
        plain: tuple = cli.doc((1.5,), "a bare tuple: the default's element type", "second")
        verbose: bool = cli.doc(True, "say more", "first")
        limit: float | None = cli.doc(None, "an optional number", "second")
        async_: bool = cli.doc(False, "a keyword as a name", flag="--async")
        name: str = cli.doc("x", "one of a few", choices=("x", "y"))

    assert cli.parse(Args, []) == Args()
    got = cli.parse(Args, ["--mode", "b", "--widths", "8", "16", "--plain", "2", "--no-verbose", "--limit", "0.5",
                           "--async", "--name", "y"])
    assert got == Args("b", (8, 16), (2.0,), False, 0.5, True, "y")
    p = cli.build_parser(Args, "prog.py", groups=("second", "first"))
    assert cli.given(p, ["--limit", "2"]) == {"limit": 2.0}                     # only what was given
    text = p.format_help()
    assert text.index("\nsecond:\n") < text.index("\nfirst:\n") < text.index("\noptions:\n  --async")
    assert "say more (default: True)" in text and "usage: prog.py [FLAGS]" in text
    for argv in (["--mode", "c"], ["--widths", "x"], ["--nope"], ["--name", "z"], ["--limit"]):
        with pytest.raises(SystemExit) as ex:
            cli.parse(Args, argv, prog="prog.py")
        err = capsys.readouterr().err
        assert ex.value.code == 2 and err.startswith("prog.py: error: ") and err.count("\n") == 1, (argv, err)


def test_train_progress_bar_plans_the_whole_run():
    """The bar's total covers demos, warm start, steps, periodic and final evaluations; a run that reached its last
    step has done all of it but the final evaluation."""
    import logger
    import train
    cfg = train.config_for("drq-voxel", steps=1000, eval_every=250, eval_episodes=10, final_eval_episodes=30)
    plan = logger.planned_work(cfg)
    assert plan == dict(demo=20, warm=500, step=1000, eval_step=100 * (10 * (3 + 1) + 30))
    end = dict(step=1000, warm=True)
    assert logger.planned_work(cfg, end) == dict(plan, eval_step=100 * 10 * 4)
    assert logger.planned_work(cfg, dict(step=500, warm=True))["eval_step"] == 100 * 10 * 3   # evaluated at 250, 500
    bc = train.config_for("bc")
    assert logger.planned_work(bc)["warm"] == 0 and logger.planned_work(bc)["step"] == 2000
    cpu = train.config_for("cpu")
    costs = logger.work_costs(cpu, train.agent_config(cpu))
    assert costs["step"] > costs["eval_step"] > 0
    assert logger.work_costs(cfg, train.agent_config(cfg))["step"] > costs["step"]


def test_logger_plots_train_and_other_progress_files(tmp_path):
    import logger
    run = tmp_path / "run"
    run.mkdir()
    log = logger.Logger(str(run))
    for i in range(1, 6):
        log.log({"step": 10 * i, "episode": i, "kind": "train", "return": -i, "success": i % 2,
                 "success_rate_20": 0.1 * i, "critic_loss": 1.0 / i})
    log.log({"step": 50, "kind": "final_eval", "eval_success_rate": 0.5, "eval_return_mean": 3.0})
    log.close()
    rows = logger.read_progress(str(run))
    assert [r["kind"] for r in rows] == ["train"] * 5 + ["final_eval"] and rows[-1]["return"] == ""
    out = logger.plot_curves(str(run), str(tmp_path / "c.png"), baseline=0.8)
    assert (tmp_path / "c.png").stat().st_size > 1000 and out == str(tmp_path / "c.png")
    (tmp_path / "empty.csv").write_text("step,x\n")
    with pytest.raises(ValueError, match="no rows"):
        logger.plot_curves(str(tmp_path / "empty.csv"), str(tmp_path / "e.png"))
    with pytest.raises(FileNotFoundError, match="no progress.csv"):
        logger.plot_curves(str(tmp_path / "nowhere"), str(tmp_path / "e.png"))
    # the run's one bar: an evaluation counts its episodes' full budget however long they ran
    bar = logger.RunProgress({"step": 2.0, "eval_step": 0.5}, total=2.0 * 10 + 0.5 * 3 * 100, done=4.0, name="r",
                             enabled=True, episode_steps=100)
    bar.add("step", 8)
    tick = bar.evaluation(3)
    for t in range(40):
        tick(0, t, None, None, None, {})
    assert bar.bar.n == 4.0 + 16 + 0.5 * 39
    tick.done()
    assert bar.bar.n == bar.bar.total
    bar.close()


def test_agents_drq_voxel_smoke_checkpoint_resume_evaluate(tmp_path, monkeypatch):
    """A few hundred DrQ-voxel env steps at tiny settings: trains, is interrupted (Ctrl-C -> checkpoint), resumes
    with its step counter and replay buffer restored, finishes, evaluates; load_policy reads the run."""
    import replay
    torch, agents = _ag_setup()
    pytest.importorskip("pybullet")
    import train
    cfg = train.config_for("drq-voxel", agent="drq", obs="voxel", steps=120, batch_size=8, utd=2, hidden=(32, 32),
                           ensemble=2, n_demos=2, eval_every=0, final_eval_episodes=1, training_starts=20,
                           bc_warmstart=5, critic_warmup=2, checkpoint_every=40, runs_dir=str(tmp_path),
                           run_name="smoke", progress=False, threads=1, demos=str(tmp_path / "demos.npz"))
    train.record_demos(cfg, cfg.demos)
    real_act, calls = agents.SACAgent.act, {"n": 0}

    def act_then_interrupt(self, obs, deterministic=False):
        calls["n"] += 1
        if calls["n"] == 71:
            raise KeyboardInterrupt
        return real_act(self, obs, deterministic)
    monkeypatch.setattr(agents.SACAgent, "act", act_then_interrupt)
    with pytest.raises(SystemExit) as ex:
        train.train(cfg)
    assert ex.value.code == 130
    run = tmp_path / "smoke"
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 70 and ck["agent_state"]["updates"] > 0
    assert len(replay.ReplayBuffer.load(str(run / "online.npz"))) == 70
    monkeypatch.setattr(agents.SACAgent, "act", real_act)
    cfg2 = train.load_config(str(run))
    cfg2.resume, cfg2.steps = str(run), 100
    out = train.train(cfg2)
    assert out["step"] == 100 and out["updates"] > ck["agent_state"]["updates"]
    assert len(replay.ReplayBuffer.load(str(run / "online.npz"))) == 100   # 70 restored + 30 new
    assert 0.0 <= out["success_rate"] <= 1.0 and (run / "eval.json").exists()
    rows = (run / "progress.csv").read_text().splitlines()
    assert rows[0].startswith("step,episode,kind") and any(",final_eval," in r for r in rows)
    assert train.main(["--plot", str(run), "--baseline", "0.8"]) is None and (run / "curve.png").stat().st_size > 1000
    pol = agents.load_policy(str(run))
    import env as envmod
    e = envmod.BoxPickEnv(backend="pybullet", obs=("state", "voxel"), boxes="seen", seed=0)
    obs, _ = e.reset(seed=0)
    pol.reset(seed=0)
    a = pol.act(obs)
    e.close()
    assert a.shape == (7,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
def test_agents_async_actor_sends_each_obs_once_and_the_learner_rebuilds_the_episode():
    """train.py --async's protocol, run in-process: the actor sends an episode's first obs once, every next obs
    bit-packed; unpacked into the learner's ReplayBuffer they equal a replay of the same actions in a fresh env."""
    import dataclasses
    import queue
    import threading
    import types

    import torch

    import actors
    import agents
    import env as envmod
    import replay
    torch.set_num_threads(1)
    agent = agents.SACAgent(agents.AgentConfig(obs_keys=("state", "voxel"), encoder="voxnet", batch_size=8, utd=1),
                            "cpu")
    env_kw = dict(backend="pybullet", obs=("state", "voxel"), boxes="seen", seed=0)
    q = queue.Queue()
    actors.run_actor(env_kw, False, dataclasses.asdict(agent.cfg), actors.shared_policy_weights(agent),
                     types.SimpleNamespace(value=0), threading.Lock(), q, threading.Event(), 0, 0, 8, 0)
    msgs = [q.get_nowait() for _ in range(q.qsize())]
    tr = [m for m in msgs if m[0] == "transition"]
    assert len(tr) == 8 and msgs[-1] == ("done",)
    assert tr[0][1] is not None and all(m[1] is None for m in tr[1:])          # 8 steps: one episode, obs sent once
    assert tr[0][4]["voxel"].nbytes == 50 * 50 * 40 // 8                        # bit-packed on the wire
    buf = replay.ReplayBuffer({"state": (27,), "voxel": (50, 50, 40)}, 64)
    for m in tr:
        actors.store_actor_transition(buf, m)
    e = envmod.BoxPickEnv(**env_kw)
    obs, _ = e.reset(seed=0, options={"box_index": 0})                          # the actor's episode 0 start
    got = buf._gather(np.arange(9))
    try:
        for t, m in enumerate(tr):
            assert np.array_equal(got["voxel"][t], obs["voxel"]) and np.allclose(got["state"][t], obs["state"])
            obs, *_ = e.step(m[2])
        assert np.array_equal(got["voxel"][8], obs["voxel"])
    finally:
        e.close()


# ==== end agents ====


# ==== distributed: ray actors, interventions ====
@pytest.fixture(scope="module")
def _ds_ray():
    """One embedded Ray (loopback, 2 CPUs) for this section's tests; shut down after them."""
    ray = pytest.importorskip("ray")
    import fleet
    started = fleet.init_ray(None, num_cpus=2)
    yield ray
    if started:
        ray.shutdown()


def test_distributed_embedded_ray_listens_on_loopback_only(_ds_ray):
    """fleet.init_ray(None): every socket that this process and the Ray processes it started listen on is loopback
    (Ray's local-only switch), so a test or a laptop run is never reachable from another address."""
    import psutil  # (ray carries it)

    @_ds_ray.remote
    def one():
        return 1
    assert _ds_ray.get(one.remote()) == 1          # a worker is up, so its sockets are counted too
    me = psutil.Process()
    listening = []
    for p in [me, *me.children(recursive=True)]:
        try:                                       # a short-lived helper may exit between the listing and the query:
            name, conns = p.name(), p.net_connections(kind="inet")  # a process that is gone listens on nothing
        except psutil.NoSuchProcess:
            continue
        listening += [(name, c.laddr) for c in conns if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 3                     # at least the GCS, the raylet and a worker
    assert all(a.ip in ("127.0.0.1", "::ffff:127.0.0.1", "::1") for _, a in listening), listening


def _ds_fleet(n, timeout=60.0, said=None, **kw):
    """A Fleet of n state-SAC actors (tiny nets, random weights) on the sim."""
    import dataclasses

    import agents
    import fleet
    agent = agents.SACAgent(agents.AgentConfig(obs_keys=("state",), encoder="none", hidden=(16, 16), ensemble=2),
                            "cpu")
    env_kw = dict(backend="pybullet", obs=("state",), boxes="seen", seed=0)
    return fleet.Fleet(n, env_kw, False, dataclasses.asdict(agent.cfg), fleet._cpu_weights(agent), 3,
                       actor_timeout=timeout, say=(said.append if said is not None else print), **kw), agent


def _ds_poll_until(fl, cond, deadline_s=180.0):
    """Poll the fleet until cond(episodes so far) holds; -> the whole episodes received. The deadline only guards
    against a hang (a restarted Ray actor re-imports torch and pybullet, over 60 s on a loaded 2-core machine)."""
    import time
    got, t0 = [], time.monotonic()
    while not cond(got):
        assert time.monotonic() - t0 < deadline_s, "the fleet delivered too little in time"
        got += fl.poll(0.5)
    return got


def test_distributed_two_actors_feed_one_learner_whole_episodes_by_actor_and_version(tmp_path, _ds_ray, _hd_demos):
    """train.py --actors 2 (embedded Ray) for 200 state-SAC env steps: the online buffer holds exactly the stored
    steps, all whole episodes, marked with the actor that played them (which of the two starts first is a race: the
    next test waits for both), transitions carry the weight versions the learner pushed, and progress.csv has
    actor / policy_version / interventions columns."""
    import csv

    import replay
    import train
    cfg = _hd_cfg(tmp_path, _hd_demos, run_name="fleet", steps=200, actors=2, weights_every=5, checkpoint_every=1000)
    out = train.train_fleet(cfg)
    assert out["step"] >= 200 and out["updates"] > 0
    buf = replay.ReplayBuffer.load(str(tmp_path / "fleet" / "online.npz"))
    src = buf.source[buf.valid]
    assert set(src.tolist()) <= {0, 1} and len(src) and len(buf) == out["step"]
    assert buf.policy_version[buf.valid].max() >= 1                      # the learner's weights reached the actors
    rows = [r for r in csv.DictReader(open(tmp_path / "fleet" / "progress.csv")) if r["kind"] == "train"]
    assert {r["actor"] for r in rows} <= {"0", "1"} and all(r["policy_version"] != "" for r in rows)
    assert sum(int(r["ep_steps"]) for r in rows) == out["step"]          # only whole episodes were stored
    assert all(r["interventions"] == "0" for r in rows)


def test_distributed_killed_actor_is_restarted_its_partial_episode_dropped_and_a_silent_one_named(_ds_ray):
    """Two actors. kill -9 of actor 0's worker mid-episode: Ray restarts it, the learner says so in one line, the
    cut-off episode never reaches the learner (no step of its episode index) and the restarted actor goes on with
    its next episodes. Then actor 1 stops answering (SIGSTOP: a hung driver): ActorSilent names it, one line, after
    --actor-timeout."""
    import os
    import signal

    import fleet
    import interventions
    import replay
    said, stopped = [], None
    fl, _ = _ds_fleet(2, timeout=10.0, said=said)     # 10 s: a live actor starved by actor 0's restart is not "silent"
    try:
        _ds_poll_until(fl, lambda got: fl.pending[0])                   # actor 0 half-way through an episode
        cut = fl.pending[0][0][0]
        os.kill(_ds_ray.get(fl.actors[0].pid.remote()), signal.SIGKILL)
        got = _ds_poll_until(fl, lambda got: sum(i == 0 for i, _ in got) >= 1)
        assert fl.restarts == [1, 0]
        assert any("actor 0 died" in s and "Ray restarts it" in s and "dropped" in s for s in said), said
        assert cut not in {ep[0][0] for i, ep in got if i == 0}           # its partial episode is absent
        assert all(ep[-1][9] is not None and ep[0][1] is not None for _, ep in got)  # whole episodes only
        got += _ds_poll_until(fl, lambda more: 1 in {i for i, _ in got + more})
        assert all(ep[0][0] % 2 == i for i, ep in got)                    # each actor its own episodes
        online = replay.ReplayBuffer({"state": (27,)}, 2000)
        store = interventions.EpisodeStore(online)
        for i, ep in got:
            fleet.store_episode(store, ep, i)
            store.end_episode()
        assert set(online.source[online.valid].tolist()) == {0, 1}     # both actors' episodes reach the buffer
        assert len(online) == sum(len(ep) for _, ep in got)
        stopped = _ds_ray.get(fl.actors[1].pid.remote())
        os.kill(stopped, signal.SIGSTOP)
        with pytest.raises(fleet.ActorSilent) as ex:
            _ds_poll_until(fl, lambda got: False, deadline_s=60)
        msg = str(ex.value)
        assert msg.startswith("actor 1 sent no transitions for") and "--actor-timeout 10" in msg and "\n" not in msg
    finally:
        if stopped is not None:
            os.kill(stopped, signal.SIGCONT)
        fl.close()


def test_distributed_scripted_interventions_land_in_the_demo_buffer(tmp_path, _hd_demos):
    """--intervene scripted in the single-process loop: the expert takes over when the (barely trained) policy
    strays; its steps go to the demo buffer (which grows, keeping every demo), the policy's to the online buffer,
    and progress.csv counts each episode's interventions."""
    import csv

    import episodes
    import replay
    import train
    cfg = _hd_cfg(tmp_path, _hd_demos, run_name="hil", steps=150, intervene="scripted")
    out = train.train(cfg)
    n_demo = int(episodes.load_demos(_hd_demos)["episode_lengths"].sum())
    demo = replay.ReplayBuffer.load(str(tmp_path / "hil" / "demo.npz"))
    online = replay.ReplayBuffer.load(str(tmp_path / "hil" / "online.npz"))
    rows = [r for r in csv.DictReader(open(tmp_path / "hil" / "progress.csv")) if r["kind"] == "train"]
    took = sum(int(r["intervention_steps"]) for r in rows)
    assert sum(int(r["interventions"]) for r in rows) >= 1 and took >= 1
    assert len(demo) >= n_demo + took and len(online) + (len(demo) - n_demo) == out["step"]
    assert len(demo) == n_demo + (out["step"] - len(online))
    assert np.all(demo.action[:n_demo] == replay.buffer_from_demos(episodes.load_demos(_hd_demos), ("state",))
                  .action[:n_demo])                                     # the recorded demos are all still there


def test_distributed_scripted_intervention_takes_over_when_the_policy_strays():
    """The stray rule: a policy that pushes the cup sideways away from the expert's planned point is taken over
    (and the expert then completes the pick); one that idles is taken over after PATIENCE steps."""
    import env as envmod
    import interventions
    e = envmod.BoxPickEnv(backend="pybullet", obs=("state",), boxes="seen", seed=0)
    try:
        for policy, by in ((lambda: np.r_[1.0, 0, 0, 0, 0, 0, 0].astype(np.float32), "from the planned point"),
                           (lambda: np.zeros(7, np.float32), "no grip after")):
            obs, _ = e.reset(seed=5, options={"box_index": 2})
            hil = interventions.ScriptedIntervention(e)
            t_take, info = None, {}
            for t in range(100):
                a, took = hil.step(obs, policy())
                if took and t_take is None:
                    t_take = t
                obs, _, term, trunc, info = e.step(a)
                if term or trunc:
                    break
            assert t_take is not None and by in hil.reason, (by, hil.reason)
            assert (t_take == interventions.PATIENCE) == (by == "no grip after")
            assert info["success"], by
    finally:
        e.close()


def test_distributed_demo_buffer_grows_without_losing_a_slot():
    """ReplayBuffer.grow keeps every slot (and the source / version columns) and the next write follows them."""
    import replay
    b = replay.ReplayBuffer({"state": (27,)}, 4)
    o = [{"state": np.full(27, i, np.float32)} for i in range(5)]
    for i in range(3):
        b.add(o[i], np.zeros(7), float(i), o[i + 1], False, i == 2, source=1, policy_version=i)
    assert b.size == 4 and b.head == 0
    b.grow(8)
    b.add(o[4], np.ones(7), 9.0, o[0], True, False, source=0, policy_version=7)
    assert b.capacity == 8 and len(b) == 4 and b.obs["state"][4, 0] == 4 and b.reward[4] == 9.0
    assert b.source[:5].tolist() == [1, 1, 1, -1, 0] and b.policy_version[4] == 7
# ==== end distributed ====

# ==== baselines ====
import os as _bl_os
import subprocess as _bl_sp
import sys as _bl_sys

import gymnasium as _bl_gym

_BL_ROOT = _bl_os.path.dirname(_bl_os.path.abspath(__file__))   # the repo: scripts run from here


class _BLFakeEnv(_bl_gym.Env):
    """A tiny stand-in with the contract's spaces (state 27-D, optional voxel): the tool descends along start z
    to a box top at 4-6 cm; contact pushes back (force z -8 N); sucking seals unless the cup is at x < 0 on box 1
    ("hole" side: status -1); a held box lifted 1 cm above the start ends the episode with reward 100."""
    n_boxes = 3

    def __init__(self, keys=("state",)):
        sp = {"state": _bl_gym.spaces.Box(-np.inf, np.inf, (27,), np.float32),
              "voxel": _bl_gym.spaces.Box(0, 1, (50, 50, 40), np.uint8)}
        self.observation_space = _bl_gym.spaces.Dict({k: sp[k] for k in keys})
        self.action_space = _bl_gym.spaces.Box(-1, 1, (7,), np.float32)

    def _obs(self):
        s = np.zeros(27, np.float32)
        s[0:7] = self.last_a
        s[7:9] = [0.5 if self.held else 0.0, self.status]
        s[11] = -8.0 if self.contact else 0.0
        s[12:15] = self.pos * 100
        out = {"state": s}
        if "voxel" in self.observation_space.spaces:
            v = np.zeros((50, 50, 40), np.uint8)
            v[:, :, min(39, max(0, int((self.top - self.pos[2]) / 0.002)))] = 1
            out["voxel"] = v
        return out

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.box = int((options or {}).get("box_index", 0))
        self.top = 0.04 + 0.02 * self.np_random.random()
        self.pos = np.array([*(0.01 * (self.np_random.random(2) - 0.5)), 0.0])
        self.last_a, self.status, self.held, self.contact, self.t = np.zeros(7, np.float32), 0.0, False, False, 0
        return self._obs(), {"box": f"fake{self.box}", "success": False}

    def step(self, a):
        a = np.clip(np.asarray(a, np.float32), -1, 1)
        self.t += 1
        self.pos = self.pos + 0.02 * a[:3]
        self.contact = not self.held and self.pos[2] >= self.top
        if self.contact:
            self.pos[2] = self.top
        if self.pos[2] < self.top - 0.01 and not self.held:
            self.status = 0.0
        if a[6] > 0.5 and self.contact:
            self.held = not (self.box == 1 and self.pos[0] < 0)
            self.status = 1.0 if self.held else -1.0
        self.last_a = a
        success = self.held and self.pos[2] < -0.01
        r = 100.0 if success else -0.1 - 0.1 * float(np.sum(a ** 2))
        info = {"box": f"fake{self.box}", "success": success, "seal_fail": "", "force_truncated": False}
        return self._obs(), r, success, self.t >= 100, info


def _bl_fake_demos(tmp_path, keys=("state", "voxel"), n=3):
    import episodes
    from behavior_tree import BehaviorTree
    e = _BLFakeEnv(keys)
    eps = [episodes.rollout(BehaviorTree(0), e, seed=i, options={"box_index": i % 3}, keep_obs=True) for i in range(n)]
    path = str(tmp_path / "d.npz")
    episodes.save_demos(path, eps, {"boxes": "fake", "seed": 0, "env": {}})
    return e, eps, path


def test_bl_bt_logic_on_hand_made_states():
    from behavior_tree import DOWN, SUCK, UP, BTMemory, bt_action
    rng, mem, s = np.random.default_rng(0), BTMemory(), np.zeros(27, np.float32)
    assert np.array_equal(bt_action(s, mem, rng), DOWN)                       # free air: full-speed descent
    s[11] = -2.9
    assert np.array_equal(bt_action(s, mem, rng), DOWN)                       # -2.9 N is not contact yet
    s[11], s[8] = -3.5, 0.0                                                   # contact, nothing sucking: 3x suck
    got = [bt_action(s, mem, rng) for _ in range(3)]
    assert all(np.array_equal(g, SUCK) for g in got) and not mem.queue
    s[8] = -1.0                                                               # still contact, sucking nothing
    got = [bt_action(s, mem, rng) for _ in range(10)]
    assert all(np.array_equal(g, UP) for g in got[:4])
    xy = np.array([g[:2] for g in got[4:]])
    assert np.allclose(xy, xy[0]) and np.isclose(np.linalg.norm(xy[0]), 1.0)  # 6x one random unit xy direction
    assert np.allclose(np.array(got[4:])[:, 2:], 0)
    s[8], s[11] = 1.0, 0.0                                                    # gripped: up ...
    assert np.array_equal(bt_action(s, mem, rng), UP) and mem.gripped
    s[8], s[11] = -1.0, -5.0                                                  # ... and up for good (public code)
    assert np.array_equal(bt_action(s, mem, rng), UP) and mem.gripped
    mem = BTMemory()                                                          # paper III-A variant:
    s[8], s[11] = 1.0, 0.0
    assert np.array_equal(bt_action(s, mem, rng, retry_lost_grip=True), UP) and mem.gripped
    s[8] = 0.0                                                                # grip lost on the lift -> re-attempt:
    got = [bt_action(s, mem, rng, retry_lost_grip=True) for _ in range(10)]   # 4x up, 6x one random unit xy
    assert not mem.gripped and all(np.array_equal(g, UP) for g in got[:4])
    assert np.isclose(np.linalg.norm(got[4][:2]), 1.0) and np.allclose(np.array(got[4:])[:, 2:], 0)


def test_bl_bt_policy_retries_and_is_seeded():
    import episodes
    from behavior_tree import BehaviorTree
    e = _BLFakeEnv()
    ep = episodes.rollout(BehaviorTree(0), e, seed=0, options={"box_index": 0})
    assert ep["success"] and ep["steps"] < 15                                # plain box: down, suck, up
    runs = [episodes.rollout(BehaviorTree(0), e, seed=s, options={"box_index": 1}) for s in range(6)]
    retried = [r for r in runs if (r["actions"][:, 2] < 0).sum() > 4 and r["steps"] > 12]
    assert retried, "the hole side never made the BT back up and move sideways"
    a1 = episodes.rollout(BehaviorTree(3), e, seed=3, options={"box_index": 1})["actions"]
    a2 = episodes.rollout(BehaviorTree(3), e, seed=3, options={"box_index": 1})["actions"]
    assert np.array_equal(a1, a2)


def test_bl_demo_round_trip(tmp_path):
    import episodes
    e, eps, path = _bl_fake_demos(tmp_path)
    d = episodes.load_demos(path, e.observation_space)
    assert d["meta"]["obs"] == ["state", "voxel"] and list(d["episode_lengths"]) == [len(x["actions"]) for x in eps]
    assert d["obs"]["voxel"].dtype == np.uint8 and d["actions"].dtype == np.float32 and d["terminated"].dtype == bool
    j0 = 0
    for i, ep in enumerate(eps):
        T = len(ep["actions"])
        for t in (0, T - 1):
            j = j0 + t
            assert np.array_equal(d["obs"]["state"][d["obs_index"][j]], ep["obs"]["state"][t])
            assert np.array_equal(d["obs"]["voxel"][d["next_obs_index"][j]], ep["obs"]["voxel"][t + 1])
            assert np.array_equal(d["actions"][j], ep["actions"][t]) and d["rewards"][j] == ep["rewards"][t]
        assert d["success"][i] == ep["success"] and d["terminated"][j0 + T - 1] == ep["terminated"][-1]
        j0 += T
    only_state = _bl_gym.spaces.Dict({"state": e.observation_space["state"]})
    assert set(episodes.load_demos(path, only_state)["obs"]) == {"state"}    # extra keys are dropped


def test_bl_demo_bad_files_one_line_errors(tmp_path):
    import episodes
    e, eps, path = _bl_fake_demos(tmp_path, keys=("state",), n=1)
    raw = open(path, "rb").read()
    cases = {}
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    cases["cut.npz"] = "truncated or corrupt"
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    cases["foreign.npz"] = "not a suction-serl demo file"
    (tmp_path / "text.npz").write_text("hello")
    cases["text.npz"] = "not an .npz archive"
    for name, what in cases.items():
        with pytest.raises(ValueError) as ei:
            episodes.load_demos(str(tmp_path / name))
        msg = str(ei.value)
        assert msg.startswith(str(tmp_path / name) + ":") and what in msg and "\n" not in msg, msg
    voxel_env = _BLFakeEnv(("state", "voxel"))
    with pytest.raises(ValueError, match="another observation layout") as ei:
        episodes.load_demos(path, voxel_env.observation_space)               # state-only file, env wants voxel
    assert path in str(ei.value) and "voxel" in str(ei.value)
    wide = _bl_gym.spaces.Dict({"state": _bl_gym.spaces.Box(-np.inf, np.inf, (30,), np.float32)})
    with pytest.raises(ValueError, match="another observation layout"):
        episodes.load_demos(path, wide)
    with pytest.raises(FileNotFoundError):
        episodes.load_demos(str(tmp_path / "missing.npz"))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]    # atomic write left no temp file


def test_bl_temporal_ensemble_math():
    import episodes

    class Seq:
        def reset(self, seed=None):
            self.t = 0

        def act(self, obs):
            self.t += 1
            return np.full(7, float(self.t), np.float32)                    # a^s_t = t + 1 in every dim

    te = episodes.TemporalEnsemble(Seq())
    te.reset(0)
    got = [te.act({})[0] for _ in range(5)]
    want = [0.5 * 1, 0.5 * 2 + 0.3 * 1, 0.5 * 3 + 0.3 * 2 + 0.2 * 1, 0.5 * 4 + 0.3 * 3 + 0.2 * 2 + 0.1 * 1,
            0.5 * 5 + 0.3 * 4 + 0.2 * 3 + 0.1 * 2]
    assert np.allclose(got, want)                                            # unnormalised: weights sum to 1.1
    te.reset(0)
    assert np.isclose(te.act({})[6], 0.5)                                    # buffer zeroed, suction ensembled too
    ten = episodes.TemporalEnsemble(Seq(), normalize=True)
    ten.reset(0)
    vals = [ten.act({})[0] for _ in range(4)]
    assert np.isclose(vals[3], (0.5 * 4 + 0.3 * 3 + 0.2 * 2 + 0.1 * 1) / 1.1)


def test_bl_smoothness_and_summary_by_hand():
    import episodes
    a = np.zeros((4, 7), np.float32)
    a[:, 0] = [0, 1, 1, 3]                    # diffs 1, 0, 2 -> L2 sqrt(5)
    a[:, 2] = [1, 1, 1, 1]                    # constant -> 0
    a[:, 6] = [0, 1, 0, 1]                    # suction is not a motion dim
    assert np.isclose(episodes.smoothness(a), np.sqrt(5) / 6)
    assert np.isclose(episodes.action_difference(a), np.sqrt(2) + 1 + np.sqrt(5))
    assert episodes.smoothness(a[:1]) == 0.0
    rows = [dict(success=s, time=t, smoothness=0.0, action_difference=0.0, **{"return": r})
            for s, t, r in [(True, 2.0, 90.0), (True, 4.0, 70.0), (False, 10.0, -30.0)]]
    m = episodes.summarize(rows)
    assert np.isclose(m["success_rate"], 2 / 3) and np.isclose(m["return_mean"], 130 / 3)
    assert np.isclose(m["return_std"], 10.0) and np.isclose(m["time_std"], 1.0)       # std over successes only
    assert np.isclose(m["time_mean"], 16 / 3) and np.isclose(m["time_std_all"], np.std([2, 4, 10]))


def test_bl_evaluate_same_seed_same_numbers():
    import episodes
    from behavior_tree import BehaviorTree
    e = _BLFakeEnv()
    r1 = episodes.evaluate(BehaviorTree(0), e, episodes=6, seed=5, progress=False)
    r2 = episodes.evaluate(BehaviorTree(0), e, episodes=6, seed=5, progress=False)
    assert r1 == r2 and r1["episodes"] == 6
    assert [r["box"] for r in r1["rows"]][:4] == ["fake0", "fake1", "fake2", "fake0"]
    assert [r["seed"] for r in r1["rows"]] == list(range(5, 11))
    r3 = episodes.evaluate(BehaviorTree(0), e, episodes=6, seed=5, temporal_ensemble=True, progress=False)
    assert r3["smoothness"] < r1["smoothness"]                                # ensembling smooths the BT's steps


def test_bl_expert_grasp_points_avoid_ties_holes_edges():
    import env
    from behavior_tree import TIE_HALF_WIDTH, safe_grasp_points
    b = env.BoxSpec("t", (0.30, 0.24, 0.16), zip_ties=[(0.03, 0.0), (0.0, 60.0)], hole=(-0.06, -0.05, 0.05, 0.04))
    pts, clear = safe_grasp_points(b, 0.015, 0.004)
    assert len(pts) > 20 and (clear > 0.004).all()
    assert (np.abs(pts[:, 1] - 0.03) > 0.015 + TIE_HALF_WIDTH).all()                   # tie along x at y = 3 cm
    n60 = np.array([-np.sin(np.pi / 3), np.cos(np.pi / 3)])
    assert (np.abs(pts @ n60) > 0.015 + TIE_HALF_WIDTH).all()                        # tie through the centre at 60 deg
    gap = np.hypot(np.maximum(np.abs(pts[:, 0] + 0.06) - 0.025, 0), np.maximum(np.abs(pts[:, 1] + 0.05) - 0.02, 0))
    assert (gap > 0.015).all() and (np.abs(pts) < np.array([0.15, 0.12]) - 0.015).all()  # hole rim and edges


def test_bl_real_env_bt_and_expert_pick():
    import env
    import episodes
    from behavior_tree import BehaviorTree, ScriptedExpert
    e = env.BoxPickEnv(obs=("state",), boxes="seen")
    try:
        names = [b.name for b in e.boxes]
        plain, tie = names.index("brown_medium"), names.index("zip_tie_cross")
        ep = episodes.rollout(BehaviorTree(0), e, seed=0, options={"box_index": plain})
        assert ep["success"] and ep["return"] > 50, (ep["steps"], ep["info"])
        ex = ScriptedExpert(e, 0)
        for i in (plain, tie):                                         # the tie crosses the start pose
            ep = episodes.rollout(ex, e, seed=1, options={"box_index": i})
            assert ep["success"] and ep["steps"] < 40, (names[i], ep["steps"], ep["info"])
        r1 = episodes.evaluate(BehaviorTree(0), e, episodes=3, seed=4, progress=False)
        r2 = episodes.evaluate(BehaviorTree(0), e, episodes=3, seed=4, progress=False)
        assert r1["rows"] == r2["rows"]                                # same seed -> identical numbers
    finally:
        e.close()


def test_bl_cli_bad_values_one_line(tmp_path):
    for cmd in (["evaluate.py", "--policy", "bt", "--boxes", "nope"], ["evaluate.py", "--policy", "no_such_run"],
                ["teleop.py", "--device", "glove"]):
        p = _bl_sp.run([_bl_sys.executable, *cmd], capture_output=True, text=True, timeout=60, cwd=_BL_ROOT)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith(("pybullet build", "argv"))]
        assert p.returncode == 2 and len(lines) == 1 and cmd[-1] in lines[0], (cmd, p.stderr)


def test_bl_teleop_scripted_records_loadable_demos(tmp_path):
    import env
    import episodes
    out = tmp_path / "demo.npz"
    p = _bl_sp.run([_bl_sys.executable, "teleop.py", "--device", "scripted", "--episodes", "2", "--obs", "voxel",
                    "--boxes", "seen", "--seed", "0", "--out", str(out)], capture_output=True, text=True, timeout=120,
                   cwd=_BL_ROOT)
    assert p.returncode == 0 and "kept 2 of 2" in p.stdout, p.stdout + p.stderr
    e = env.BoxPickEnv(obs=("state", "voxel"), boxes="seen")
    d = episodes.load_demos(str(out), e.observation_space)
    e.close()
    assert d["success"].all() and d["obs"]["voxel"].shape[1:] == (50, 50, 40) and d["obs"]["voxel"].max() == 1
    assert d["meta"]["obs"] == ["state", "voxel"] and len(d["obs"]["state"]) == d["episode_lengths"].sum() + 2


def test_bl_teleop_ctrl_c_keeps_finished_episodes(tmp_path):
    import signal

    import episodes
    out = tmp_path / "cut.npz"
    # the child starts with Ctrl-C's default action, as from a terminal: a shell's background job (CI launched with
    # `&`, nohup) ignores SIGINT, children inherit that, and Python then never raises KeyboardInterrupt
    p = _bl_sp.Popen([_bl_sys.executable, "teleop.py", "--device", "scripted", "--episodes", "100000", "--obs", "state",
                      "--out", str(out)], stdout=_bl_sp.PIPE, stderr=_bl_sp.STDOUT, text=True, cwd=_BL_ROOT,
                     preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    for line in p.stdout:                                             # interrupt once two episodes are done
        if line.startswith("episode 1 "):
            p.send_signal(signal.SIGINT)
            break
    # a SIGINT that lands while CPython runs a finalizer (__del__) is printed as "Exception ignored" and lost: once
    # under a loaded CI, the first Ctrl-C never arrived. A user presses again; so does the test, at most twice more.
    # On a machine loaded with other jobs an episode and the save can take tens of seconds: a minute for each
    for _ in range(3):
        try:
            rest = p.communicate(timeout=60)[0]
            break
        except _bl_sp.TimeoutExpired:
            p.send_signal(signal.SIGINT)
    else:
        p.kill()
        raise AssertionError("teleop.py did not stop after 3 SIGINTs")
    assert p.returncode == 0 and "interrupted" in rest, rest
    d = episodes.load_demos(str(out))
    assert 2 <= len(d["episode_lengths"]) < 100000 and d["meta"]["episodes_run"] == len(d["episode_lengths"])


def test_bl_evaluate_cli_outputs(tmp_path):
    import json
    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text("env_steps,episode_return,success\n100,-20,0\n200,10,0.5\n300,60,1\n")
    out = {k: str(tmp_path / f"o.{k}") for k in ("json", "mp4", "png")}
    p = _bl_sp.run([_bl_sys.executable, "evaluate.py", "--policy", "expert", "--boxes", "seen", "--episodes", "2",
                    "--json", out["json"], "--video", out["mp4"], "--video-episodes", "1", "--plot", out["png"],
                    "--curves", str(run), "--no-progress"], capture_output=True, text=True, timeout=180, cwd=_BL_ROOT)
    assert p.returncode == 0, p.stderr
    assert "| Success [%] | Return | Time [s] | Smoothness d̄ |" in p.stdout and "| 100.0 |" in p.stdout, p.stdout
    res = json.load(open(out["json"]))
    assert {"success_rate", "return_mean", "return_std", "time_mean", "time_std", "smoothness", "episodes",
            "rows"} <= set(res) and res["episodes"] == 2 and len(res["rows"]) == 2 and res["success_rate"] == 1.0
    for f in (out["mp4"], out["png"], str(run / "curves.png")):
        assert _bl_os.path.getsize(f) > 1000, f
    p = _bl_sp.run([_bl_sys.executable, "evaluate.py", "--table", "bt", "expert", "--episodes", "1", "--no-progress"],
                   capture_output=True, text=True, timeout=180, cwd=_BL_ROOT)
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("| (")]
    assert p.returncode == 0 and len(rows) == 2 and "unseen: Success [%]" in p.stdout, p.stdout + p.stderr
    assert rows[1].count("**") >= 2                                   # the expert's best values are bold
# ==== end baselines ====

# ==== real ====
# Real-robot backend tests (real_robot.py, hardware.py) against the library-level fakes in testing_fakes.py
# (ur_rtde's RTDEControlInterface / RTDEReceiveInterface, a pyrealsense2 pipeline, a local URCap socket server and a
# pymodbus EPick server). No hardware and no network beyond 127.0.0.1.
import os as _real_os
import signal as _real_signal
import socket as _real_socket
import threading as _real_threading
import time as _real_time

from testing_fakes import (  # noqa: E402
    FAKE_TCP_OFFSET,
    FakeEpickModbus,
    FakeGripper,
    FakeRealSense,
    FakeRTDEControl,
    FakeRTDEReceive,
    FakeUrcapServer,
)

_REAL_MOUNT = {"tcp_offset": tuple(FAKE_TCP_OFFSET), "payload_mass_kg": 1.2, "payload_cog_m": (0.0, 0.0, 0.06)}
# the backends of tests not about the watchdog run it at 2 Hz: a loaded machine can stall the fake's control thread
# past 10 Hz's 100 ms, and the fake script (like ur_rtde's) then stops the arm; the watchdog test keeps 10 Hz
_REAL_CFG = dict(_REAL_MOUNT, watchdog_min_hz=2.0)


def _real_backend(dry_run=False, config=None, **kw):
    import real_robot
    recv = FakeRTDEReceive()
    ctrl = {}

    def factory(kind, ip):
        if kind == "receive":
            return recv
        ctrl.setdefault("c", FakeRTDEControl(recv))
        return ctrl["c"]
    grip = FakeGripper()
    cfg = config or real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0],
                                                       [0.2, -0.5, 0.06, 3.14, 0.0, 0.0]], **_REAL_CFG)
    kw.setdefault("handle_sigint", False)
    logs = []
    b = real_robot.RealBackend("127.0.0.1", camera_serials=(), config=cfg, dry_run=dry_run, rtde_factory=factory,
                               gripper_driver=grip, log=logs.append, **kw)
    return b, recv, ctrl.get("c"), grip, logs


def _real_until(cond, timeout=3.0):
    """Poll cond() (threads act asynchronously); True once it holds, False after timeout."""
    end = _real_time.monotonic() + timeout
    while not cond():
        if _real_time.monotonic() > end:
            return False
        _real_time.sleep(0.01)
    return True


def _real_closed_port():
    s = _real_socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_real_controller_sends_the_wrench_the_law_predicts():
    from scipy.spatial.transform import Rotation as R

    import controller
    b, recv, ctrl, _, _ = _real_backend()
    try:
        recv.speed = [0.01, -0.02, 0.005, 0.1, 0.0, -0.2]
        state = b.state()
        np.testing.assert_allclose(state.pos, recv.pose[:3])
        np.testing.assert_allclose(R.from_quat(state.quat).as_rotvec(), recv.pose[3:], atol=1e-9)
        b._set_mode("force")
        tpos = state.pos + np.array([0.01, -0.2, 0.003])          # y error beyond Delta = 0.05 m -> clipped
        tquat = (R.from_rotvec([0.0, 0.0, 0.1]) * R.from_quat(state.quat)).as_quat()
        b.set_target(tpos, tquat)
        n0 = len(ctrl.calls)
        b.advance(3)
        name, (frame, sel, wrench, ftype, limits) = [c for c in ctrl.calls[n0:] if c[0] == "forceMode"][-1]
        assert frame == [0.0] * 6 and sel == [1] * 6 and ftype == 2
        assert limits == list(b.cfg.forcemode_limits) == [0.5, 0.5, 0.1, 1.0, 1.0, 1.0]
        # translation: kp * clip(e, +-0.05) + kd * (-v)   (voxel-serl.md §4, kp 15000, kd 3300)
        expect_f = 15000.0 * np.clip(tpos - state.pos, -0.05, 0.05) - 3300.0 * np.array(recv.speed[:3])
        expect_f *= min(1.0, 150.0 / np.linalg.norm(expect_f))      # then the 150 N force cap, direction kept
        np.testing.assert_allclose(wrench[:3], expect_f, rtol=1e-6, atol=1e-6)
        ref = controller.ImpedanceController(controller.ControllerConfig())
        ref.reset(b.state())
        ref.set_target(tpos, tquat)
        np.testing.assert_allclose(wrench, ref.wrench(b.state()), rtol=1e-6, atol=1e-6)
        assert abs(wrench[5]) > 1.0                                  # the yaw error produces a torque
    finally:
        b.close()


def test_real_targets_are_clipped_to_the_safety_box():
    from scipy.spatial.transform import Rotation as R
    b, recv, ctrl, _, _ = _real_backend()
    try:
        q0 = b.state().quat
        b.set_target([1.5, 0.9, -0.3], (R.from_rotvec([0.6, 0.0, 2.0]) * R.from_quat(q0)).as_quat())
        pos, quat = b.target
        np.testing.assert_allclose(pos, [0.6, 0.1, -0.006])
        mrp = (R.from_quat(quat) * R.from_quat(q0).inv()).as_mrp()
        np.testing.assert_allclose(mrp, [0.05, 0.0, 0.2], atol=1e-9)
        b._set_mode("force")
        b.advance(2)
        w = np.array([c for c in ctrl.calls if c[0] == "forceMode"][-1][1][2])
        e = np.clip(np.array([0.6, 0.1, -0.006]) - np.array(recv.pose[:3]), -0.05, 0.05)  # to the clipped target
        f = 15000.0 * e
        np.testing.assert_allclose(w[:3], f * min(1.0, 150.0 / np.linalg.norm(f)), rtol=1e-6)  # 150 N cap
    finally:
        b.close()


def test_real_reset_motion_and_truncation_latch():
    b, recv, ctrl, grip, _ = _real_backend()
    try:
        pos, quat = b.nominal_start(1, np.random.default_rng(0))
        np.testing.assert_allclose(pos, [0.2, -0.5, 0.06])
        recv.pose[2] = 0.02                                          # start below safe_z -> speedL up first
        b.reset(pos, quat)
        names = ctrl.names()
        i = names.index("forceModeStop")
        assert names[i:].index("speedL") < names[i:].index("speedStop") < names[i:].index("moveL")
        assert ctrl.calls[names.index("moveL")][1][0] == b.cfg.reset_poses[1]
        assert ("forceModeSetDamping", (0.02,)) in ctrl.calls and "zeroFtSensor" in names[names.index("moveL"):]
        assert "forceMode" in names[names.index("moveL"):]
        assert "release" in grip.calls
        assert b.advance(2) is False
        recv.force = [0.0, 0.0, 60.0, 0.0, 0.0, 0.0]                 # > 20 N low-pass base-z force -> truncated
        b.advance(40)
        assert b.advance(1) is True
        recv.force = [0.0] * 6
        b.reset(pos, quat)
        assert b.advance(1) is False
    finally:
        b.close()


def test_real_reset_says_a_free_air_vacuum_reading():
    """A read-back that drifts to -1.2 kPa after `check` passed: every reset with no object held says so in one line."""
    import real_robot
    b, recv, ctrl, grip, logs = _real_backend()
    try:
        pos, quat = b.nominal_start(0, np.random.default_rng(0))
        b.reset(pos, quat)
        assert not any("registers vacuum" in m for m in logs), logs    # atmosphere: nothing said
        read = grip.read
        grip.read = lambda: (read()[0] - 1.2, read()[1])                 # OBJ 3 (no object), yet -1.2 kPa
        assert _real_until(lambda: b.state().pressure_kpa == -1.2)
        b.reset(pos, quat)
        said = [m for m in logs if "registers vacuum" in m]
        assert len(said) == 1 and "\n" not in said[0] and "-1.2 kPa" in said[0], logs
        st = b.state()                                                   # what the policy would see: a seal
        assert st.obj_status == 3 and real_robot.grip_status(st.obj_status, st.pressure_kpa) == 1.0
    finally:
        b.close()


def test_real_suction_command_goes_to_the_gripper():
    b, recv, ctrl, grip, _ = _real_backend()
    try:
        b.suction(1.0)
        b.advance(5)
        assert _real_until(lambda: b.state().obj_status == 2)
        assert grip.calls.count("grip") == 1                         # one grip: the command is consumed
        s = b.state()
        assert s.pressure_kpa == -50.0 and b.info()["seal"]
        b.suction(-1.0)
        b.advance(5)
        assert _real_until(lambda: b.state().obj_status == 3) and "release" in grip.calls
    finally:
        b.close()


def test_real_forcemode_failure_truncates_and_reconnects():
    b, recv, ctrl, _, logs = _real_backend()
    try:
        b._set_mode("force")
        assert b.advance(2) is False
        ctrl.force_mode_results = [False]
        assert b.advance(5) is True                                  # truncated ...
        assert b.reconnects == 1 and "reconnect" in ctrl.names()     # ... reconnected ...
        n = len(ctrl.calls)
        b.advance(3)                                                 # ... and carries on sending force mode
        assert "forceMode" in [c[0] for c in ctrl.calls[n:]]
        assert any("forceMode returned False" in m for m in logs)
        recv.connected = False                                       # an RTDE drop is handled the same way
        b.advance(3)
        assert recv.reconnects == 1 and b.reconnects == 2
        ctrl.force_mode_results = [False] * 10                       # reconnecting does not help: stop, loudly
        with pytest.raises(RuntimeError, match="forceMode keeps failing"):
            for _ in range(100):
                b.advance(5)
        assert "speedStop" in ctrl.names()
    finally:
        b.close()


def test_real_protective_stop_mid_episode_ends_it_in_one_line_and_never_reuploads():
    """The receive interface reports a protective stop mid-episode (the fake control script then refuses every
    command, as the real one does): the backend reports a truncation, so the env's step ends the episode (its
    force-truncation flag, terminated=True), one log line says so, no forceMode is sent after it,
    nothing reconnects or re-uploads the control script, and the next reset refuses with the same reason."""
    import env as _env
    import real_robot
    recv = FakeRTDEReceive()
    ctrl = FakeRTDEControl(recv)
    made = []
    logs = []
    cfg = real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], **_REAL_CFG)

    def factory(kind, ip):
        made.append(kind)
        return recv if kind == "receive" else ctrl
    e = _env.BoxPickEnv(backend="real", obs=("state",), robot_ip="127.0.0.1", config=cfg, camera_serials=(),
                        gripper_driver=FakeGripper(), rtde_factory=factory, handle_sigint=False, log=logs.append)
    try:
        e.reset(seed=0)
        reads = recv.safety_reads
        obs, r, term, trunc, info = e.step(np.zeros(7, np.float32))
        assert not (term or trunc) and recv.safety_reads - reads >= 5   # polled every control tick (10 per step)
        recv.safety_mode = 3                                          # protective stop (pendant: "PROTECTIVE STOP")
        obs, r, term, trunc, info = e.step(np.zeros(7, np.float32))
        assert term and info["force_truncated"] and not info["success"]   # the env's truncation flag ends it
        assert "protective stop" in e.backend.info()["safety_stop"]
        said = [m for m in logs if "protective stop" in m]
        assert len(said) == 1 and "\n" not in said[0] and "not re-uploaded" in said[0], logs
        n = len([c for c in ctrl.calls if c[0] == "forceMode"])
        assert e.backend.advance(10) is True
        assert len([c for c in ctrl.calls if c[0] == "forceMode"]) == n  # nothing sent to a stopped arm
        assert len([m for m in logs if "protective stop" in m]) == 1    # said once, not every tick
        with pytest.raises(real_robot.HardwareUnavailable, match="protective stop.*not re-uploaded"):
            e.reset(seed=1)
        assert made == ["receive", "control"]                         # no new interface ...
        assert not {"reconnect", "reuploadScript", "reconnect_control"} & set(ctrl.names())   # ... no re-upload
    finally:
        e.close()


def test_real_watchdog_stops_the_arm_when_the_control_thread_freezes():
    """setWatchdog(watchdog_min_hz) once after connecting, kickWatchdog every control tick; with the control thread
    frozen mid-episode (a stalled read: GC pause, GIL hog) the fake script, like ur_rtde's, stops the arm within
    1/min_hz on its own; once the thread runs again the refused forceMode truncates, reconnects and re-arms."""
    import real_robot
    b, recv, ctrl, _, logs = _real_backend(config=real_robot.RealConfig(
        reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], watchdog_min_hz=10.0, **_REAL_MOUNT))
    frozen, release = _real_threading.Event(), _real_threading.Event()
    try:
        assert [c for c in ctrl.calls if c[0] == "setWatchdog"] == [("setWatchdog", (10.0,))]
        assert ctrl.names().index("setWatchdog") < ctrl.names().index("zeroFtSensor")   # armed before any motion
        b._set_mode("force")
        k0, t0 = ctrl.kicks, b._ticks
        assert b.advance(20) is False
        assert ctrl.kicks - k0 >= b._ticks - t0 - 1 >= 19                  # one kick per control tick
        recv.speed = [0.05, 0.0, -0.05, 0.0, 0.0, 0.0]                     # force mode is pushing the arm
        read = b._read_state

        def stalled_read(*a, **kw):
            frozen.set()
            release.wait(10)
            return read(*a, **kw)
        b._read_state = stalled_read
        assert frozen.wait(2)
        t_frozen = _real_time.monotonic()
        assert _real_until(lambda: ctrl.watchdog_tripped, timeout=2.0)
        assert _real_time.monotonic() - t_frozen < 0.6                     # 100 ms at 10 Hz, plus scheduling
        assert recv.speed == [0.0] * 6 and "watchdog stop" in ctrl.names()
        b._read_state = read
        release.set()
        assert any(b.advance(5) for _ in range(5))                         # the refused forceMode truncates ...
        assert "reconnect" in ctrl.names()
        assert [c[0] for c in ctrl.calls].count("setWatchdog") == 2         # ... and the new script is re-armed
        n = len([c for c in ctrl.calls if c[0] == "forceMode"])
        b.advance(5)
        assert len([c for c in ctrl.calls if c[0] == "forceMode"]) > n and not ctrl.watchdog_tripped   # running again
    finally:
        release.set()
        b.close()


def test_real_advance_fills_the_step_period():
    b, recv, ctrl, _, logs = _real_backend()
    try:
        b._set_mode("force")
        b.advance(10)
        g1 = b._last_goal                                            # the tick this step ended on
        _real_time.sleep(0.05)                                       # the env's own work (frames, obs) in between
        b.advance(10)
        # the period is filled, not added: the next beat is g1 + 10 (not now + 10 = g1 + 15), whatever the load
        assert b._last_goal == g1 + 10 and b._ticks >= g1 + 10 and b.step_overruns == 0
        before = b.step_overruns
        _real_time.sleep(0.25)                                       # overrun: logged, the beat restarts from now
        n0 = b._ticks
        b.advance(10)
        assert b.step_overruns == before + 1 and any("overran" in m for m in logs)
        assert b._last_goal > g1 + 20 and b._last_goal > n0          # the beat restarts from now (one tick), not
        #                                                              from the stale g1 + 20 long passed
    finally:
        b.close()


def test_real_exception_mid_episode_stops_cleanly():
    b, recv, ctrl, grip, _ = _real_backend()
    b._set_mode("force")
    b.advance(2)
    recv.fail_after = recv.calls + 3
    with pytest.raises(RuntimeError, match="injected receive failure"):
        b.advance(50)
    names = ctrl.names()
    assert "forceModeStop" in names and "speedStop" in names and "stopScript" in names
    assert grip.calls[-2:] == ["release", "close"]
    assert not any(t.is_alive() for t in b._threads)
    with pytest.raises(RuntimeError):
        b.state()


def test_real_ctrl_c_mid_episode_stops_cleanly():
    prev = _real_signal.getsignal(_real_signal.SIGINT)
    b, recv, ctrl, grip, _ = _real_backend(handle_sigint=True)
    b._set_mode("force")
    timer = _real_threading.Timer(0.2, _real_os.kill, (_real_os.getpid(), _real_signal.SIGINT))
    timer.start()
    t0 = _real_time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        b.advance(500)                                               # 5 s episode, interrupted after 0.2 s
    assert _real_time.monotonic() - t0 < 2.0
    timer.join()
    names = ctrl.names()
    assert "forceModeStop" in names and "speedStop" in names
    assert "release" in grip.calls
    assert not any(t.is_alive() for t in b._threads)
    assert _real_signal.getsignal(_real_signal.SIGINT) is prev


def test_real_dry_run_prints_wrenches_and_never_moves():
    b, recv, ctrl, grip, logs = _real_backend(dry_run=True)
    try:
        assert ctrl is None                                          # no control interface: nothing can move
        pos, quat = b.nominal_start(0)
        b.reset(pos + [0.0, 0.0, 0.01], quat)
        b.suction(1.0)
        b.advance(20)
        assert _real_until(lambda: any(m.startswith("[dry-run] wrench") for m in logs))
        assert _real_until(lambda: any("would grip" in m for m in logs)) and "grip" not in grip.calls
    finally:
        b.close()
    assert "release" not in grip.calls


def test_real_unreachable_hardware_fails_fast_naming_it(monkeypatch, tmp_path):
    import hardware
    import real_robot
    port = _real_closed_port()
    monkeypatch.setattr(real_robot, "RTDE_PORT", port)
    t0 = _real_time.monotonic()
    with pytest.raises(real_robot.HardwareUnavailable, match=f"robot .*127.0.0.1:{port}"):
        real_robot.RealBackend("127.0.0.1", camera_serials=(), gripper="none", handle_sigint=False)
    assert _real_time.monotonic() - t0 < 3.0
    assert real_robot._cli(["check", "--robot-ip", "127.0.0.1"]) == 1          # the CLI says it in one line
    import env as _env  # the same through the env's backend flag
    t0 = _real_time.monotonic()
    with pytest.raises(real_robot.HardwareUnavailable, match=f"127.0.0.1:{port}"):
        _env.BoxPickEnv(backend="real", obs=("state",), robot_ip="127.0.0.1", gripper="none", handle_sigint=False)
    assert _real_time.monotonic() - t0 < 3.0
    with pytest.raises(hardware.HardwareUnavailable, match=f"127.0.0.1:{port}"):
        hardware.make_gripper(real_robot.RealConfig(robot_ip="127.0.0.1", gripper_port=str(port)))
    with pytest.raises(hardware.HardwareUnavailable, match=f"tcp:127.0.0.1:{port}|127.0.0.1:{port}"):
        hardware.ModbusTransport(f"tcp:127.0.0.1:{port}", timeout_s=0.5)
    with pytest.raises(hardware.HardwareUnavailable, match="/dev/ttyNOPE0"):
        hardware.ModbusTransport("/dev/ttyNOPE0")
    with pytest.raises(hardware.HardwareUnavailable, match="serial 999"):
        hardware.RealSenseCameras(["999"], rs=FakeRealSense())
    bad = tmp_path / "cfg.json"
    bad.write_text('{"robot_ip": "127.0.0.1", "reset_pose": []}')
    with pytest.raises(ValueError, match="reset_pose"):
        real_robot.RealConfig.from_json(str(bad))


def test_real_urcap_gripper_protocol():
    import hardware
    import real_robot
    srv = FakeUrcapServer()
    g = hardware.Gripper(hardware.UrcapTransport("127.0.0.1", srv.port, timeout_s=0.3))
    try:
        assert g.read() == (0.0, 3)
        g.grip()
        assert srv.lines[2:] == ["SET GTO 0", "SET ACT 0", "SET ACT 1", "GET STA", "SET POS 50 MOD 0", "SET GTO 1"]
        assert g.read() == (-50.0, 2)                                # vacuum -50 kPa, object at max pressure
        assert real_robot.grip_status(g.read()[1], g.read()[0]) == 1.0
        g.release()
        assert srv.lines[-1] == "SET ACT 1 ATR 1"
        assert g.read() == (0.0, 3)
        g.grip()                                                     # a new grip after a release sucks again
        assert g.read() == (-50.0, 2)
        srv.mute = True
        t0 = _real_time.monotonic()
        with pytest.raises(TimeoutError, match="GET POS"):
            g.read()
        assert _real_time.monotonic() - t0 < 1.0
    finally:
        g.close()
        srv.close()


def test_real_urcap_answers_without_terminator_are_read_at_once():
    """The URCap answers `ack` / `POS 50` with no newline (every public client compares recv() == b"ack"): SET and
    GET must complete in milliseconds, not at the 1 s timeout; a trailing newline and a value split over two packets
    are read too, and the answers stay in step with the requests."""
    import hardware
    for kw in ({}, {"terminator": b"\n"}, {"split_digits": True}):
        srv = FakeUrcapServer(**kw)
        t = hardware.UrcapTransport("127.0.0.1", srv.port, timeout_s=1.0)
        try:
            t0 = _real_time.monotonic()
            t.set(ACT=1)
            t.set(POS=50, MOD=0)
            t.set(GTO=1)
            assert t.get("POS") == {"POS": 50}, kw
            assert t.get("OBJ", "STA", "PR") == {"OBJ": 2, "STA": 3, "PR": 50}, kw
            t.set(ATR=1)
            assert t.get("POS", "OBJ") == {"POS": 100, "OBJ": 3}, kw
            assert _real_time.monotonic() - t0 < 0.5, (kw, _real_time.monotonic() - t0)   # 11 requests, no timeout
        finally:
            t.close()
            srv.close()


def test_real_modbus_gripper_registers():
    import hardware
    assert hardware.epick_unpack_status(hardware.epick_pack_status(
        {"ACT": 1, "GTO": 1, "STA": 3, "OBJ": 2, "VAS": 1, "FLT": 6, "PR": 50, "POS": 52})) == {
        "ACT": 1, "MOD": 0, "GTO": 1, "STA": 3, "OBJ": 2, "VAS": 1, "FLT": 6, "PR": 50, "POS": 52}
    assert hardware.epick_pack_request({"ACT": 1, "GTO": 1, "POS": 50, "SPE": 20, "FOR": 90}) == [
        0x0900, 50, (20 << 8) | 90]
    srv = FakeEpickModbus()
    g = hardware.Gripper(hardware.ModbusTransport(f"tcp:127.0.0.1:{srv.port}", timeout_s=0.5))
    try:
        assert g.read() == (0.0, 3)                                  # powered, inactive, no object
        g.grip()
        assert g.read() == (-50.0, 2)
        assert g.t.fields["GTO"] == 1 and g.t.fields["SPE"] == 20    # 2 s grip timeout in 0.1 s units
        g.release()
        assert g.read() == (0.0, 3)
        g.grip()                                                     # ATR cleared by the re-activation
        assert g.read() == (-50.0, 2) and g.t.fields["ATR"] == 0
    finally:
        g.close()
        srv.close()
    # a Modbus peer that accepts but never answers -> TimeoutError within the timeout
    mute = _real_socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(1)
    t = hardware.ModbusTransport(f"tcp:127.0.0.1:{mute.getsockname()[1]}", timeout_s=0.3)
    t0 = _real_time.monotonic()
    with pytest.raises(TimeoutError, match="status read"):
        hardware.Gripper(t).read()
    assert _real_time.monotonic() - t0 < 3.0
    t.close()
    mute.close()


def test_real_modbus_status_per_the_manual_register_map_with_fc03():
    """The fake EPick encodes status from the manual's map (not our unpack) and refuses FC04: each status field set
    alone to its widest value must read back as itself (a swapped bit, a shifted field or a wrong byte fails), every
    read is FC03, and the decoded action request is the manual's (rACT/rGTO/rPR/rSP/rFR)."""
    import hardware
    srv = FakeEpickModbus()
    t = hardware.ModbusTransport(f"tcp:127.0.0.1:{srv.port}", timeout_s=0.5)
    ours = {"gACT": "ACT", "gMOD": "MOD", "gGTO": "GTO", "gSTA": "STA", "gOBJ": "OBJ", "gVAS": "VAS", "gFLT": "FLT",
            "gPR": "PR", "gPO": "POS"}
    widest = {"gACT": 1, "gMOD": 3, "gGTO": 1, "gSTA": 3, "gOBJ": 3, "gVAS": 3, "gFLT": 15, "gPR": 255, "gPO": 255}
    try:
        patterns = [{k: (v if k == one else 0) for k, v in widest.items()} for one in widest]
        patterns += [{k: v & 1 for k, v in widest.items()}, {k: v & 2 for k, v in widest.items()},
                     {"gACT": 1, "gMOD": 1, "gGTO": 1, "gSTA": 3, "gOBJ": 2, "gVAS": 1, "gFLT": 6, "gPR": 50,
                      "gPO": 52}]
        for p in patterns:
            srv.status.update(p, kFLT=0)
            assert t.get(*ours.values()) == {ours[k]: v for k, v in p.items()}, p
        srv.status.update(gFLT=6, kFLT=9)                            # kFLT (upper nibble) is not gFLT
        assert t.get("FLT") == {"FLT": 6}
        assert set(srv.read_fcs) == {3}                              # holding registers, never input registers
        srv.status.update(dict.fromkeys(widest, 0), gOBJ=3, gPO=100)
        g = hardware.Gripper(t)
        g.grip()
        assert srv.requests[-1] == {"rACT": 1, "rMOD": 0, "rGTO": 1, "rATR": 0, "rPR": 50, "rSP": 20, "rFR": 90}
        assert g.read() == (-50.0, 2)
        g.release()
        assert srv.requests[-1]["rATR"] == 1 and srv.requests[-1]["rACT"] == 1 and g.read() == (0.0, 3)
        assert t.client.read_input_registers(hardware.EPICK_IN_ADDR, count=3, device_id=9).isError()   # FC04 refused
    finally:
        t.close()
        srv.close()


def test_real_pymodbus_pin_and_keyword():
    """requirements pin pymodbus>=3.10 (the `device_id=` keyword the transport passes; 3.6-3.9 call it `slave=`) and
    the installed client takes that keyword."""
    import inspect
    import re

    from pymodbus.client import ModbusTcpClient
    for name in ("requirements.txt", "requirements-real.txt"):
        text = open(_real_os.path.join(_real_os.path.dirname(_real_os.path.abspath(__file__)), name)).read()
        assert re.search(r"^pymodbus>=3\.1\d", text, re.M), name
    assert "device_id" in inspect.signature(ModbusTcpClient.read_holding_registers).parameters
    assert "device_id" in inspect.signature(ModbusTcpClient.write_registers).parameters


def test_real_cameras_frames_from_a_fake_pipeline():
    import hardware
    rs = FakeRealSense()
    cams = hardware.RealSenseCameras(["111", "222"], rs=rs, need_rgb=True, need_points=True)
    try:
        f = cams.frames(True, True, True)
        assert rs.started == ["111", "222"]
        assert f["rgb"].shape == (128, 128, 3) and f["rgb"].dtype == np.uint8
        assert (f["rgb"][..., 2] == 255).all() and (f["rgb"][..., 0] == 0).all()    # BGR -> RGB
        d = f["depth_m"]
        assert d.shape == (2, 128, 128) and d.dtype == np.float32
        # pixel (240, 300) -> crop col 176 -> cell (64, 47) (cells start at floor(k * 3.75)): the near pixel wins
        # the pool
        assert d[0, 64, 47] == pytest.approx(0.05) and np.median(d[0]) == pytest.approx(0.1)
        assert d[0, 0, 21] == 0.0 and d[0, 0, 23] > 0                                    # invalid block stays invalid
        p1, p2 = f["points"]
        assert p1.dtype == np.float32 and p1.shape[1] == 3 and len(p1) > 70000
        # camera 1 is tilted +31 deg about x, shifted +0.1025 m in y, and the fused frame sits 8.5 cm behind the lip:
        T = cams.fused_to_tool @ hardware.nominal_extrinsics()[0]
        assert T[2, 3] == pytest.approx(-0.085)
        centre = hardware.transform_points(T, np.array([[0.0, 0.0, 0.1]], np.float32))[0]
        assert np.min(np.linalg.norm(p1 - centre, axis=1)) < 2e-3
    finally:
        cams.close()
    assert not any(c.thread.is_alive() for c in cams.cams)
    lazy = hardware.RealSenseCameras(["111", "222"], rs=rs, open_now=False)      # serials checked, nothing streams
    try:
        assert rs.started == ["111", "222"] and lazy.cams == []
        assert set(lazy.frames(False, True, False)) == {"depth_m"} and not lazy.has_rgb
        assert lazy.frames(True, False, False)["rgb"].shape == (128, 128, 3)      # reopened with colour
        assert rs.started == ["111", "222"] * 3
    finally:
        lazy.close()


def test_real_icp_calibration_recovers_a_small_misalignment(tmp_path):
    from scipy.spatial.transform import Rotation as R

    import calibration
    import hardware
    rng = np.random.default_rng(0)

    def corner(n):                                                   # three orthogonal 4x4 cm faces, fused frame
        u = rng.uniform(-0.02, 0.02, (3, n, 2))
        faces = [np.c_[u[0], np.full(n, 0.12)], np.c_[np.full(n, -0.02), u[1, :, 0], 0.12 + (u[1, :, 1] - 0.02)],
                 np.c_[u[2, :, 0], np.full(n, -0.02), 0.12 + (u[2, :, 1] - 0.02)]]
        return np.concatenate(faces)
    T0 = hardware.nominal_extrinsics()
    delta = np.eye(4)
    delta[:3, :3] = R.from_rotvec([0.002, -0.003, 0.002]).as_matrix()
    delta[:3, 3] = [0.0003, -0.0002, 0.0004]
    true = np.stack([delta @ T0[0], T0[1]])                          # camera 1 is really mounted slightly off
    src = lambda: [hardware.transform_points(np.linalg.inv(true[i]), corner(4000)) for i in range(2)]
    out = str(tmp_path / "fusion.json")
    got = calibration.icp_calibrate(src, out, samples=3, initial=T0, log=lambda m: None)
    rel = lambda T: np.linalg.inv(T[1]) @ T[0]                       # what matters: camera 1 relative to camera 2
    err = lambda T: (np.degrees(R.from_matrix((rel(T) @ np.linalg.inv(rel(true)))[:3, :3]).magnitude()),
                     np.linalg.norm((rel(T) @ np.linalg.inv(rel(true)))[:3, 3]))
    assert err(T0)[0] > 0.2
    assert err(got)[0] < 0.05 and err(got)[1] < 1e-4
    np.testing.assert_allclose(hardware.load_calibration(out), got)
    hardware.save_calibration(str(tmp_path / "fusion.npy"), got)
    np.testing.assert_allclose(hardware.load_calibration(str(tmp_path / "fusion.npy")), got)
    with pytest.raises(FileNotFoundError, match="nope.npy"):
        hardware.load_calibration(str(tmp_path / "nope.npy"))


def test_real_env_episode_through_the_backend_flag():
    import env as _env
    recv = FakeRTDEReceive()
    ctrl = FakeRTDEControl(recv)
    grip = FakeGripper()
    import real_robot
    cfg = real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], box_names=["shelf_box"], **_REAL_CFG)
    rs = FakeRealSense()
    e = _env.BoxPickEnv(backend="real", obs=("state", "rgb", "depth", "voxel"), robot_ip="127.0.0.1", config=cfg,
                        camera_serials=("111", "222"), realsense=rs, gripper_driver=grip,
                        rtde_factory=lambda kind, ip: recv if kind == "receive" else ctrl, handle_sigint=False)
    try:
        obs, info = e.reset(seed=0)
        assert rs.started == ["111", "222"]                          # each camera opened once, with what obs needs
        assert info["box"] == "shelf_box" and "moveL" in ctrl.names()
        assert obs["rgb"].shape == (128, 128, 3) and obs["depth"].shape == (2, 128, 128, 1)
        assert obs["voxel"].shape == (50, 50, 40) and obs["state"].shape == (27,)
        assert obs["depth"].max() > 0                                # the fake plane at 10 cm is inside the 20 cm cap
        n = len([c for c in ctrl.calls if c[0] == "forceMode"])
        obs, r, term, trunc, info = e.step(np.array([0, 0, 1, 0, 0, 0, 1], np.float32))
        assert len([c for c in ctrl.calls if c[0] == "forceMode"]) > n        # the arm was driven during the step
        assert "grip" in grip.calls and not term
    finally:
        e.close()
    assert "speedStop" in ctrl.names() and grip.calls[-1] == "close"


def test_real_camera_freeze_mid_episode_stops_cleanly():
    import real_robot
    rs = FakeRealSense()
    recv = FakeRTDEReceive()
    ctrl = FakeRTDEControl(recv)
    grip = FakeGripper()
    b = real_robot.RealBackend("127.0.0.1", camera_serials=("111", "222"), obs=("state", "depth"), realsense=rs,
                               rtde_factory=lambda kind, ip: recv if kind == "receive" else ctrl,
                               gripper_driver=grip, handle_sigint=False, log=lambda m: None,
                               config=real_robot.RealConfig(camera_timeout_s=0.3, **_REAL_CFG))
    assert "filtered" not in b.cameras.raw()[0] and "color" not in b.cameras.raw()[0]   # only what obs needs
    b._set_mode("force")
    b.frames(False, True, False)
    for cam in b.cameras.cams:                                       # unplug: every grab raises from now on
        cam.pipe.wait_for_frames = lambda timeout_ms=0: (_ for _ in ()).throw(RuntimeError("Frame didn't arrive"))
    with pytest.raises(RuntimeError, match="camera 111"):
        for _ in range(20):
            b.frames(False, True, False)
            _real_time.sleep(0.05)
    assert "forceModeStop" in ctrl.names() and "speedStop" in ctrl.names() and "release" in grip.calls
    assert not any(t.is_alive() for t in b._threads)


def test_real_config_json_roundtrip(tmp_path):
    import real_robot
    cfg = real_robot.RealConfig(robot_ip="10.0.0.2", reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], box_names=["a"])
    path = str(tmp_path / "real.json")
    cfg.to_json(path)
    assert real_robot.RealConfig.from_json(path) == cfg
    import json
    bad = dict(json.load(open(path)), reset_poses=[[0.1, -0.4, 0.5, 3.1, 0.1, 0.0]])
    open(path, "w").write(json.dumps(bad))
    with pytest.raises(ValueError, match=r"reset_poses\[0\].*outside the safety box"):
        real_robot.RealConfig.from_json(path)


# --- reset lift near the elbow singularity: UR5e kinematics and the speedJ fallback -------------------------------
def _real_tcp(q):
    """Cup-lip TCP of the FK: 0.1 m along the flange's tool axis (ur5e.urdf tcp_joint) -> (pos (3,), rot (3, 3))."""
    import hardware
    T = hardware.ur5e_frames(q)[-1]
    return T[:3, 3] + 0.1 * T[:3, 2], T[:3, :3]


def test_real_ur5e_fk_matches_the_zero_pose_and_the_urdf():
    import pybullet
    from scipy.spatial.transform import Rotation as R

    import hardware
    T0 = hardware.ur5e_frames(np.zeros(6))[-1]
    # q = 0: arm stretched along -x, flange at (a2 + a3, -(d4 + d6), d1 - d5) = UR5e's zero pose, tool axis along -y
    np.testing.assert_allclose(T0[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(T0[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        urdf = _real_os.path.join(_real_os.path.dirname(_real_os.path.abspath(__file__)), "ur5e.urdf")
        rob = pybullet.loadURDF(urdf, useFixedBase=True, physicsClientId=cid)
        joints = {pybullet.getJointInfo(rob, j, physicsClientId=cid)[1].decode(): j
                  for j in range(pybullet.getNumJoints(rob, physicsClientId=cid))}
        arm = [joints[n + "_joint"]
               for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")]
        for q in np.random.default_rng(0).uniform(-np.pi, np.pi, (5, 6)):
            for j, qi in zip(arm, q):
                pybullet.resetJointState(rob, j, qi, physicsClientId=cid)
            link = pybullet.getLinkState(rob, joints["flange_joint"], computeForwardKinematics=True,
                                         physicsClientId=cid)
            T = hardware.ur5e_frames(q)[-1]
            np.testing.assert_allclose(link[4], T[:3, 3], atol=1e-6)
            np.testing.assert_allclose(R.from_quat(link[5]).as_matrix(), T[:3, :3], atol=1e-6)
            # the geometric Jacobian is the derivative of that FK (central differences)
            J, h = hardware.ur5e_jacobian(q), 1e-6
            for i in range(6):
                dq = np.eye(6)[i] * h
                Tp, Tm = hardware.ur5e_frames(q + dq)[-1], hardware.ur5e_frames(q - dq)[-1]
                np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * h), J[:3, i], atol=1e-6)
                np.testing.assert_allclose(R.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * h), J[3:, i],
                                           atol=1e-6)
    finally:
        pybullet.disconnect(cid)


def test_real_lift_joint_speeds_move_the_tcp_straight_up():
    from scipy.spatial.transform import Rotation as R

    import hardware
    # a generic pose (the reference's reset_Q): one finite-difference step along the DLS joint speeds
    q = np.array([np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
    qd, dt = hardware.ur5e_lift_qd(q, 0.25, 1.0), 1e-5
    (p0, r0), (p1, r1) = _real_tcp(q), _real_tcp(q + dt * qd)
    v, w = (p1 - p0) / dt, R.from_matrix(r1 @ r0.T).as_rotvec() / dt
    assert v[2] == pytest.approx(0.25, rel=0.01)                     # up at the commanded speed (within lambda's 1 %)
    assert np.linalg.norm(v[:2]) < 0.002 and np.linalg.norm(w) < 0.002
    # near stretched (elbow 0.15 rad), tool down, 2.6 cm above the table: closed loop at 100 Hz up to z = 0.1 m
    q = np.array([0.3, -0.15, 0.15, -np.pi / 2 + 0.15 - 0.15, -np.pi / 2, 0.0])
    p_start, r_start = _real_tcp(q)
    assert q[2] < hardware.SPEEDJ_BELOW_Q2 and p_start[2] < 0.03
    zs = []
    for _ in range(300):
        p, r = _real_tcp(q)
        zs.append(p[2])
        if p[2] >= 0.1:
            break
        qd = hardware.ur5e_lift_qd(q, 0.25, 1.0)
        assert np.max(np.abs(qd)) <= 1.0 + 1e-12                     # the joint cap
        q = q + 0.01 * qd
    assert zs[-1] >= 0.1 and np.all(np.diff(zs) > 0)                 # reached, never down
    assert np.linalg.norm(p[:2] - p_start[:2]) < 0.012               # sideways drift < 12 mm over 7.4 cm
    assert np.degrees(R.from_matrix(r @ r_start.T).magnitude()) < 0.2
    # exactly at the elbow singularity: finite, capped and still up
    q = np.array([0.3, -0.1, 0.0, -np.pi / 2 + 0.1, -np.pi / 2, 0.0])
    J = hardware.ur5e_jacobian(q)
    assert np.linalg.svd(J, compute_uv=False)[-1] < 1e-9
    qd = hardware.ur5e_lift_qd(q, 0.25, 1.0)
    assert np.all(np.isfinite(qd)) and np.max(np.abs(qd)) <= 1.0 + 1e-12 and (J @ qd)[2] > 0.05


def test_real_reset_lifts_with_speedj_near_the_singularity_else_speedl():
    import hardware
    import real_robot
    b, recv, ctrl, _, _ = _real_backend()
    try:
        pos, quat = b.nominal_start(0)
        recv.pose[2], recv.q = 0.02, [0.3, -0.15, 0.15, -np.pi / 2, -np.pi / 2, 0.0]   # low, elbow 0.15 < 0.5
        b.reset(pos, quat)
        names = ctrl.names()
        i0, i_move = names.index("forceModeStop"), names.index("moveL")
        lift = names[i0:i_move]
        assert "speedL" not in names and lift.count("speedJ") >= 4    # 2 cm per fake command, 0.02 -> 0.1 m
        last = max(k for k, n in enumerate(lift) if n == "speedJ")
        assert "speedStop" in lift[last:]
        calls = [c[1] for c in ctrl.calls if c[0] == "speedJ"]
        for k, (qd, acc, _) in enumerate(calls):                     # from the joints of this or the previous tick
            assert acc == b.cfg.up_joint_acc and max(map(abs, qd)) <= b.cfg.up_max_joint_speed + 1e-12
            assert any(np.allclose(qd, hardware.ur5e_lift_qd(c[2], b.cfg.up_speed, b.cfg.up_max_joint_speed))
                       for c in calls[max(k - 1, 0):k + 1])
        assert not np.allclose(calls[0][0], calls[-1][0])            # recomputed as the joints move
        n0 = len(ctrl.calls)                                         # elbow bent (1.5 rad): speedL as before
        recv.pose[2], recv.q = 0.02, [0.0, -1.5, 1.5, -1.5, -1.5, 0.0]
        b.reset(pos, quat)
        names = ctrl.names()[n0:]
        assert "speedJ" not in names and names.index("speedL") < names.index("speedStop") < names.index("moveL")
    finally:
        b.close()
    cfg = real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], motion_timeout_s=0.2, **_REAL_CFG)
    b, recv, ctrl, _, _ = _real_backend(config=cfg)                  # an arm that does not move: timeout, speedStop
    recv.pose[2], recv.q[2], ctrl.frozen = 0.02, 0.2, True
    with pytest.raises(TimeoutError, match="speedJ lift"):
        b.reset(*b.nominal_start(0))
    names = ctrl.names()
    assert "speedStop" in names[max(k for k, n in enumerate(names) if n == "speedJ"):] and "moveL" not in names
    assert not any(t.is_alive() for t in b._threads)


def test_real_rtde_down_at_construction_reconnects_before_the_first_read():
    import real_robot
    recv = FakeRTDEReceive()
    recv.connected = False                                           # the receive interface reports a drop at once
    ctrl, logs = FakeRTDEControl(recv), []
    b = real_robot.RealBackend("127.0.0.1", camera_serials=(), gripper_driver=FakeGripper(), log=logs.append,
                               rtde_factory=lambda kind, ip: recv if kind == "receive" else ctrl, handle_sigint=False,
                               **_REAL_CFG)
    try:
        assert recv.reconnects == 1 and b.reconnects == 1 and not any("failed" in m for m in logs)
        np.testing.assert_allclose(b.state().pos, recv.pose[:3])
        assert b.advance(1) is False                                 # no episode yet: nothing to truncate
    finally:
        b.close()


def test_real_reads_that_keep_failing_after_reconnects_end_with_one_clear_error():
    import real_robot

    class Flaky(FakeRTDEReceive):                                    # reconnect() says yes, the link stays down
        def reconnect(self):
            self.reconnects += 1
            return True
    recv = Flaky()
    recv.connected = False
    ctrl = FakeRTDEControl(recv)
    with pytest.raises(real_robot.HardwareUnavailable, match="keep failing after 3 reconnects"):
        real_robot.RealBackend("127.0.0.1", camera_serials=(), gripper_driver=FakeGripper(), log=lambda m: None,
                               rtde_factory=lambda kind, ip: recv if kind == "receive" else ctrl, handle_sigint=False,
                               **_REAL_CFG)
    assert recv.reconnects == 3


def test_real_non_finite_target_or_wrench_never_reaches_forcemode():
    b, recv, ctrl, grip, _ = _real_backend()
    try:
        b._set_mode("force")
        b.advance(2)
        kept = b.target
        with pytest.raises(ValueError, match="non-finite target"):   # e.g. a NaN action from a diverged policy
            b.set_target([np.nan, -0.4, 0.05], b.state().quat)
        assert b.target is kept and b.advance(2) is False            # still holding the previous target
        recv.speed = [np.nan] + [0.0] * 5                            # a NaN reading: the arm stops
        with pytest.raises(RuntimeError, match="non-finite wrench"):
            for _ in range(20):
                b.advance(2)
        assert all(np.all(np.isfinite(c[1][2])) for c in ctrl.calls if c[0] == "forceMode")
        assert "forceModeStop" in ctrl.names() and "speedStop" in ctrl.names() and "release" in grip.calls
        assert not any(t.is_alive() for t in b._threads)
    finally:
        b.close()


# --- the first day on the arm: strict fakes, TCP / payload, interruptible resets, D405 modes, hand-eye, check ---------
def _real_fake_robot(tcp_offset=None, async_polls=3):
    """A fake robot (receive + control) with the control interface's TCP and async-move length set."""
    recv = FakeRTDEReceive()
    ctrl = FakeRTDEControl(recv, tcp_offset=FAKE_TCP_OFFSET if tcp_offset is None else tcp_offset,
                           async_polls=async_polls)
    return recv, ctrl, (lambda kind, ip: recv if kind == "receive" else ctrl)


def test_real_strict_fakes_refuse_names_and_arguments_the_libraries_do_not_have():
    """The fakes take only ur_rtde 1.6.5's / pyrealsense2 2.55's real API (tables from the wheels' bindings): a
    misspelled method, a keyword the binding does not name, a wrong order or count fails like the real library."""
    import testing_fakes
    recv, ctrl, _ = _real_fake_robot()
    pose = [0.1, -0.4, 0.2, 3.1, 0.0, 0.0]
    assert ctrl.moveL(pose, 0.1, 0.5, True) is True and ctrl.moveL(pose, speed=0.1, acceleration=0.5) is True
    with pytest.raises(AttributeError, match="moveLinear"):
        ctrl.moveLinear(pose)
    with pytest.raises(AttributeError, match="getActualTcpPose"):
        recv.getActualTcpPose()                                       # (the real one is getActualTCPPose)
    with pytest.raises(TypeError, match="incompatible"):
        ctrl.moveL(pose, 0.1, 0.5, True, 2.0)                         # one argument too many
    with pytest.raises(TypeError, match="incompatible"):
        ctrl.moveL(pose, acc=0.5)                                     # the binding's name is `acceleration`
    with pytest.raises(TypeError, match="incompatible"):
        ctrl.moveJ(0.5, pose)                                         # q and speed swapped
    with pytest.raises(TypeError, match="incompatible"):              # forceMode's arguments are positional only
        ctrl.forceMode(task_frame=[0.0] * 6, selection=[1] * 6, wrench=[0.0] * 6, type=2, limits=[0.1] * 6)
    with pytest.raises(TypeError, match="incompatible"):              # the type (an int) and the wrench swapped
        ctrl.forceMode([0.0] * 6, [1] * 6, 2, [0.0] * 6, [0.1] * 6)
    with pytest.raises(TypeError, match="incompatible"):
        ctrl.setPayload([0.0, 0.0, 0.06], 1.2)                        # setPayload(mass, cog)
    assert set(testing_fakes.UR_RTDE_CONTROL_API) >= {"moveL", "moveJ", "stopL", "stopJ", "getTCPOffset", "setPayload",
                                                      "getAsyncOperationProgress", "setWatchdog", "kickWatchdog"}
    rs = FakeRealSense()
    conf = rs.config()
    conf.enable_stream(rs.stream.depth, 640, 480, rs.format.z16, 15)
    with pytest.raises(TypeError, match="enable_stream"):
        conf.enable_stream(rs.stream.depth, 640, 480, 15, rs.format.z16)     # format and frame rate swapped
    with pytest.raises(TypeError, match="wait_for_frames"):
        rs.pipeline().wait_for_frames(5.0)                                    # timeout_ms is an int
    with pytest.raises(AttributeError, match="first_depth_sensors"):
        rs.context().query_devices()[0].first_depth_sensors()


def test_real_preflight_sets_the_payload_and_refuses_a_wrong_tcp_or_missing_mount():
    import real_robot
    cfg = real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]], **_REAL_CFG)
    kw = dict(camera_serials=(), gripper_driver=FakeGripper(), handle_sigint=False, log=lambda m: None)
    recv, ctrl, factory = _real_fake_robot()
    b = real_robot.RealBackend("127.0.0.1", config=cfg, rtde_factory=factory, **kw)
    try:
        names = ctrl.names()
        assert ("setPayload", (1.2, [0.0, 0.0, 0.06])) in ctrl.calls and recv.payload == 1.2
        assert names.index("setPayload") < names.index("zeroFtSensor")   # force at rest read with the payload set
        assert all(ok for _, ok, _ in b.checks) and [r[0] for r in b.checks] == [
            "safety mode", "robot mode", "TCP offset", "payload", "force at rest", "watchdog"]
    finally:
        b.close()
    for off, what in (([0.0, 0.0, 0.177, 0.0, 0.0, 0.0], "2.00 mm"),              # 2 mm longer cup
                      ([0.0, 0.0, 0.175, 0.0, np.radians(1.5), 0.0], "1.50 deg")):
        recv, ctrl, factory = _real_fake_robot(tcp_offset=off)
        with pytest.raises(ValueError, match="TCP offset") as e:
            real_robot.RealBackend("127.0.0.1", config=cfg, rtde_factory=factory, **kw)
        assert what in str(e.value) and "\n" not in str(e.value)
        assert "forceMode" not in ctrl.names() and "zeroFtSensor" not in ctrl.names()
    recv, ctrl, factory = _real_fake_robot(tcp_offset=[0.0, 0.0, 0.1754, 0.0, 0.0, 0.0])   # 0.4 mm: within 1 mm
    real_robot.RealBackend("127.0.0.1", config=cfg, rtde_factory=factory, **kw).close()
    import dataclasses
    for missing, what in (("tcp_offset", "tcp_offset is not stated"), ("payload_mass_kg", "payload_mass_kg is not")):
        recv, ctrl, factory = _real_fake_robot()
        bare = dataclasses.replace(cfg, **{missing: getattr(real_robot.RealConfig(), missing)})   # the default
        with pytest.raises(ValueError, match=what):
            real_robot.RealBackend("127.0.0.1", config=bare, rtde_factory=factory, **kw)


def test_real_check_prints_a_table_and_fails_on_a_wrong_tcp_force_at_rest_or_vacuum_in_free_air(monkeypatch, capsys):
    import json

    import real_robot
    robots = []

    def factory(kind, ip):                                            # a fresh fake robot per `check` run
        if kind == "receive":
            robots.append(FakeRTDEReceive(force=robots_force[0]))
            return robots[-1]
        ctrls.append(FakeRTDEControl(robots[-1], tcp_offset=robots_tcp[0]))
        return ctrls[-1]
    ctrls = []
    robots_force, robots_tcp = [[0.3, -0.2, 1.0, 0.0, 0.0, 0.0]], [FAKE_TCP_OFFSET]
    monkeypatch.setattr(real_robot, "probe_tcp", lambda host, port, timeout_s, what: None)
    monkeypatch.setattr(real_robot, "default_rtde_factory", factory)
    monkeypatch.setattr(real_robot, "make_gripper", lambda c: FakeGripper())
    env_kw = json.dumps(dict(robot_ip="10.0.0.2", camera_serials=[], **_REAL_MOUNT))
    assert real_robot._cli(["check", "--env-kw", env_kw]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {line.split("  ")[0]: line for line in out[1:-1]}
    assert out[0].split() == ["check", "result", "detail"] and out[-1] == "check OK"
    for name in ("robot (RTDE)", "safety mode", "TCP offset", "payload", "force at rest", "watchdog", "gripper"):
        assert name in rows and " pass " in rows[name], (name, out)
    assert "|F| 1.1 N" in rows["force at rest"] and "setWatchdog(10 Hz)" in rows["watchdog"]
    robots_tcp[0] = [0.0, 0.0, 0.19, 0.0, 0.0, 0.0]                   # 15 mm off
    robots_force[0] = [0.0, 0.0, 9.0, 0.0, 0.0, 0.0]                  # 9 N at rest: a wrong payload
    assert real_robot._cli(["check", "--env-kw", env_kw]) == 1
    out = capsys.readouterr().out.splitlines()
    rows = {line.split("  ")[0]: line for line in out[1:-1]}
    assert " FAIL " in rows["TCP offset"] and "15.00 mm" in rows["TCP offset"]
    assert " FAIL " in rows["force at rest"] and " pass " in rows["payload"]
    assert out[-1] == "check FAILED: TCP offset, force at rest" and " pass " in rows["gripper"]

    class OffsetGripper(FakeGripper):                                 # reads -1.5 kPa in free air, pump off
        def read(self):
            return self.pressure - 1.5, self.obj
    monkeypatch.setattr(real_robot, "make_gripper", lambda c: OffsetGripper())
    robots_tcp[0], robots_force[0] = FAKE_TCP_OFFSET, [0.3, -0.2, 1.0, 0.0, 0.0, 0.0]
    assert real_robot._cli(["check", "--env-kw", env_kw]) == 1        # the policy would see a seal in free air
    out = capsys.readouterr().out.splitlines()
    rows = {line.split("  ")[0]: line for line in out[1:-1]}
    assert " FAIL " in rows["gripper"] and "-1.5 .. -1.5 kPa over 20 reads, OBJ 3" in rows["gripper"]
    assert "20 of 20 reads register vacuum" in rows["gripper"] and out[-1] == "check FAILED: gripper"

    class WanderGripper(FakeGripper):                                 # at atmosphere at first, then -1.2 kPa
        n = 0

        def read(self):
            self.n += 1
            return self.pressure - 1.2 * (self.n > 10), self.obj      # the gripper thread reads at ~50 Hz
    monkeypatch.setattr(real_robot, "make_gripper", lambda c: WanderGripper())
    assert real_robot._cli(["check", "--env-kw", env_kw]) == 1        # one read at the start would have passed
    rows = {line.split("  ")[0]: line for line in capsys.readouterr().out.splitlines()[1:-1]}
    assert " FAIL " in rows["gripper"] and "-1.2 .. +0.0 kPa" in rows["gripper"], rows["gripper"]
    moved = [c[0] for ctl in ctrls for c in ctl.calls if c[0] in ("forceMode", "moveL", "moveJ", "speedL", "speedJ")]
    assert len(ctrls) == 4 and moved == []                            # check uploads the script, never moves


def test_real_reset_moves_are_asynchronous_and_ctrl_c_or_a_stop_ends_them_with_stopl_stopj():
    import hardware
    import real_robot
    tcp = list(FAKE_TCP_OFFSET)
    q = [0.3, -1.7, 1.9, -1.77, -1.57, 0.0]
    pose_q = hardware.tcp_from_q(q, tcp)
    prev = _real_signal.getsignal(_real_signal.SIGINT)
    for cfg_kw, move, stop in ((dict(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]]), "moveL", "stopL"),
                               (dict(reset_poses=[pose_q], reset_q=[q]), "moveJ", "stopJ")):
        cfg = real_robot.RealConfig(**cfg_kw, **_REAL_CFG)
        recv, ctrl, factory = _real_fake_robot(async_polls=100000)   # a move of ~1000 s at 100 polls/s
        b = real_robot.RealBackend("127.0.0.1", camera_serials=(), config=cfg, rtde_factory=factory,
                                   gripper_driver=FakeGripper(), log=lambda m: None, handle_sigint=True)
        timer = _real_threading.Timer(0.4, _real_os.kill, (_real_os.getpid(), _real_signal.SIGINT))
        timer.start()
        t0 = _real_time.monotonic()
        try:
            with pytest.raises(KeyboardInterrupt):
                b.reset(*b.nominal_start(0))
        finally:                                                      # a move that ended early: no stray Ctrl-C
            timer.cancel()
            b.close()
        assert _real_time.monotonic() - t0 < 2.5
        names = ctrl.names()
        i = names.index(move)
        assert ctrl.calls[i][1][-1] is True                           # asynchronous=True
        assert stop in names[i:] and ctrl.moving is None and recv.speed == [0.0] * 6   # the arm stopped
        assert names.count(stop) == 1 and "speedStop" in names[i:]
        assert not any(t.is_alive() for t in b._threads)
        assert _real_signal.getsignal(_real_signal.SIGINT) is prev
    # a protective stop mid-move: stopL, one clear error; a move that ends: no stop, forceMode follows
    recv, ctrl, factory = _real_fake_robot(async_polls=100000)
    b = real_robot.RealBackend("127.0.0.1", camera_serials=(), gripper_driver=FakeGripper(), log=lambda m: None,
                               rtde_factory=factory, handle_sigint=False,
                               config=real_robot.RealConfig(reset_poses=[[0.1, -0.4, 0.05, 3.1, 0.1, 0.0]],
                                                            **_REAL_CFG))
    _real_threading.Timer(0.3, lambda: setattr(recv, "safety_mode", 3)).start()
    with pytest.raises(real_robot.HardwareUnavailable, match="reset stopped: .*protective stop"):
        b.reset(*b.nominal_start(0))
    assert "stopL" in ctrl.names()
    b, recv, ctrl, _, _ = _real_backend()
    try:
        b.reset(*b.nominal_start(0))
        assert "stopL" not in ctrl.names() and "forceMode" in ctrl.names()[ctrl.names().index("moveL"):]
        assert [c for c in ctrl.calls if c[0] == "moveL"][-1][1][-1] is True   # asynchronous, polled to its end
    finally:
        b.close()


def test_real_reset_q_must_agree_with_reset_poses_by_forward_kinematics():
    from scipy.spatial.transform import Rotation as R

    import hardware
    import real_robot
    tcp = list(FAKE_TCP_OFFSET)
    q = [0.3, -1.7, 1.9, -1.77, -1.57, 0.0]
    pose = hardware.tcp_from_q(q, tcp)
    real_robot.RealConfig(reset_poses=[pose], reset_q=[q], tcp_offset=tcp).validate()
    moved = list(pose)
    moved[1] += 0.006                                                 # 6 mm > 5 mm
    with pytest.raises(ValueError, match=r"reset_q\[0\] puts the TCP 6.0 mm / 0.0 deg from reset_poses\[0\]"):
        real_robot.RealConfig(reset_poses=[moved], reset_q=[q], tcp_offset=tcp).validate()
    turned = pose[:3] + list((R.from_rotvec(pose[3:]) * R.from_euler("z", 3, degrees=True)).as_rotvec())
    with pytest.raises(ValueError, match="3.0 deg"):
        real_robot.make_config(reset_poses=[turned], reset_q=[q], tcp_offset=tcp)
    near = list(pose)
    near[0] += 0.004                                                  # 4 mm: within
    real_robot.make_config(reset_poses=[near], reset_q=[q], tcp_offset=tcp)
    with pytest.raises(ValueError, match="reset_q is given but tcp_offset is not"):
        real_robot.make_config(reset_poses=[pose], reset_q=[q])
    # the FK itself: the zero pose's flange (UR's DH: x = -(a2 + a3) ... ) plus a 0.175 m tool along the flange z
    T = __import__("hardware").ur5e_frames([0.0] * 6)[-1]
    np.testing.assert_allclose(hardware.tcp_from_q([0.0] * 6, tcp)[:3], T[:3, 3] + 0.175 * T[:3, 2], atol=1e-12)


def test_real_d405_mode_it_does_not_list_is_refused_naming_what_it_has_and_auto_exposure_is_on():
    import hardware
    rs = FakeRealSense(profiles=[p for p in __import__("testing_fakes").D405_PROFILES if p[2] != 640])
    with pytest.raises(ValueError) as e:
        hardware.RealSenseCameras(["111", "222"], rs=rs, need_rgb=False, need_points=False)
    msg = str(e.value)
    assert msg.startswith("camera 111: depth z16 640x480 at 15 fps is not a mode it lists; it has depth z16: ")
    assert "1280x720 at 5/15/30 fps" in msg and "848x480 at 5/15/30/60/90 fps" in msg and "\n" not in msg
    assert rs.started == []                                           # refused before any stream started
    cfg = hardware.HardwareConfig(width=848, height=480)              # a mode it has
    cams = hardware.RealSenseCameras(["111", "222"], cfg, rs=rs, need_rgb=True, need_points=False)
    cams.close()
    rs = FakeRealSense()
    cams = hardware.RealSenseCameras(["111", "222"], rs=rs, need_rgb=False, need_points=False)
    cams.close()
    assert rs.options == {"111": {"enable_auto_exposure": 1.0}, "222": {"enable_auto_exposure": 1.0}}


def test_real_stale_frames_are_dropped_counted_and_never_observed():
    import real_robot
    rs = FakeRealSense()
    recv, ctrl, factory = _real_fake_robot()
    b = real_robot.RealBackend("127.0.0.1", camera_serials=("111", "222"), obs=("state", "depth"), realsense=rs,
                               rtde_factory=factory, gripper_driver=FakeGripper(), handle_sigint=False,
                               log=lambda m: None, config=real_robot.RealConfig(camera_timeout_s=0.6, **_REAL_CFG))
    try:
        assert np.median(b.frames(False, True, False)["depth_m"]) == pytest.approx(0.1)
        assert b.info()["stale_frames"] == 0
        rs.frame_age_s = 0.5                                          # frames now arrive 0.5 s old (> 2 x 0.1 s)
        _real_time.sleep(0.05)
        _real_threading.Timer(0.25, lambda: setattr(rs, "frame_age_s", 0.0)).start()
        d = b.frames(False, True, False)["depth_m"]                   # waits for a fresh one
        assert np.median(d) == pytest.approx(0.1)                     # the stale frames (0.2 m) never came out
        assert b.info()["stale_frames"] >= 2
        rs.frame_age_s = 0.5                                          # stale for good: one clear error, not old data
        _real_time.sleep(0.3)
        with pytest.raises(RuntimeError, match="camera 111: no fresh frame for 0.6 s"):
            b.frames(False, True, False)
    finally:
        b.close()


def test_real_rgb_resize_by_cv2_is_the_exact_area_average():
    """cv2.resize(INTER_AREA) of the 480x480 crop to 128x128 against the exact pixel-area average (each output
    pixel averages a 3.75x3.75 pixel area, edge pixels weighted by their overlap): within rounding, and closer than
    the hand-made resize it replaced (whole-pixel cells of 3 or 4)."""
    import hardware
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 640, 3)).astype(np.uint8)
    W = np.zeros((128, 480))                                          # W[i, j]: pixel j's share of output pixel i
    for i in range(128):
        lo, hi = i * 3.75, (i + 1) * 3.75
        for j in range(int(lo), int(np.ceil(hi))):
            W[i, j] = min(hi, j + 1) - max(lo, j)
    W /= 3.75
    crop = img[:, 124:604].astype(np.float64)
    exact = np.stack([W @ crop[..., c] @ W.T for c in range(3)], -1)[..., ::-1]   # (128, 128, 3) RGB
    got = hardware.rgb_to_128(img).astype(np.float64)
    idx = np.floor(np.arange(128) * 480 / 128).astype(int)           # the replaced hand-made resize
    sums = np.add.reduceat(np.add.reduceat(crop, idx, axis=0), idx, axis=1)
    n = np.diff(np.r_[idx, 480])
    old = np.round(sums / (n[:, None, None] * n[None, :, None]))[..., ::-1]
    assert np.abs(got - exact).max() <= 1.0
    assert np.abs(got - exact).mean() < 0.5 * np.abs(old - exact).mean()
    flat = np.full((480, 640, 3), (10, 20, 30), np.uint8)
    assert (hardware.rgb_to_128(flat) == (30, 20, 10)).all()


def _real_look_at(eye, target, roll):
    """(4, 4) camera -> base for a camera at `eye` looking at `target` (z forward), turned by `roll` about z."""
    from scipy.spatial.transform import Rotation as R
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, np.cross(z, x), z] @ R.from_euler("z", roll).as_matrix()
    T[:3, 3] = eye
    return T


def _real_charuco_scene(K, n=15, seed=1):
    """A ChArUco board face up on the table, two wrist cameras at a known camera -> flange mount (X: the nominal
    +-31 deg, 10 cm aside), n flange poses 25-32 cm above the board, tilted 20-35 deg and turned up to 70 deg about
    the view axis, and render(T camera -> base) -> the (480, 640) image a pinhole camera K sees (warpPerspective)."""
    import cv2
    from scipy.spatial.transform import Rotation as R

    import calibration
    rng = np.random.default_rng(seed)
    board = calibration.make_board()
    px_m = 0.0005                                                     # board image: 0.5 mm per pixel
    art = board.generateImage((int(7 * 0.03 / px_m), int(5 * 0.03 / px_m)))
    X = []
    for s in (1.0, -1.0):
        T = np.eye(4)
        T[:3, :3] = R.from_euler("x", s * 31, degrees=True).as_matrix()
        T[:3, 3] = [0.0, s * 0.1025, 0.09]
        X.append(T)
    T_bb = np.eye(4)                                                  # board -> base: face up on the table (board
    T_bb[:3, :3] = R.from_euler("x", 180, degrees=True).as_matrix()   #   z points into the board, OpenCV's way)
    T_bb[:3, 3] = [-0.45, -0.3, 0.0]
    centre = (T_bb @ [0.105, 0.075, 0.0, 1.0])[:3]                    # the board's middle in the base frame
    flanges = []
    for _ in range(n):
        eye = centre + np.r_[rng.uniform(-0.16, 0.16, 2), 0.0] + [0, 0, rng.uniform(0.25, 0.32)]
        cam1 = _real_look_at(eye, centre + np.r_[rng.uniform(-0.02, 0.02, 2), 0.0], rng.uniform(-1.2, 1.2))
        flanges.append(cam1 @ np.linalg.inv(X[0]))

    def render(T_base_cam):
        T_cb = np.linalg.inv(T_base_cam) @ T_bb                       # board -> camera
        H = K @ np.c_[T_cb[:3, 0], T_cb[:3, 1], T_cb[:3, 3]] @ [[px_m, 0, px_m / 2], [0, px_m, px_m / 2], [0, 0, 1]]
        return cv2.warpPerspective(art, H, (640, 480), borderValue=255, flags=cv2.INTER_LINEAR)
    return board, X, flanges, render


def test_real_hand_eye_recovers_a_known_camera_to_flange_from_rendered_charuco_views(tmp_path):
    """Synthetic eye-in-hand: a ChArUco board (cv2.aruco) rendered by a pinhole camera at 10 flange poses, the
    camera -> flange transform known; the whole procedure (detect, solvePnP, calibrateHandEye, the refinement on
    the reprojection error, the atomic file) recovers it within 1 mm / 0.5 deg, and the file loads as the
    fusion extrinsics."""
    import json

    from scipy.spatial.transform import Rotation as R

    import calibration
    import hardware
    K = np.array([[430.0, 0, 320], [0, 430.0, 240], [0, 0, 1]])
    board, X, flanges, render = _real_charuco_scene(K, n=10)
    state = {"i": -1}

    def capture():
        T_f = flanges[state["i"]]
        return [(render(T_f @ X[c]), K, np.zeros(5)) for c in range(2)]
    out = str(tmp_path / "handeye.json")
    got, res = calibration.hand_eye_calibrate(capture, lambda: flanges[state["i"]], 10, out, FAKE_TCP_OFFSET, 0.085,
                                             board=board, between=lambda i: state.update(i=i), log=lambda m: None)
    for c in range(2):
        err = np.linalg.inv(X[c]) @ got[c]
        assert np.linalg.norm(err[:3, 3]) < 1e-3 and np.degrees(R.from_matrix(err[:3, :3]).magnitude()) < 0.5, err
        assert res[c]["poses"] >= 6 and res[c]["reprojection_px_rms"] < 0.5
    data = json.load(open(out))
    assert data["residuals"] == res and np.allclose(data["camera_to_flange"], got)
    fused = hardware.load_calibration(out)                            # the backend's file: camera -> fused
    T_tcp = np.eye(4)
    T_tcp[2, 3] = FAKE_TCP_OFFSET[2]
    f2t = np.eye(4)
    f2t[2, 3] = -0.085
    np.testing.assert_allclose(f2t @ fused[0], np.linalg.inv(T_tcp) @ got[0], atol=1e-9)
    with pytest.raises(ValueError, match="hand-eye needs >= 3 poses"):
        calibration.solve_hand_eye(flanges[:2], flanges[:2])
    with pytest.raises(RuntimeError, match="camera 1 saw the board at 0 of 3 poses"):   # nothing to see
        calibration.hand_eye_calibrate(lambda: [(np.full((480, 640), 255, np.uint8), K, np.zeros(5))] * 2,
                                       lambda: flanges[0], 3, out, FAKE_TCP_OFFSET, 0.085, log=lambda m: None)


def test_real_calibrate_hand_eye_cli_reads_the_arm_and_both_cameras(monkeypatch, tmp_path, capsys):
    """`real_robot.py calibrate --hand-eye`: the flange pose from RTDE receive (TCP pose minus tcp_offset), colour
    from both cameras with their own intrinsics (the strict pyrealsense2 fake, rendering the board), the operator's
    Enter between poses; the file holds the true camera -> flange."""
    import json

    from scipy.spatial.transform import Rotation as R

    import calibration
    import hardware
    import real_robot
    from hardware import pos_quat_to_ur_pose
    K = np.array([[0.667 * 640, 0, 320], [0, 0.667 * 640, 240], [0, 0, 1]])   # the fake D405's colour intrinsics
    board, X, flanges, render = _real_charuco_scene(K, n=8)
    rs, recv = FakeRealSense(), FakeRTDEReceive()
    T_tcp = hardware.pose_to_matrix(FAKE_TCP_OFFSET)
    now = {"i": 0}
    cam_of = {"111": 0, "222": 1}
    rs.color_fn = lambda serial: np.repeat(render(flanges[now["i"]] @ X[cam_of[serial]])[..., None], 3, -1)

    def enter(prompt):                                                # the operator moves the arm, then Enter
        now["i"] = int(prompt.split("/")[0].split()[-1]) - 1
        T = flanges[now["i"]] @ T_tcp
        recv.pose = pos_quat_to_ur_pose(T[:3, 3], R.from_matrix(T[:3, :3]).as_quat())
        return ""                                                     # (calibrate waits for frames after this)
    monkeypatch.setattr("builtins.input", enter)
    monkeypatch.setattr(calibration, "probe_tcp", lambda *a: None)
    monkeypatch.setattr(calibration, "default_rtde_factory", lambda kind, ip: recv)
    cams = hardware.RealSenseCameras
    monkeypatch.setattr(calibration, "RealSenseCameras", lambda serials, c=None, r=None, **k: cams(serials, c, rs, **k))
    out = str(tmp_path / "fusion.json")
    kw = json.dumps(dict(robot_ip="10.0.0.2", camera_serials=["111", "222"], **_REAL_MOUNT))
    assert real_robot._cli(["calibrate", "--env-kw", kw, "--hand-eye", "--samples", "8", "--out", out]) == 0
    got = np.array(json.load(open(out))["camera_to_flange"])
    for c in range(2):
        err = np.linalg.inv(X[c]) @ got[c]
        assert np.linalg.norm(err[:3, 3]) < 1e-3 and np.degrees(R.from_matrix(err[:3, :3]).magnitude()) < 0.5
    assert "hand-eye calibration -> " + out in capsys.readouterr().out
    assert not recv.connected                                         # disconnected at the end


def test_real_calibrate_icp_starts_from_the_configs_own_mount(monkeypatch, tmp_path):
    """`calibrate` (ICP) starts from the config's fusion_angle_deg / fusion_x_distance / fusion_y_distance, not from
    the paper's nominal 31 deg / 20.5 cm."""
    import json

    import calibration
    import hardware
    import real_robot
    seen = {}
    monkeypatch.setattr(calibration, "icp_calibrate", lambda sample, out, samples, initial, between: seen.update(
        initial=initial, points=sample()))
    rs = FakeRealSense()
    cams = hardware.RealSenseCameras
    monkeypatch.setattr(calibration, "RealSenseCameras", lambda serials, c=None, r=None, **k: cams(serials, c, rs, **k))
    kw = json.dumps({"camera_serials": ["111", "222"], "fusion_angle_deg": 30.5, "fusion_x_distance": 0.185,
                     "fusion_y_distance": -0.01})
    assert real_robot._cli(["calibrate", "--env-kw", kw, "--out", str(tmp_path / "f.npy")]) == 0
    np.testing.assert_allclose(seen["initial"], hardware.nominal_extrinsics(30.5, 0.185, -0.01))
    assert not np.allclose(seen["initial"], hardware.nominal_extrinsics())
    assert len(seen["points"]) == 2 and seen["points"][0].shape[1] == 3


# --- the documented example configuration, exactly as printed --------------------------------------------------------
def _real_readme_example_json() -> str:
    """The example configuration block: the first json block of docs/REAL_ROBOT.md."""
    here = _real_os.path.dirname(_real_os.path.abspath(__file__))
    section = open(_real_os.path.join(here, "docs", "REAL_ROBOT.md")).read()
    return section.split("```json\n", 1)[1].split("```", 1)[0]


def test_real_readme_example_config_runs_check_dry_run_and_the_env(monkeypatch, capsys, tmp_path):
    import json

    import env as _env
    import hardware
    import real_robot
    text = _real_readme_example_json()
    kw = json.loads(text)
    assert {"robot_ip", "camera_serials", "gripper", "reset_poses", "pos_low", "pos_high", "rot_limit_mrp"} <= set(kw)
    assert len(kw["reset_poses"]) == 2
    cfg = real_robot.make_config(**kw)
    assert cfg.reset_poses == kw["reset_poses"] and cfg.camera_serials == tuple(kw["camera_serials"])
    assert cfg.pos_low == tuple(kw["pos_low"]) and cfg.rot_limit_mrp == tuple(kw["rot_limit_mrp"])
    path = tmp_path / "real.json"
    path.write_text(text)
    assert real_robot.RealConfig.from_json(str(path)) == cfg         # the same block as a config file
    # the CLI with the exact block; the hardware replaced at the library boundary (sockets, ur_rtde, pyrealsense2)
    rs, seen = FakeRealSense(kw["camera_serials"]), []
    monkeypatch.setattr(real_robot, "probe_tcp", lambda host, port, timeout_s, what: seen.append((host, port)))
    made = {}                                                  # a fresh robot per run (close disconnects)

    def factory(kind, ip):
        if kind == "receive":
            made["r"] = FakeRTDEReceive()
            return made["r"]
        return FakeRTDEControl(made["r"])                      # check uploads the script (nothing moves)
    monkeypatch.setattr(real_robot, "default_rtde_factory", factory)
    monkeypatch.setattr(real_robot, "make_gripper", lambda c: seen.append((c.gripper, c.gripper_port)) or FakeGripper())
    cams = hardware.RealSenseCameras
    monkeypatch.setattr(real_robot, "RealSenseCameras", lambda serials, c=None, r=None, **k: cams(serials, c, rs, **k))
    assert real_robot._cli(["check", "--env-kw", text]) == 0
    out = capsys.readouterr().out
    assert "check OK" in out and f"robot (RTDE)   pass    {kw['robot_ip']}" in out
    assert (kw["robot_ip"], real_robot.RTDE_PORT) in seen and ("urcap", "") in seen
    assert rs.started[:2] == kw["camera_serials"]
    assert real_robot._cli(["dry-run", "--env-kw", text, "--seconds", "0.1"]) == 0
    assert "[dry-run] wrench" in capsys.readouterr().out
    assert real_robot._cli(["check", "--env-kw", json.dumps({"config": str(path)})]) == 0
    assert real_robot._cli(["check", "--env-kw", json.dumps(dict(kw, reset_pose=[]))]) == 1   # a typo: one line
    assert "reset_pose" in capsys.readouterr().err
    assert real_robot._cli(["check", "--env-kw", json.dumps(dict(kw, camera_serials=kw["camera_serials"][0]))]) == 1
    assert "camera_serials must be a list" in capsys.readouterr().err
    # the env (what train/evaluate/teleop build from --env-kw), with the test's fakes added
    recv = FakeRTDEReceive()
    ctrl = FakeRTDEControl(recv)
    e = _env.BoxPickEnv(backend="real", obs=("state",), **kw, gripper_driver=FakeGripper(), handle_sigint=False,
                        rtde_factory=lambda kind, ip: recv if kind == "receive" else ctrl)
    try:
        assert e.unwrapped.n_boxes == 2
        obs, info = e.reset(seed=0, options={"box_index": 1})
        assert info["box"] == kw["box_names"][1]
        assert [c for c in ctrl.calls if c[0] == "moveL"][-1][1][0] == kw["reset_poses"][1]
    finally:
        e.close()
# ==== end real ====


# ==== hardening: runs, signals, checkpoints ====
@pytest.fixture(scope="module")
def _hd_demos(tmp_path_factory):
    """Two scripted-expert state demos, recorded once for this section."""
    pytest.importorskip("pybullet")
    import train
    path = str(tmp_path_factory.mktemp("hd_demos") / "state_2.npz")
    train.record_demos(train.config_for("sac-state", n_demos=2), path)
    return path


def _hd_cfg(tmp_path, demos, **kw):
    """A tiny SAC-on-state run (a few seconds): no final evaluation, checkpoints every 20 steps."""
    import torch

    import train
    torch.set_num_threads(1)
    values = dict(steps=60, batch_size=8, utd=1, hidden=(16, 16), ensemble=2, training_starts=10, bc_warmstart=0,
                  eval_every=0, final_eval_episodes=0, checkpoint_every=20, runs_dir=str(tmp_path), run_name="run",
                  progress=False, threads=1, demos=demos)
    return train.config_for("sac-state", **{**values, **kw})


def _hd_resume(run, **kw):
    import train
    cfg = train.load_config(str(run))
    cfg.resume = str(run)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def _hd_slots(buf, n=None) -> dict:
    """A buffer's filled slots (observations, actions, rewards, flags) as plain arrays, the first n slots if given."""
    n = buf.size if n is None else n
    out = {f"obs.{k}": v[:n] for k, v in buf.obs.items()}
    out.update(action=buf.action[:n], reward=buf.reward[:n], terminated=buf.terminated[:n], valid=buf.valid[:n])
    return out


def test_harden_new_run_refuses_an_existing_run_dir_and_checks_inputs_before_writing(tmp_path, capsys, _hd_demos):
    import train
    base = ["--recipe", "sac-state", "--runs-dir", str(tmp_path), "--demos", _hd_demos, "--threads", "1"]
    run = tmp_path / "old"
    run.mkdir()
    (run / "config.json").write_text('{"an": "old run"}')
    (run / "progress.csv").write_text("step\n783\n")
    for argv in (base + ["--run-name", "old"], base + ["--run-name", "old", "--eval-boxes", "nowhere.json"]):
        with pytest.raises(SystemExit) as ex:
            train.main(argv)
        err = capsys.readouterr().err
        assert ex.value.code == 2 and err.count("\n") == 1, err
        if "--eval-boxes" not in argv:
            assert f"--resume {run}" in err and "--run-name" in err, err
    assert (run / "config.json").read_text() == '{"an": "old run"}'                 # never rewritten
    assert sorted(os.listdir(run)) == ["config.json", "progress.csv"]
    # the default run name (derived from the flags) is refused the same way: running a command twice
    name = train.default_run_name(train.parse_config(base)[0])
    (tmp_path / name).mkdir()
    (tmp_path / name / "checkpoint.pt").write_bytes(b"x")
    with pytest.raises(SystemExit) as ex:
        train.main(base)
    assert ex.value.code == 2 and f"--resume {tmp_path / name}" in capsys.readouterr().err
    # every input is checked before the run dir exists: a refused start leaves no directory behind
    (tmp_path / "junk.npz").write_bytes(b"not a demo file")
    bad_box = tmp_path / "box.json"
    bad_box.write_text('[{"name": 3}]')
    cases = [(["--demos", str(tmp_path / "junk.npz")], 1, "not a demo file"),
             (["--demos", str(tmp_path / "missing.npz")], 1, "not found"),
             (["--eval-boxes", str(bad_box)], 2, "--eval-boxes: "),
             (["--boxes", "nowhere"], 2, "--boxes: nowhere"),
             (["--env-kw", '{"camera_noise": -1}'], 1, "camera_noise"),                  # a bad value: the env says
             (["--obs", "depth", "--encoder", "depth-pretrained", "--pretrained", str(tmp_path / "no.pt")], 1,
              "no.pt")]
    for extra, code, says in cases:
        new = tmp_path / "runs_new"
        with pytest.raises(SystemExit) as ex:
            train.main(base + ["--runs-dir", str(new), "--run-name", "fresh"] + extra)
        out = capsys.readouterr()
        msg = out.err + (ex.value.code if isinstance(ex.value.code, str) else "")
        assert (1 if isinstance(ex.value.code, str) else ex.value.code) == code and says in msg, (extra, msg)
        assert msg.strip().count("\n") == 0 and not new.exists(), (extra, msg)
    # an empty dir made beforehand is used
    (tmp_path / "empty").mkdir()
    assert train.new_run_dir(train.config_for("sac-state", runs_dir=str(tmp_path), run_name="empty")) == \
        str(tmp_path / "empty")


def test_harden_bad_values_are_one_line_exit_2_before_anything(tmp_path, capsys):
    import train
    cases = [(["--batch-size", "0"], "--batch-size must be an integer >= 1, got 0"),
             (["--steps", "-5"], "--steps must be an integer >= 1, got -5"),
             (["--checkpoint-every", "0"], "--checkpoint-every must be"), (["--utd", "0"], "--utd must be"),
             (["--n-demos", "0"], "--n-demos must be"),
             (["--eval-every", "-1"], "--eval-every must be an integer >= 0"),
             (["--hidden", "64", "0"], "--hidden takes widths >= 1"), (["--ensemble", "0"], "--ensemble must be"),
             (["--subsample", "3", "--ensemble", "2"], "--subsample (3) must not exceed --ensemble (2)"),
             (["--updates-per-step", "0"], "--updates-per-step must be > 0"), (["--discount", "1.5"], "--discount"),
             (["--buffer-capacity", "1"], "--buffer-capacity must be >= 2"),
             (["--env-kw", '{"nope": 1}'], "--env-kw: unknown key(s) nope for the pybullet backend; valid keys: "
                                           "camera_noise, controller_cfg, ft_tare_samples, perturb, realtime, "
                                           "render_mode, rot_limit, start_rot_error, start_xy_error"),
             (["--env-kw", '{"boxes": "unseen"}'], "--env-kw: boxes is set by --boxes, not by --env-kw"),
             (["--env-kw", "{"], "--env-kw is not valid JSON"),
             (["--eval-boxes", str(tmp_path / "none.json")], "--eval-boxes: "),
             (["--agent", "bc", "--async"], "--async needs an RL agent"),
             (["--ft-filter", "-0.1"], "--ft-filter must be a time constant in [0, 10] s (0 = off), got -0.1")]
    for extra, says in cases:
        with pytest.raises(SystemExit) as ex:
            train.main(["--recipe", "sac-state", "--runs-dir", str(tmp_path / "runs")] + extra)
        err = capsys.readouterr().err
        assert ex.value.code == 2 and err.startswith("train.py: error: ") and err.count("\n") == 1, (extra, err)
        assert says in err, (extra, err)
    assert not (tmp_path / "runs").exists()
    # the valid keys are the env's own (those no flag sets) and the backend's keywords
    assert {"camera_noise", "realtime", "rot_limit"} <= set(_env_mod().env_kw_keys("pybullet"))
    assert {"robot_ip", "camera_serials", "dry_run", "calibration"} <= set(_env_mod().env_kw_keys("real"))
    assert not {"seed", "obs", "boxes", "backend", "gui"} & set(_env_mod().env_kw_keys("pybullet"))
    train.check_config(train.config_for("cpu"))                                      # every recipe passes
    for name in train.RECIPES:
        train.check_config(train.config_for(name))


def test_harden_demo_path_keyed_by_boxes_obs_and_env(tmp_path, monkeypatch):
    import json

    import episodes
    import logger
    import train
    box = [{"name": "b", "size": [0.2, 0.2, 0.1], "mass": 0.4, "color": [1, 0, 0]}]
    (tmp_path / "a.json").write_text(json.dumps(box))
    (tmp_path / "b.json").write_text(json.dumps(box, indent=3))                   # the same boxes, another layout
    (tmp_path / "c.json").write_text(json.dumps([dict(box[0], mass=0.5)]))
    path = {}
    for k, argv in dict(plain=[], unseen=["--boxes", "unseen"], a=["--boxes", str(tmp_path / "a.json")],
                        b=["--boxes", str(tmp_path / "b.json")], c=["--boxes", str(tmp_path / "c.json")],
                        kw=["--env-kw", '{"camera_noise": 2}'], voxel=["--obs", "voxel"],
                        n=["--n-demos", "5"], both=["--boxes", "unseen", "--env-kw", '{"camera_noise": 2}']).items():
        path[k] = train.default_demo_path(train.parse_config(["--recipe", "sac-state"] + argv)[0])
    assert path["plain"] == os.path.join("demos", "state_20.npz")                  # the shipped name, seen boxes
    assert path["unseen"] == os.path.join("demos", "state_20_unseen.npz")
    assert path["a"] == path["b"] != path["c"] and path["a"].startswith(os.path.join("demos", "state_20_boxes"))
    assert path["voxel"] == os.path.join("demos", "voxel_20.npz") and path["n"] == os.path.join("demos", "state_5.npz")
    assert len(set(path.values())) == len(path) - 1                                  # a == b only
    # a default-named file recorded for other boxes (older versions ignored --boxes) is refused, not reused
    monkeypatch.chdir(tmp_path)
    cfg = train.config_for("sac-state", n_demos=1)
    eps = [dict(obs={"state": np.zeros((2, 27), np.float32)}, actions=np.zeros((1, 7)), rewards=[0.0],
                terminated=[True], truncated=[False], success=True)]
    os.makedirs("demos")
    episodes.save_demos(train.default_demo_path(cfg), eps, {"boxes": "unseen", "env": {"obs": ["state"]}})
    with pytest.raises(ValueError, match=r"state_1.npz was recorded for boxes 'unseen' .* not this run's 'seen'"):
        train.demo_buffers(cfg, ("state",), logger.run_progress(cfg, train.agent_config(cfg), "r", None))
    episodes.save_demos(train.default_demo_path(cfg), eps, {"boxes": "seen", "env": {"obs": ["state"]}})
    online, demo = train.demo_buffers(cfg, ("state",), logger.run_progress(cfg, train.agent_config(cfg), "r", None))
    assert len(demo) == 1 and len(online) == 0
    # teleop.py's meta (README: `teleop.py --device scripted ... --out demos/voxel_20.npz`) is read the same way
    teleop_meta = {"boxes": "seen", "env": {"backend": "pybullet", "obs": ["state"], "boxes": "seen",
                                            "camera_noise": "2"}}
    episodes.save_demos(train.default_demo_path(cfg), eps, teleop_meta)
    with pytest.raises(ValueError, match="env kwargs"):
        train.demo_buffers(cfg, ("state",), logger.run_progress(cfg, train.agent_config(cfg), "r", None))
    cfg2 = train.config_for("sac-state", n_demos=1, env_kw='{"camera_noise": 2}')
    os.replace(train.default_demo_path(cfg), train.default_demo_path(cfg2))
    bar = logger.run_progress(cfg2, train.agent_config(cfg2), "r", None)
    assert len(train.demo_buffers(cfg2, ("state",), bar)[1]) == 1


def _hd_run_expecting_exit(cfg, code):
    import train
    with pytest.raises(SystemExit) as ex:
        train.train(cfg)
    assert ex.value.code == code


def test_harden_sigterm_and_sighup_save_like_ctrl_c_and_restore_handlers(tmp_path, monkeypatch, capsys, _hd_demos):
    """SIGTERM (plain loop, --async) and SIGHUP (BC) save a checkpoint holding exactly the steps taken, print the
    --resume command and exit 128 + signum; the handlers in place before come back."""
    import signal

    import torch

    import actors
    import agents
    import replay
    import train

    def mine(signum, frame):
        pass
    old = {s: signal.signal(s, mine) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        def patch(obj, name, at, sig):
            real, n = getattr(obj, name), {"calls": 0}

            def wrapped(*a, **kw):
                n["calls"] += 1
                if n["calls"] == at:
                    os.kill(os.getpid(), sig)                 # delivered inside the step: it ends, then the run stops
                return real(*a, **kw)
            monkeypatch.setattr(obj, name, wrapped)
        cases = [("plain", dict(), agents.SACAgent, "act", 31, signal.SIGTERM, 31),
                 ("bc", dict(agent="bc", obs="state", steps=10_000, batch_size=32), agents.BCAgent, "update", 45,
                  signal.SIGHUP, 45),
                 ("async", dict(async_=True, steps=5000, batch_size=8), actors, "store_actor_transition", 25,
                  signal.SIGTERM, 25)]
        for name, kw, obj, attr, at, sig, step in cases:
            cfg = _hd_cfg(tmp_path, _hd_demos, run_name=name, checkpoint_every=1000, **kw)
            patch(obj, attr, at, sig)
            with pytest.raises(SystemExit) as ex:
                (train.train_async if cfg.async_ else train.train)(cfg)
            monkeypatch.undo()
            run = tmp_path / name
            out = capsys.readouterr().out
            assert ex.value.code == 128 + sig, (name, ex.value.code)
            assert f"interrupted ({signal.Signals(sig).name}) at step {step}; saved {run}/checkpoint.pt " \
                   f"(continue with: python train.py --resume {run})" in out, (name, out)
            ck = torch.load(run / "checkpoint.pt", weights_only=False)
            assert ck["step"] == step, name
            if name != "bc":
                assert len(replay.ReplayBuffer.load(str(run / "online.npz"))) == step, name
            assert not [f for f in os.listdir(run) if f.endswith(".next")], name
            assert signal.getsignal(signal.SIGTERM) is mine and signal.getsignal(signal.SIGHUP) is mine
        # resumed, the plain run goes on from its step
        out = train.train(_hd_resume(tmp_path / "plain", steps=40))
        assert out["step"] == 40 and len(replay.ReplayBuffer.load(str(tmp_path / "plain" / "online.npz"))) == 40
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class _HdCrash(Exception):
    """A simulated crash (power cut, kill -9) at one step of a checkpoint write."""


def test_harden_checkpoint_crash_at_every_write_step_then_resume_loses_and_duplicates_nothing(tmp_path, monkeypatch,
                                                                                               _hd_demos):
    """Crash at each file operation of the checkpoint at step 40 (the parts' writes, the commit, the renames), then
    resume: the run continues from the last committed checkpoint (20 before the commit, 40 after) with its buffer
    exactly the uninterrupted run's first transitions, no progress row past it, and ends with exactly `steps`
    transitions; crashes that fall back to the same checkpoint end the same."""
    import csv

    import replay
    import train
    kw = dict(eval_every=20, eval_episodes=1)
    ref = train.train(_hd_cfg(tmp_path, _hd_demos, run_name="ref", **kw))
    ref_buf = replay.ReplayBuffer.load(str(tmp_path / "ref" / "online.npz"))
    assert ref["step"] == 60 and len(ref_buf) == 60
    real_save, real_replace = train.save_checkpoint, os.replace
    finals, k = {}, 0
    while True:
        k += 1
        calls = {"n": 0}

        def replace(a, b):
            calls["n"] += 1
            if calls["n"] == k:
                raise _HdCrash(f"crash at file operation {k}")
            return real_replace(a, b)

        def save(run_dir, cfg, agent, online, demo, state):
            if state["step"] != 40:
                return real_save(run_dir, cfg, agent, online, demo, state)
            monkeypatch.setattr(os, "replace", replace)
            try:
                return real_save(run_dir, cfg, agent, online, demo, state)
            finally:
                monkeypatch.setattr(os, "replace", real_replace)
        monkeypatch.setattr(train, "save_checkpoint", save)
        name = f"crash{k}"
        try:
            train.train(_hd_cfg(tmp_path, _hd_demos, run_name=name, **kw))
            crashed = False
        except _HdCrash:
            crashed = True
        monkeypatch.setattr(train, "save_checkpoint", real_save)
        if not crashed:
            break
        run = tmp_path / name
        if k == 1:  # a write torn by kill -9 leaves a temporary file and an uncommitted part: both are dropped
            (run / ".online.npz.s40-0123abcd.next.x1y2.tmp").write_bytes(b"torn")
            (run / "online.npz.s40-0badc0de.next").write_bytes(b"never committed")
        committed = 40 if k > 4 else 20       # 3 parts, then checkpoint.pt's rename commits, then 3 renames
        cfg = _hd_resume(run)
        _, _, online, _, _, state, progress, _, purge = train.setup(cfg, train_env=False)
        progress.close()
        assert state["step"] == committed and len(online) == committed and purge == committed + 1, k
        got, want = _hd_slots(online), _hd_slots(ref_buf, online.size)       # = the uninterrupted run's start:
        v = got["valid"]                                                         # its observations, and the
        assert all(np.array_equal(got[key], want[key]) for key in want if key.startswith("obs.")), k
        assert all(np.array_equal(got[key][v], want[key][v]) for key in want), k  # transitions stored by step 20/40
        assert sorted(f for f in os.listdir(run) if "next" in f or f.endswith(".tmp")) == [], k
        rows = list(csv.DictReader(open(run / "progress.csv")))
        assert all(int(r["step"]) <= committed for r in rows), k
        out = train.train(cfg)
        assert out["step"] == 60, k
        final = replay.ReplayBuffer.load(str(run / "online.npz"))
        assert len(final) == 60, k                                               # nothing lost, nothing twice
        rows = [(int(r["step"]), r["kind"]) for r in csv.DictReader(open(run / "progress.csv"))]
        assert len(rows) == len(set(rows)) and rows == sorted(rows), (k, rows)
        assert (40, "eval") in rows, k
        finals.setdefault(committed, []).append(_hd_slots(final))
    assert k == 8                                                                # 7 file operations per checkpoint
    for group in finals.values():                                               # deterministic from a checkpoint
        assert all(np.array_equal(g[key], group[0][key]) for g in group[1:] for key in group[0])
    assert set(finals) == {20, 40}


def test_harden_stopped_before_the_first_checkpoint(tmp_path, monkeypatch, capsys, _hd_demos):
    """Stopped during the warm start, a new run leaves no run dir; during the evaluation after it, its step-0
    checkpoint and the --resume command; a run dir killed before any checkpoint (config.json and rows only) resumes
    from the start, its old rows dropped."""
    import csv
    import shutil

    import agents
    import runs
    import train
    real_step = agents.SACAgent.bc_pretrain_step

    def interrupted(self, batch):
        raise runs.Interrupted(15)
    monkeypatch.setattr(agents.SACAgent, "bc_pretrain_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.train(_hd_cfg(tmp_path, _hd_demos, run_name="warm", bc_warmstart=5))
    assert not (tmp_path / "warm").exists()
    with pytest.raises(SystemExit) as ex:                                            # main says it in one line
        train.main(["--recipe", "sac-state", "--runs-dir", str(tmp_path), "--run-name", "warm", "--demos", _hd_demos,
                    "--bc-warmstart", "5", "--threads", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert ex.value.code == 143 and "interrupted (SIGTERM); before the run saved anything; no run dir was left" in err
    assert not (tmp_path / "warm").exists()
    monkeypatch.setattr(agents.SACAgent, "bc_pretrain_step", real_step)
    monkeypatch.setattr(train, "evaluate_agent", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(SystemExit) as ex:
        train.train(_hd_cfg(tmp_path, _hd_demos, run_name="evals", bc_warmstart=5, eval_every=20,
                                 eval_episodes=1))
    run = tmp_path / "evals"
    assert ex.value.code == 130 and f"--resume {run}" in capsys.readouterr().out
    monkeypatch.undo()
    monkeypatch.setattr(train, "finish", lambda *a, **k: (_ for _ in ()).throw(runs.Interrupted(1)))
    with pytest.raises(SystemExit) as ex:                                            # stopped in the final evaluation
        train.main(["--resume", str(run), "--steps", "21"])
    assert ex.value.code == 129 and f"{run} holds its last checkpoint (continue with: python train.py --resume " \
                                    f"{run})" in capsys.readouterr().err
    monkeypatch.undo()
    shutil.move(run / "checkpoint.pt", tmp_path / "ck.pt")                           # as if killed before it
    for f in os.listdir(run):
        if f not in ("config.json", "progress.csv"):
            os.remove(run / f)
    assert [r["kind"] for r in csv.DictReader(open(run / "progress.csv"))][:2] == ["warmstart", "eval"]
    out = train.train(_hd_resume(run))
    rows = [(r["step"], r["kind"]) for r in csv.DictReader(open(run / "progress.csv"))]
    assert out["step"] == 60 and rows.count(("0", "warmstart")) == 1 and rows[0] == ("0", "warmstart")
