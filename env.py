"""env.py — BoxPickEnv, the last-inch vacuum box-picking environment (gymnasium, "SuctionSERL/BoxPick-v0").

Owns: the observation and action spaces, the paper's reward (`reward`, its coefficients named below) and success test
(`is_success`), the episode logic (start-pose error, safety box, termination), the choice of backend (sim.SimBackend;
real_robot.RealBackend; or any object with the backend.Backend methods) and `make_env`,
the scripts' one way to build it. What env and backends share (timing/action/observation constants, the 27-D state
layout, box sets, sensor helpers) is backend.py's; the names users know are re-exported here (env.BoxSpec,
env.load_boxes, env.STATE_LAYOUT, ...).

Specification: the paper (Sutter et al., Sec. IV-B, V) and reference/voxel-serl.md §2 (state layout and scaling,
action, safety box, episode, reset, success, reward).

Frames. World/base: z up (sim: world = robot base frame). Tool/TCP frame: origin at the cup lip centre, +z along the
approach axis (down towards the box). Start frame = tool frame at reset. Actions, the state's 3-vectors and the voxel
grid's axes 0/1 are in the start frame; +z = down towards the box.

Deliberate deviations from the reference (each for a reason):
- state force/torque/action are all in the START frame (contract; the reference mixes base/current-tool frames).
- `last_action` is zeroed at reset (the reference only zeroes it on success): rewards of an episode then depend only on
  its seed and actions.
- force truncation ends the episode with terminated=True (and info["force_truncated"]); the 100-step limit gives
  truncated=True.
- success also requires the box to be attached (info["grasped"]); in sim a leaky seal reads weak vacuum (pressure
  register in (0.1, 1)) but holds nothing.
- the position safety box is relative to the start pose (xy +-0.12 m, z from the floor to 0.15 m above the start),
  because sim boxes sit at varying places; orientation limits are the reference's, relative to the start orientation.
"""
from __future__ import annotations

import dataclasses
import inspect

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation as R

import perturb as perturb_mod
from backend import (
    ACTION_DIM,
    ACTION_SCALE_POS,
    ACTION_SCALE_ROT,
    BOX_SETS,
    CONTROL_HZ,
    ENV_KWARGS,
    HZ,
    IMG,
    MAX_STEPS,
    OBS_KEYS,
    STATE_DIM,
    STATE_LAYOUT,
    STATE_SCALE,
    VOXEL_SHAPE,
    Backend,
    BoxSpec,
    RobotState,
    deproject,
    depth_to_uint8,
    grip_status,
    load_boxes,
    parse_env_kw,
    pressure_register,
    voxelize,
)
from real_robot import RealBackend, RealConfig
from sim import SimBackend

__all__ = ["BoxPickEnv", "make_env", "reward", "is_success", "BoxSpec", "BOX_SETS", "load_boxes", "parse_env_kw",
           "STATE_LAYOUT", "RobotState", "Backend", "depth_to_uint8", "deproject", "voxelize", "grip_status",
           "pressure_register", "HZ", "MAX_STEPS", "ACTION_SCALE_POS", "ACTION_SCALE_ROT"]

# reward coefficients (voxel-serl §2 "Reward", UR5CameraEnv.compute_reward; R_GOAL: paper IV-B)
R_GOAL = 100.0                # reward of the step that reaches the goal
SUCTION_REWARD = 0.3          # per step with grip status +1 (object attached), not at the goal
ACTION_COST = 0.1             # x sum(a^2) over all 7 action dims
ACTION_DIFF_COST = 0.1        # x sum((a_t - a_{t-1})^2)
ORIENTATION_COST = 25.0       # x max(1 - <q, q_start>^2 - ORIENTATION_FREE, 0); 1 - <q, q_start>^2 = sin^2(angle / 2)
ORIENTATION_FREE = 0.005      # sin^2(angle / 2) free of cost: about 8.1 deg
POSITION_COST = 10.0          # per m of xy distance from the start beyond POSITION_FREE_M, per axis
POSITION_FREE_M = 0.05        # m of xy distance from the start free of cost, per axis
SUCTION_COST = 3.0            # per step with grip status -1 (sucking, nothing attached), not at the goal
STEP_COST = 0.1               # per step, not at the goal
TRUNCATION_COST = 10.0        # extra cost of a force-truncated step (voxel-serl §2 "Episode")
REWARD_TERMS = ("goal", "suction_reward", "action_cost", "action_diff_cost", "step_cost", "suction_cost",
                "orientation_cost", "position_cost", "truncation_cost")   # info["reward_terms"]: episode sums

