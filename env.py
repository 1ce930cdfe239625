"""env.py — the last-inch vacuum box-picking environment (gymnasium) and its pybullet backend.

Owns: the observation/action/reward contract (`BoxPickEnv`, registered as "SuctionSERL/BoxPick-v0"), the box sets
(`BoxSpec`, `BOX_SETS`, `load_boxes`), the observation code both backends share (`depth_to_uint8`, `deproject`,
`voxelize`, the 27-D state), the `Backend` interface and `SimBackend` (UR5e from ur5e.urdf under torque-level impedance
control, an EPick-like suction cup with a ray-cast Dex-Net-3.0-style seal model, compound boxes with zip-ties / holes /
dents / tilt, two D405-like wrist cameras). `backend="real"` imports real_robot.RealBackend lazily.

Specification: the paper (Sutter et al., Sec. IV-A..C, V), reference/voxel-serl.md §2-§5 (layout, scaling, reward,
safety box, controller, cameras, voxel bounds) and reference/sim.md (seal recipe, UR5e DH, D405, boxes, EPick
read-back).

Frames. World/base: z up (sim: world = robot base frame). Tool/TCP frame: origin at the cup lip centre, +z along the
approach axis (down towards the box). Start frame = tool frame at reset. Actions, the state's 3-vectors and the voxel
grid's axes 0/1 are in the start frame; +z = down towards the box.

Deliberate deviations from the reference (documented, each for a reason):
- state force/torque/action are all in the START frame (contract; the reference mixes base/current-tool frames).
- `last_action` is zeroed at reset (the reference only zeroes it on success): rewards of an episode then depend only on
  its seed and actions.
- force truncation ends the episode with terminated=True (and info["force_truncated"]); the 100-step limit gives
  truncated=True.
- success also requires the box to be attached in sim (info["grasped"]); a leaky seal reads weak vacuum (pressure
  register in (0.1, 1)) but holds nothing.
- the position safety box is relative to the start pose (xy +-0.12 m, z from the floor to 0.15 m above the start),
  because sim boxes sit at varying places; orientation limits are the reference's, relative to the start orientation.
- the sim controller gains differ from the robot's (controller.SIM_CONTROLLER_CONFIG, reasons there) and the law runs
  at the 200 Hz physics rate; UR force mode's speed limits are emulated as extra damping above the limit.
- voxel point clouds come from 96 px renders (the depth/rgb observations are 128 px): 98 % of the 128 px occupancy at
  58 % of the cost. Sim-only: the wrist renders leave out what they cannot see (identical observations, fewer pixels).
- the suction constraint's force is capped at the vacuum force dP*A; the seal tears when the box slips off the lip
  (pull > dP*A) or, hanging free, on shear/peel/torsion beyond Dex-Net 3.0's contact limits (see SimBackend).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation as R

from backend import (ACTION_SCALE_POS, ACTION_SCALE_ROT, BOX_SETS, CONTROL_HZ, HZ, IMG, MAX_STEPS,
                     OBS_KEYS, STATE_LAYOUT, STATE_SCALE, VOXEL_SHAPE, Backend, BoxSpec, RobotState, deproject,
                     depth_to_uint8, grip_status, load_boxes, parse_env_kw, pressure_register, voxelize)
from sim import SimBackend

__all__ = ["BoxPickEnv", "BoxSpec", "BOX_SETS", "load_boxes", "parse_env_kw", "STATE_LAYOUT", "RobotState", "Backend",
           "depth_to_uint8", "deproject", "voxelize", "grip_status", "pressure_register", "HZ", "MAX_STEPS",
           "ACTION_SCALE_POS", "ACTION_SCALE_ROT"]

# episode constants (paper Sec. IV-B, reference voxel-serl.md §2)
R_GOAL = 100.0                # reward at the goal (paper IV-B)
TRUNCATION_PENALTY = 10.0     # extra cost of a force-truncated step (voxel-serl §2)
SUCCESS_LIFT_M = 0.01         # tool 1 cm above the start pose (reached_goal_state)
ROT_LIMIT = {"seen": (0.05, 0.05, 0.2), "unseen": (0.1, 0.1, 0.3)}  # MRP, ABS_POSE_LIMIT[3:] Final / Eval
POS_LIMIT_XY = 0.12           # m, xy safety box half-width around the start pose (sim choice, see docstring)
POS_LIMIT_UP = 0.15           # m, highest target above the start pose
START_XY_ERROR = {"seen": 0.01, "unseen": 0.01}   # m, uniform +- (RANDOM_XY_RANGE, Eval at HEAD)
START_ROT_ERROR = {"seen": 0.04, "unseen": 0.05}  # MRP, triangular(-r, 0, r) per axis, body frame (voxel-serl §2)
# extra start-pose error (rotation vector in the nominal start frame, rad) for the unseen box whose start estimate has
# a large angle error (paper V): 0.25 rad (14 deg) about tool x, beyond the cup's 12 deg seal angle
START_ANGLE_ERROR = {"yellow_angle_error": (0.25, 0.0, 0.0)}


def _mrp(rot: R) -> np.ndarray:
    """Rotation -> MRP (scipy picks the short rotation, |p| <= 1)."""
    return rot.as_mrp()


# ---------------------------------------------------------------------------------------------------------------
# the environment
BACKEND_METHODS = ("nominal_start", "reset", "set_target", "suction", "advance", "state", "frames", "info", "close")


class BoxPickEnv(gym.Env):
    """Last-inch vacuum box picking (paper Sec. IV-B). See the module docstring and README for the layout."""
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": HZ}

    def __init__(self, backend="pybullet", obs=("state", "voxel"), boxes="seen", render_mode=None, seed=None,
                 rot_limit=None, start_xy_error=None, start_rot_error=None, camera_noise=1.0, **kw):
        super().__init__()
        obs = (obs,) if isinstance(obs, str) else tuple(obs)
        bad = [k for k in obs if k not in OBS_KEYS]
        if bad or not obs:
            raise ValueError(f"BoxPickEnv: unknown observation key(s) {bad}; choose from {OBS_KEYS}")
        if render_mode not in (None, "human", "rgb_array"):
            raise ValueError(f"BoxPickEnv: render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}")
        self.obs_keys = obs
        self.render_mode = render_mode
        self.set_name = boxes if isinstance(boxes, str) and boxes in BOX_SETS else "custom"
        mode = "unseen" if self.set_name == "unseen" else "seen"
        self.rot_limit = np.asarray(rot_limit if rot_limit is not None else ROT_LIMIT[mode], float)
        self.start_xy_error = START_XY_ERROR[mode] if start_xy_error is None else float(start_xy_error)
        self.start_rot_error = START_ROT_ERROR[mode] if start_rot_error is None else float(start_rot_error)
        if backend in ("pybullet", "sim"):
            self.boxes = load_boxes(boxes)
            self.backend = SimBackend(self.boxes, gui=(render_mode == "human"), camera_noise=camera_noise, **kw)
        elif backend == "real":
            try:
                from real_robot import RealBackend
            except ImportError as e:
                raise RuntimeError(f"BoxPickEnv(backend='real'): cannot import real_robot.RealBackend ({e}); "
                                   "install requirements-real.txt on the robot PC") from e
            self.boxes = None
            self.backend = RealBackend(obs=obs, **kw)  # opens only the camera streams these obs need
        elif all(hasattr(backend, m) for m in BACKEND_METHODS):  # any object with the Backend interface
            self.boxes = None
            self.backend = backend
        else:
            raise ValueError(f"BoxPickEnv: backend must be 'pybullet', 'real' or an object with the Backend "
                             f"methods {BACKEND_METHODS}, got {backend!r}")
        self.n_boxes = self.backend.n_boxes
        sp = {}
        if "state" in obs:
            sp["state"] = spaces.Box(-np.inf, np.inf, (27,), np.float32)
        if "rgb" in obs:
            sp["rgb"] = spaces.Box(0, 255, (IMG, IMG, 3), np.uint8)
        if "depth" in obs:
            sp["depth"] = spaces.Box(0, 255, (2, IMG, IMG, 1), np.uint8)
        if "voxel" in obs:
            sp["voxel"] = spaces.Box(0, 1, VOXEL_SHAPE, np.uint8)
        self.observation_space = spaces.Dict(sp)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._episode = 0
        self._seed0 = seed
        self.np_random, _ = gym.utils.seeding.np_random(seed)
        self.start_pos = np.zeros(3)
        self.start_rot = R.identity()
        self.last_action = np.zeros(7, np.float32)
        self.step_count = 0
        self.box_index = 0
        self.terms = {}

    # ---- helpers -----------------------------------------------------------------------------------------------
    def privileged(self) -> dict:
        """Sim-only ground truth for the scripted expert (world frame, z up)."""
        if not isinstance(self.backend, SimBackend):
            raise RuntimeError("privileged() is sim-only")
        d = self.backend.privileged()
        d["start_pos"] = self.start_pos.copy()
        d["start_quat"] = self.start_rot.as_quat()
        return d

    def _state_vec(self, st: RobotState) -> np.ndarray:
        rs = self.start_rot
        v = np.zeros(27, np.float32)
        L = STATE_LAYOUT
        v[L["action"]] = self.last_action
        v[L["gripper"]] = [pressure_register(st.pressure_kpa), grip_status(st.obj_status, st.pressure_kpa)]
        v[L["force"]] = rs.inv().apply(st.force) * STATE_SCALE["force"]
        v[L["pos"]] = rs.inv().apply(np.asarray(st.pos) - self.start_pos) * STATE_SCALE["pos"]
        v[L["mrp"]] = _mrp(rs.inv() * R.from_quat(st.quat)) * STATE_SCALE["mrp"]
        v[L["torque"]] = rs.inv().apply(st.torque) * STATE_SCALE["torque"]
        v[L["lin_vel"]] = rs.inv().apply(st.lin_vel) * STATE_SCALE["lin_vel"]
        v[L["ang_vel"]] = rs.inv().apply(st.ang_vel) * STATE_SCALE["ang_vel"]
        return v

    def _obs(self, st: RobotState) -> dict:
        k = self.obs_keys
        o = {}
        need_rgb, need_depth, need_vox = "rgb" in k, "depth" in k, "voxel" in k
        if need_rgb or need_depth or need_vox:
            fr = self.backend.frames(need_rgb, need_depth, need_vox)
            if need_rgb:
                o["rgb"] = np.ascontiguousarray(fr["rgb"], np.uint8)
            if need_depth:
                o["depth"] = depth_to_uint8(fr["depth_m"])[..., None]
            if need_vox:
                o["voxel"] = voxelize(fr["points"])
        if "state" in k:
            o["state"] = self._state_vec(st)
        return {kk: o[kk] for kk in self.observation_space.spaces}

    def _info(self, st: RobotState, success: bool, force_trunc: bool) -> dict:
        bi = self.backend.info()
        return {"success": bool(success), "grasped": bool(bi["grasped"]), "pressure_kpa": float(st.pressure_kpa),
                "seal": bool(bi["seal"]), "seal_fail": str(bi["seal_fail"]),
                "box": self.backend.box_name(self.box_index),
                "force_truncated": bool(force_trunc), "step": int(self.step_count)}

    # ---- gym API -----------------------------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        rng = self.np_random
        if seed is not None:
            self._episode = 0  # a seeded reset restarts the box cycle, so the same seed gives the same episode
        if "box_index" in options:
            i = int(options["box_index"])
            if not 0 <= i < self.n_boxes:
                raise ValueError(f"reset: box_index {i} out of range 0..{self.n_boxes - 1}")
        else:
            i = self._episode % self.n_boxes
        self._episode += 1
        self.box_index = i
        pos, quat = self.backend.nominal_start(i, rng)
        if "start_offset" in options:
            off = np.asarray(options["start_offset"], float)
            if off.shape != (6,):
                raise ValueError(f"reset: start_offset must be [dx, dy, dz, rx, ry, rz], got {options['start_offset']}")
            dpos, drot = off[:3], R.from_rotvec(off[3:])
        else:
            e = self.start_xy_error
            dpos = np.array([rng.uniform(-e, e), rng.uniform(-e, e), 0.0])
            r = self.start_rot_error
            drot = R.from_mrp(rng.triangular(-r, 0.0, r, size=3)) if r > 0 else R.identity()
            name = self.backend.box_name(i)
            if name in START_ANGLE_ERROR:
                drot = drot * R.from_rotvec(START_ANGLE_ERROR[name])
        rn = R.from_quat(quat)
        pos = np.asarray(pos, float) + rn.apply(dpos)
        quat = (rn * drot).as_quat()
        self.backend.reset(pos, quat)
        st = self.backend.state()
        self.start_pos = np.asarray(st.pos, float).copy()
        self.start_rot = R.from_quat(st.quat)
        self.last_action = np.zeros(7, np.float32)
        self.step_count = 0
        self.terms = {k: 0.0 for k in ("goal", "suction_reward", "action_cost", "action_diff_cost", "step_cost",
                                       "suction_cost", "orientation_cost", "position_cost", "truncation_cost")}
        info = self._info(st, False, False)
        return self._obs(st), info

    def _clip_safety(self, pos, rot: R):
        lo = self.start_pos - np.array([POS_LIMIT_XY, POS_LIMIT_XY, np.inf])
        hi = self.start_pos + np.array([POS_LIMIT_XY, POS_LIMIT_XY, POS_LIMIT_UP])
        pos = np.clip(pos, lo, hi)
        if isinstance(self.backend, SimBackend):
            pos[2] = max(pos[2], 0.005)  # never below the sim floor (on the robot z is the UR base frame:
            #                              RealBackend clips to its own absolute workspace box)
        rel = _mrp(rot * self.start_rot.inv())
        rel = np.clip(rel, -self.rot_limit, self.rot_limit)
        return pos, R.from_mrp(rel) * self.start_rot

    def step(self, action):
        a = np.asarray(action, np.float32)
        if a.size != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"step: action must be 7 finite numbers in [-1, 1], got {np.asarray(action).tolist()}")
        a = np.clip(a.reshape(7), -1.0, 1.0)
        st = self.backend.state()
        rs = self.start_rot
        tpos = np.asarray(st.pos) + rs.apply(a[:3] * ACTION_SCALE_POS)
        trot = R.from_mrp(rs.apply(a[3:6] * ACTION_SCALE_ROT)) * R.from_quat(st.quat)
        tpos, trot = self._clip_safety(tpos, trot)
        self.backend.set_target(tpos, trot.as_quat())
        self.backend.suction(float(a[6]))
        force_trunc = bool(self.backend.advance(CONTROL_HZ // HZ))
        self.step_count += 1
        st = self.backend.state()
        bi = self.backend.info()
        press = pressure_register(st.pressure_kpa)
        status = grip_status(st.obj_status, st.pressure_kpa)
        lift = -(rs.inv().apply(np.asarray(st.pos) - self.start_pos))[2]  # up = -z of the start frame
        success = bool(bi["grasped"]) and 0.1 < press < 1.0 and lift > SUCCESS_LIFT_M
        # reward (voxel-serl §2 "Reward"), with the clipped action
        t = {}
        t["action_cost"] = 0.1 * float(np.sum(a ** 2))
        t["action_diff_cost"] = 0.1 * float(np.sum((a - self.last_action) ** 2))
        qd = float(np.dot(R.from_quat(st.quat).as_quat(), rs.as_quat()))
        t["orientation_cost"] = 25.0 * max(1.0 - qd * qd - 0.005, 0.0)
        dxy = np.abs(np.asarray(st.pos)[:2] - self.start_pos[:2])
        t["position_cost"] = 10.0 * float(np.sum(np.maximum(dxy - 0.05, 0.0)))
        if success:
            t["goal"] = R_GOAL
            t["step_cost"] = t["suction_reward"] = t["suction_cost"] = 0.0
        else:
            t["goal"] = 0.0
            t["step_cost"] = 0.1
            t["suction_reward"] = 0.3 if status > 0.5 else 0.0
            t["suction_cost"] = 3.0 if status < -0.5 else 0.0
        t["truncation_cost"] = TRUNCATION_PENALTY if force_trunc else 0.0
        reward = (t["goal"] + t["suction_reward"] - t["action_cost"] - t["action_diff_cost"] - t["orientation_cost"]
                  - t["position_cost"] - t["step_cost"] - t["suction_cost"] - t["truncation_cost"])
        for k, v in t.items():
            self.terms[k] += v
        self.last_action = a.copy()
        terminated = success or force_trunc
        truncated = (not terminated) and self.step_count >= MAX_STEPS
        obs = self._obs(st)
        info = self._info(st, success, force_trunc)
        if terminated or truncated:
            info["reward_terms"] = dict(self.terms)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode == "rgb_array" and isinstance(self.backend, SimBackend):
            return self.backend.render_third_person()
        return None

    def close(self):
        if getattr(self, "backend", None) is not None:
            self.backend.close()
            self.backend = None


def make_env(backend="pybullet", obs=("state", "voxel"), boxes="seen", seed=None, env_kw="", **kw) -> BoxPickEnv:
    """The scripts' one way to build the env: `env_kw` is --env-kw's JSON text (or a dict) of extra BoxPickEnv /
    backend kwargs; a bad one is one ValueError. Repeated observation keys are dropped (first kept)."""
    extra = parse_env_kw(env_kw) if isinstance(env_kw, str) else dict(env_kw)
    return BoxPickEnv(backend=backend, obs=tuple(dict.fromkeys(obs)), boxes=boxes, seed=seed, **extra, **kw)


gym.register(id="SuctionSERL/BoxPick-v0", entry_point="env:BoxPickEnv", max_episode_steps=MAX_STEPS)