# success (voxel-serl §2 "Success", reached_goal_state)
SUCCESS_REGISTER = (0.1, 1.0)  # pressure register strictly between these: vacuum in the cup
SUCCESS_LIFT_M = 0.01          # m, tool this far above the start pose

# episode (voxel-serl §2 "Safety box", "Reset")
ROT_LIMIT = {"seen": (0.05, 0.05, 0.2), "unseen": (0.1, 0.1, 0.3)}  # MRP, ABS_POSE_LIMIT[3:] Final / Eval
POS_LIMIT_XY = 0.12           # m, xy safety box half-width around the start pose (sim choice, see docstring)
POS_LIMIT_UP = 0.15           # m, highest target above the start pose
SIM_FLOOR_Z = 0.005           # m, lowest target in sim (on the robot, RealBackend clips to its own workspace box)
START_XY_ERROR = {"seen": 0.01, "unseen": 0.01}   # m, uniform +- (RANDOM_XY_RANGE, Eval at HEAD)
START_ROT_ERROR = {"seen": 0.04, "unseen": 0.05}  # MRP, triangular(-r, 0, r) per axis, body frame (voxel-serl §2)
# extra start-pose error (rotation vector in the nominal start frame, rad) for the unseen box whose start estimate has
# a large angle error (paper V): 0.25 rad (14 deg) about tool x, beyond the cup's 12 deg seal angle
START_ANGLE_ERROR = {"yellow_angle_error": (0.25, 0.0, 0.0)}
RESET_OPTIONS = ("box_index", "start_offset")   # the keys reset(options=...) takes
MAX_START_OFFSET_M = 1.0      # m, the largest start_offset position component (the UR5e reaches 0.85 m)
MAX_START_TURN_RAD = 2 * np.pi  # rad, the largest start_offset rotation-vector component (a full turn)
SCRIPT_KWARGS = ("backend", "obs", "boxes", "seed")  # make_env's own: the scripts' flags set them, --env-kw cannot
BACKEND_METHODS = ("nominal_start", "reset", "set_target", "suction", "advance", "state", "frames", "info", "close")


def reward(action, last_action, pos, rot: R, start_pos, start_rot: R, status: float, success: bool,
           force_truncated: bool) -> tuple[float, dict]:
    """The paper's per-step reward (voxel-serl §2 "Reward"). action / last_action: this step's clipped action and the
    previous one (7,); pos (3,) / rot: the tool pose after the step, start_pos / start_rot: at reset (base frame);
    status: the grip status (+1 attached, -1 sucking on nothing, 0 off). Returns (reward, {term: value}) with every
    cost positive: reward = goal + suction_reward - the costs (at the goal: no step and no suction terms)."""
    t = {}
    t["action_cost"] = ACTION_COST * float(np.sum(action ** 2))
    t["action_diff_cost"] = ACTION_DIFF_COST * float(np.sum((action - last_action) ** 2))
    qd = float(np.dot(rot.as_quat(), start_rot.as_quat()))
    t["orientation_cost"] = ORIENTATION_COST * max(1.0 - qd * qd - ORIENTATION_FREE, 0.0)
    dxy = np.abs(np.asarray(pos)[:2] - start_pos[:2])
    t["position_cost"] = POSITION_COST * float(np.sum(np.maximum(dxy - POSITION_FREE_M, 0.0)))
    if success:
        t["goal"] = R_GOAL
        t["step_cost"] = t["suction_reward"] = t["suction_cost"] = 0.0
    else:
        t["goal"] = 0.0
        t["step_cost"] = STEP_COST
        t["suction_reward"] = SUCTION_REWARD if status > 0.5 else 0.0
        t["suction_cost"] = SUCTION_COST if status < -0.5 else 0.0
    t["truncation_cost"] = TRUNCATION_COST if force_truncated else 0.0
    total = (t["goal"] + t["suction_reward"] - t["action_cost"] - t["action_diff_cost"] - t["orientation_cost"]
             - t["position_cost"] - t["step_cost"] - t["suction_cost"] - t["truncation_cost"])
    return total, t


def is_success(grasped: bool, register: float, lift_m: float) -> bool:
    """reached_goal_state (voxel-serl §2): vacuum in the cup (the pressure register within SUCCESS_REGISTER) and the
    tool lifted more than SUCCESS_LIFT_M above its start; here also the box attached (see the docstring)."""
    return bool(grasped) and SUCCESS_REGISTER[0] < register < SUCCESS_REGISTER[1] and lift_m > SUCCESS_LIFT_M


def _mrp(rot: R) -> np.ndarray:
    """Rotation -> MRP (scipy picks the short rotation, |p| <= 1)."""
    return rot.as_mrp()


class BoxPickEnv(gym.Env):
    """Last-inch vacuum box picking (paper Sec. IV-B).
    obs: any of OBS_KEYS: "state" (27-D float32, backend.STATE_LAYOUT), "rgb" (camera 1, 128x128x3 uint8), "depth"
    (both cameras, 2x128x128x1 uint8), "voxel" (50x50x40 uint8 0/1). Action: 7 numbers in [-1, 1]: a start-frame
    step [dx, dy, dz] x 2 cm, an MRP turn x 0.025, suction (> 0.5 grip, < -0.5 release). Reward: `reward`. An episode
    ends at success or force truncation (terminated) or after MAX_STEPS steps (truncated).
    backend: "pybullet" (boxes: a set name, a BoxSpec list or a JSON path), "real" or a Backend object; rot_limit,
    start_xy_error and start_rot_error replace the box set's safety-box and start-error values; camera_noise and **kw
    go to the backend. perturb: a perturb.py spec (`"ft_bias=3,gains=0.5"`, a named one such as `"default"`, a dict;
    None / "" = none), drawn per episode from a generator re-seeded by reset(seed=...): the sensor part applied here
    where the observation is built (F/T, pressure, stale camera frames), the rest by the backend's set_perturbation
    (sim only); ft_tare_samples: how many F/T readings at rest the modelled zero averages (perturb.SensorModel; 1,
    the default, is the first reading alone). Rewards, success and info stay the truth."""
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": HZ}

    def __init__(self, backend="pybullet", obs=("state", "voxel"), boxes="seen", render_mode=None, seed=None,
                 rot_limit=None, start_xy_error=None, start_rot_error=None, camera_noise=1.0, perturb=None,
                 ft_tare_samples=1, **kw):
        super().__init__()
        self.perturb = perturb_mod.parse(perturb)   # one ValueError naming a bad name / value, before anything opens
        self.ft_tare_samples = perturb_mod.check_tare_samples(ft_tare_samples)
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
        if rot_limit is not None:   # one number: the same limit about each axis
            rot_limit = _finite("rot_limit", rot_limit if np.ndim(rot_limit) else [rot_limit] * 3, 3)
        self.rot_limit = np.asarray(rot_limit if rot_limit is not None else ROT_LIMIT[mode], float)
        self.start_xy_error = START_XY_ERROR[mode] if start_xy_error is None else _finite("start_xy_error",
                                                                                          start_xy_error)
        self.start_rot_error = START_ROT_ERROR[mode] if start_rot_error is None else _finite("start_rot_error",
                                                                                             start_rot_error)
        self.boxes, self.backend = self._make_backend(backend, obs, boxes, render_mode, camera_noise, kw)
        backend_part = [k for k in self.perturb if perturb_mod.PERTURBATIONS[k][0] != "sensor" and k != "stale"]
        if backend_part and not hasattr(self.backend, "set_perturbation"):
            self.backend.close()
            raise ValueError(f"BoxPickEnv: perturbation {backend_part[0]!r} needs a backend with set_perturbation "
                             f"(the sim); this one has only the sensor perturbations")
        self.n_boxes = self.backend.n_boxes
        sp = {}
        if "state" in obs:
            sp["state"] = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        if "rgb" in obs:
            sp["rgb"] = spaces.Box(0, 255, (IMG, IMG, 3), np.uint8)
        if "depth" in obs:
            sp["depth"] = spaces.Box(0, 255, (2, IMG, IMG, 1), np.uint8)
        if "voxel" in obs:
            sp["voxel"] = spaces.Box(0, 1, VOXEL_SHAPE, np.uint8)
        self.observation_space = spaces.Dict(sp)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._episode = 0
        self.np_random, _ = gym.utils.seeding.np_random(seed)
        self._perturb_rng = np.random.default_rng([np.random.SeedSequence(seed).entropy, perturb_mod.SEED_TAG])
        self.draw, self._sensors, self._prev_cam = None, None, None
        self.start_pos = np.zeros(3)
        self.start_rot = R.identity()
        self.last_action = np.zeros(ACTION_DIM, np.float32)
        self.step_count = 0
        self.box_index = 0
        self.terms = {}

    @staticmethod
    def _make_backend(backend, obs, boxes, render_mode, camera_noise, kw):
        """(box specs or None, the backend): "pybullet" / "sim", "real", or an object with the Backend methods."""
        if backend in ("pybullet", "sim"):
            specs = load_boxes(boxes)
            return specs, SimBackend(specs, gui=(render_mode == "human"), camera_noise=camera_noise, **kw)
        if backend == "real":
            return None, RealBackend(obs=obs, **kw)  # opens only the camera streams these obs need; the hardware
            #                                            libraries are imported there, only when a device is opened
        if all(hasattr(backend, m) for m in BACKEND_METHODS):
            return None, backend
        raise ValueError(f"BoxPickEnv: backend must be 'pybullet', 'real' or an object with the Backend "
                         f"methods {BACKEND_METHODS}, got {backend!r}")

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
        """The 27-D state (voxel-serl §2 "Flattened 27-D state"): 3-vectors in the start frame, scaled."""
        rs = self.start_rot
        v = np.zeros(STATE_DIM, np.float32)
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

    def _read(self, st: RobotState) -> RobotState:
        """The state as the sensors read it this step (perturb.SensorModel: F/T bias, drift and noise less the zero at
        the episode start, then the lag; pressure offset, noise); the state itself when no sensor perturbation is on."""
        if self._sensors is None:
            return st
        force, torque = self._sensors.ft(st.force, st.torque, st.quat)
        return dataclasses.replace(st, force=force, torque=torque, pressure_kpa=self._sensors.pressure(st.pressure_kpa))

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
            if self.draw is not None and self.draw.stale:   # the camera frames one control step old
                cam = {kk: o[kk] for kk in ("rgb", "depth", "voxel") if kk in o}
                o.update(self._prev_cam or cam)
                self._prev_cam = cam
        if "state" in k:
            o["state"] = self._state_vec(self._read(st))
        return {kk: o[kk] for kk in self.observation_space.spaces}

    def _info(self, st: RobotState, success: bool, force_trunc: bool) -> dict:
        bi = self.backend.info()
        return {"success": bool(success), "grasped": bool(bi["grasped"]), "pressure_kpa": float(st.pressure_kpa),
                "seal": bool(bi["seal"]), "seal_fail": str(bi["seal_fail"]),
                "box": self.backend.box_name(self.box_index),
                "force_truncated": bool(force_trunc), "step": int(self.step_count)}

    def _start_error(self, i: int, options: dict):
        """The start pose's offset from box i's nominal start (position (3,), rotation), in the nominal start frame:
        options["start_offset"] [dx, dy, dz, rx, ry, rz] if given, else drawn (voxel-serl §2 "Reset")."""
        if "start_offset" in options:
            off = options["start_offset"]   # checked by _reset_options
            return off[:3], R.from_rotvec(off[3:])
        rng = self.np_random
        own = self.boxes[i].start_error if self.boxes is not None else None
        if own is not None:   # the box's own start error (hard tier): uniform +-xy, +-deg about each axis
            e, deg = own
            dpos = np.array([rng.uniform(-e, e), rng.uniform(-e, e), 0.0])
            drot = R.from_rotvec(np.radians(rng.uniform(-deg, deg, 3)))
            return dpos, drot
        e = self.start_xy_error
        dpos = np.array([rng.uniform(-e, e), rng.uniform(-e, e), 0.0])
        r = self.start_rot_error
        drot = R.from_mrp(rng.triangular(-r, 0.0, r, size=3)) if r > 0 else R.identity()
        name = self.backend.box_name(i)
        if name in START_ANGLE_ERROR:
            drot = drot * R.from_rotvec(START_ANGLE_ERROR[name])
        return dpos, drot

    def _clipped_action(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, np.float32)
        except (TypeError, ValueError):   # None, strings, ragged lists
            a = None
        if a is None or a.size != ACTION_DIM or not np.all(np.isfinite(a)):
            raise ValueError(f"step: action must be 7 finite numbers in [-1, 1], got {action!r}")
        return np.clip(a.reshape(ACTION_DIM), -1.0, 1.0)

    def _target(self, a: np.ndarray, st: RobotState):
        """The pose action `a` asks for: a start-frame step from the measured pose (voxel-serl §2 "Action space":
        position + a[:3] x 2 cm, orientation turned by the MRP a[3:6] x 0.025), clipped to the safety box."""
        rs = self.start_rot
        pos = np.asarray(st.pos) + rs.apply(a[:3] * ACTION_SCALE_POS)
        rot = R.from_mrp(rs.apply(a[3:6] * ACTION_SCALE_ROT)) * R.from_quat(st.quat)
        lo = self.start_pos - np.array([POS_LIMIT_XY, POS_LIMIT_XY, np.inf])
        hi = self.start_pos + np.array([POS_LIMIT_XY, POS_LIMIT_XY, POS_LIMIT_UP])
        pos = np.clip(pos, lo, hi)
        if isinstance(self.backend, SimBackend):
            pos[2] = max(pos[2], SIM_FLOOR_Z)
        rel = np.clip(_mrp(rot * self.start_rot.inv()), -self.rot_limit, self.rot_limit)
        return pos, R.from_mrp(rel) * self.start_rot

    def _lift(self, st: RobotState) -> float:
        """How far (m) the tool is above its start pose (up = -z of the start frame)."""
        return -(self.start_rot.inv().apply(np.asarray(st.pos) - self.start_pos))[2]

    # ---- gym API -----------------------------------------------------------------------------------------------
    def _check_open(self, what: str):
        if getattr(self, "backend", None) is None:
            raise RuntimeError(f"BoxPickEnv.{what}: the env is closed (close() was called); make a new one")

    def _reset_options(self, options) -> dict:
        """reset's options, checked before anything moves (a NaN offset would hang pybullet's IK): "box_index" an
        integer in range, "start_offset" 6 finite numbers [dx, dy, dz] m (|d| <= MAX_START_OFFSET_M) and
        [rx, ry, rz] rad (|r| <= MAX_START_TURN_RAD), no other key. Returns them with the offset as a float array."""
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"reset: options must be a dict with keys {RESET_OPTIONS}, got {options!r}")
        unknown = [k for k in options if k not in RESET_OPTIONS]
        if unknown:
            raise ValueError(f"reset: unknown option {unknown[0]!r} (options: {', '.join(RESET_OPTIONS)})")
        out = dict(options)
        if "box_index" in options:
            i = options["box_index"]
            if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
                raise ValueError(f"reset: box_index must be an integer, got {i!r}")
            if not 0 <= i < self.n_boxes:
                raise ValueError(f"reset: box_index {i} out of range 0..{self.n_boxes - 1}")
            out["box_index"] = int(i)
        if "start_offset" in options:
            off = np.asarray(_finite("start_offset", options["start_offset"], 6, "[dx, dy, dz, rx, ry, rz]",
                                     lo=None, where="reset"), float)
            if np.max(np.abs(off[:3])) > MAX_START_OFFSET_M or np.max(np.abs(off[3:])) > MAX_START_TURN_RAD:
                raise ValueError(f"reset: start_offset must have |dx|, |dy|, |dz| <= {MAX_START_OFFSET_M} m and "
                                 f"|rx|, |ry|, |rz| <= {MAX_START_TURN_RAD:.2f} rad, got {off.tolist()}")
            out["start_offset"] = off
        return out

    def reset(self, *, seed=None, options=None):
        self._check_open("reset")
        options = self._reset_options(options)
        super().reset(seed=seed)
        if seed is not None:
            self._episode = 0  # a seeded reset restarts the box cycle, so the same seed gives the same episode
            self._perturb_rng = np.random.default_rng([seed, perturb_mod.SEED_TAG])
        self._draw_perturbation()
        i = options["box_index"] if "box_index" in options else self._episode % self.n_boxes
        self._episode += 1
        self.box_index = i
        pos, quat = self.backend.nominal_start(i, self.np_random)
        dpos, drot = self._start_error(i, options)
        rn = R.from_quat(quat)
        self.backend.reset(np.asarray(pos, float) + rn.apply(dpos), (rn * drot).as_quat())
        st = self.backend.state()
        self.start_pos = np.asarray(st.pos, float).copy()
        self.start_rot = R.from_quat(st.quat)
        self.last_action = np.zeros(ACTION_DIM, np.float32)
        self.step_count = 0
        self.terms = {k: 0.0 for k in REWARD_TERMS}
        return self._obs(st), self._info(st, False, False)

    def _draw_perturbation(self):
        """This episode's perturbation (perturb.draw): the backend's part handed over before the scene is set."""
        if not self.perturb:
            return
        self.draw = perturb_mod.draw(self.perturb, self._perturb_rng)
        sensor = any(perturb_mod.PERTURBATIONS[k][0] == "sensor" for k in self.perturb)
        self._sensors = perturb_mod.SensorModel(self.draw, self._perturb_rng, 1.0 / HZ, self.ft_tare_samples) \
            if sensor else None
        self._prev_cam = None
        if hasattr(self.backend, "set_perturbation"):
            self.backend.set_perturbation(**self.draw.dynamics())

    def step(self, action):
        self._check_open("step")
        a = self._clipped_action(action)
        pos, rot = self._target(a, self.backend.state())
        self.backend.set_target(pos, rot.as_quat())
        self.backend.suction(float(a[6]))
        force_truncated = bool(self.backend.advance(CONTROL_HZ // HZ))
        self.step_count += 1
        st = self.backend.state()
        success = is_success(self.backend.info()["grasped"], pressure_register(st.pressure_kpa), self._lift(st))
        r, terms = reward(a, self.last_action, st.pos, R.from_quat(st.quat), self.start_pos, self.start_rot,
                          grip_status(st.obj_status, st.pressure_kpa), success, force_truncated)
        for k, v in terms.items():
            self.terms[k] += v
        self.last_action = a.copy()
        terminated = success or force_truncated
        truncated = (not terminated) and self.step_count >= MAX_STEPS
        obs, info = self._obs(st), self._info(st, success, force_truncated)
        if terminated or truncated:
            info["reward_terms"] = dict(self.terms)
        return obs, float(r), bool(terminated), bool(truncated), info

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
    check_env_kw(extra, backend, set(kw))
    return BoxPickEnv(backend=backend, obs=tuple(dict.fromkeys(obs)), boxes=boxes, seed=seed, **extra, **kw)


def env_kw_keys(backend="pybullet") -> tuple:
    """The keys --env-kw may hold for `backend`: BoxPickEnv's own (backend.ENV_KWARGS, less what the scripts' own
    flags set: backend, obs, boxes, seed) and the backend's constructor keywords less those the env passes itself
    (the sim: SimBackend's; the robot: RealBackend's and the RealConfig fields)."""
    own = [k for k in ENV_KWARGS if k not in SCRIPT_KWARGS]
    cls, passed = (SimBackend, ("boxes", "gui")) if backend in ("pybullet", "sim") else (RealBackend, ("obs",))
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    own += [n for n, p in inspect.signature(cls.__init__).parameters.items()
            if n != "self" and p.kind in kinds and n not in passed]
    if cls is RealBackend:
        own += [f.name for f in dataclasses.fields(RealConfig)]
    return tuple(dict.fromkeys(own))


def check_env_kw(extra: dict, backend="pybullet", taken=()) -> None:
    """One ValueError for an --env-kw key the env cannot take (listing the valid ones), or one that a script flag
    already sets (`taken`: make_env's own keywords and the caller's)."""
    for k in extra:
        if k in SCRIPT_KWARGS or k in taken:
            raise ValueError(f"--env-kw: {k!r} is set by the script's own flag, not by --env-kw")
    if backend in ("pybullet", "sim"):
        valid = [k for k in env_kw_keys(backend) if k not in taken]
        unknown = [k for k in extra if k not in valid]
        if unknown:
            raise ValueError(f"--env-kw: unknown key {unknown[0]!r} for backend {backend!r} "
                             f"(valid: {', '.join(valid)})")


def _finite(name: str, v, n: int | None = None, what: str = "", lo: float | None = 0.0, where: str = "BoxPickEnv"):
    """v as a float (n None) or a tuple of n floats, each finite (and >= lo), else one ValueError naming `name`."""
    vals = [v] if n is None else v
    try:
        ok = not isinstance(vals, (str, bytes, dict)) and (n is None or len(vals) == n)
        vals = [float(x) for x in vals] if ok and not any(isinstance(x, (bool, str, bytes)) for x in vals) else None
    except (TypeError, ValueError):
        vals = None
    if vals is None or not all(np.isfinite(vals)) or (lo is not None and min(vals) < lo):
        need = (f"{n} " if n is not None else "a ") + ("finite numbers" if n is not None else "finite number")
        need += f" >= {lo:g}" if lo is not None else ""
        raise ValueError(f"{where}: {name} must be {what + ': ' if what else ''}{need}, got {v!r}")
    return vals[0] if n is None else tuple(vals)


gym.register(id="SuctionSERL/BoxPick-v0", entry_point="env:BoxPickEnv", max_episode_steps=MAX_STEPS)
