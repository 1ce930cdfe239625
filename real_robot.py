"""real_robot.py — the real backend: UR5e via ur_rtde, Robotiq EPick (URCap socket or Modbus RTU), two RealSense D405s.

Owns: `RealBackend` (the env.py Backend contract on hardware), `RealConfig` (per-box reset poses, safety box, force-mode
settings; JSON-loadable), the EPick driver `Gripper` with its two transports, the D405 capture/processing/fusion
(`RealSenseCameras`), the ICP extrinsic calibration (`calibrate`), and a small hardware CLI (`check`, `calibrate`,
`dry-run`). It does not own the control law (controller.py) nor observation building (env.py: depth_to_uint8, voxelize).
Hardware libraries (ur_rtde, pyrealsense2, open3d, pyserial) are imported lazily, only on this path; install them with
`pip install -r requirements-real.txt`.

Constructor (env.py does `RealBackend(**kw)` with the kwargs given to `BoxPickEnv(backend="real", **kw)`):

    RealBackend(robot_ip="192.168.1.10",            # UR controller (RTDE 30004, script 30003; URCap gripper 63352)
                camera_serials=("2186...", "2186..."),  # D405 serials, camera 1 first (rgb); () = no cameras
                gripper="urcap",                    # "urcap" (robot_ip:63352) | "modbus" (RS-485) | "none"
                gripper_port=None,                  # urcap: port or "host:port"; modbus: "/dev/ttyUSB0" or "tcp:HOST:PORT"
                calibration=None,                   # fusion extrinsics file written by `calibrate` (.npy or .json)
                config=None,                        # RealConfig, path to its JSON or a dict (reset poses, limits)
                dry_run=False,                      # connect + read + print wrenches; never moves the arm or the gripper
                obs=None,                           # env obs keys: cameras opened only for rgb/depth/voxel;
                                                    #   None: serials checked now, streams opened at first frames()
                controller_config=None,             # controller.ControllerConfig (defaults = the robot's values)
                **fields)                           # any other RealConfig field (reset_poses=[...], pos_low=...):
                                                    #   a flat --env-kw JSON works as is (README real section)

Explicit arguments override the config's fields. Tests inject fakes with the keyword-only `rtde_factory(kind, ip)`,
`realsense` (a pyrealsense2-like module) and `gripper_driver`. Construction without hardware fails within seconds
(a TCP probe of at most `connect_timeout_s` = 2 s per address, before ur_rtde is handed the address) with one
`HardwareUnavailable` error naming the address, serial or port it could not reach; a missing library raises ImportError
naming its pip package.

Safety (all on): targets clipped to the workspace box and the orientation limits (voxel-serl.md §2), non-finite
targets refused and non-finite wrenches never sent, force truncation (controller.py), forceMode failure or RTDE drop
-> truncate + reconnect, the reset's lift by speedJ from the UR5e kinematics near the elbow singularity, and a clean
stop (forceModeStop, speedStop, suction released, threads joined) on any exception, on Ctrl-C and at exit.
"""
from __future__ import annotations

import argparse
import atexit
import dataclasses
import json
import os
import queue
import signal
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation as R

from controller import ControllerConfig, ImpedanceController, RobotState, SuctionLogic

RTDE_PORT = 30004            # UR RTDE interface (ur_rtde receive + control)
SCRIPT_PORT = 30003          # UR real-time/script interface, used by RTDEControlInterface to upload its script
URCAP_PORT = 63352           # Robotiq URCap gripper socket (voxel-serl.md §4)
TASK_FRAME = [0.0] * 6       # forceMode task frame = robot base (voxel-serl.md §4)
SELECTION = [1] * 6          # all axes compliant (voxel-serl.md §4)
FORCE_MODE_TYPE = 2          # forceMode type 2: force frame not transformed (voxel-serl.md §4)
ATMOSPHERE_KPA = 100.0       # EPick pressure bytes are absolute kPa, 100 = atmosphere (sim.md §6)
RGB_CROP = (124, 604)        # columns of the 640x480 image kept -> 480x480 (voxel-serl.md §5)
REFERENCE_SERIALS = ("218622277164", "218622279756")  # the paper's two wrist D405s (voxel-serl.md §5)


class HardwareUnavailable(ConnectionError):
    """A device (robot, gripper, camera) could not be reached; the message names it."""


# ---------------------------------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class RealConfig:
    """Everything the real setup needs; defaults are the reference's `UR5CameraConfigFinal` values where it has them."""
    robot_ip: str = ""
    camera_serials: tuple = REFERENCE_SERIALS
    gripper: str = "urcap"                     # "urcap" | "modbus" | "none"
    gripper_port: str = ""                     # see the module docstring; "" = 63352 on robot_ip / "/dev/ttyUSB0"
    calibration: str = ""                      # fusion extrinsics file; "" = nominal geometry below
    # per-box reset poses (one entry per box, cycled by the env): TCP pose [x, y, z, rx, ry, rz] (m, UR rotation
    # vector, base frame) and optionally a joint configuration (rad) for moveJ; without it the move is a moveL.
    box_names: list = field(default_factory=list)
    reset_poses: list = field(default_factory=list)
    reset_q: list = field(default_factory=list)
    # safety box (voxel-serl.md §2): absolute base-frame position, orientation as MRP of R_target * R_reset^-1
    pos_low: tuple = (-0.7, -0.85, -0.006)     # m, Final == Eval
    pos_high: tuple = (0.6, 0.1, 0.25)         # m
    rot_limit_mrp: tuple = (0.05, 0.05, 0.2)   # Final (~0.2 rad tilt, 0.8 rad yaw); Eval: (0.1, 0.1, 0.3)
    # force mode (voxel-serl.md §4)
    forcemode_limits: tuple = (0.5, 0.5, 0.1, 1.0, 1.0, 1.0)  # m/s, rad/s of compliant axes; paper time 1a244c8
    forcemode_damping: float = 0.02            # Final ("faster but more vulnerable to crash"); others 0.0
    hz: float = 100.0                          # control rate
    force_lp_alpha: float = 0.1                # F_lp = 0.1 new + 0.9 old at 100 Hz (voxel-serl.md §3)
    # reset motion (voxel-serl.md §2 "Reset")
    safe_z: float = 0.1                        # m, move up (speedL / speedJ) until TCP z >= this
    up_speed: float = 0.25                     # m/s speedL z (also the speedJ lift's TCP speed before the cap)
    up_acc: float = 0.8                        # m/s^2
    # near the elbow singularity (Q[2] < SPEEDJ_BELOW_Q2) the lift is a speedJ from the kinematics (ur5e_lift_qd)
    up_max_joint_speed: float = 1.0            # rad/s, cap on every joint (vector scaled); the reference's speedJ
                                               #   used 1 rad/s joints, UR5e limit pi rad/s (sim.md §3)
    up_joint_acc: float = 0.8                  # rad/s^2, speedJ acceleration (reference: speedJ(..., acceleration=0.8))
    movej_speed: float = 1.0                   # rad/s
    movej_acc: float = 0.8                     # rad/s^2
    movel_speed: float = 0.1                   # m/s (task-space variant; our conservative choice)
    movel_acc: float = 0.5                     # m/s^2
    settle_vel: float = 0.01                   # |v| below this (m/s) ends the impedance move to the start pose
    settle_timeout_s: float = 5.0
    motion_timeout_s: float = 10.0
    # connections
    connect_timeout_s: float = 2.0             # TCP probe timeout per address
    reconnect_attempts: int = 3
    # gripper (sim.md §6, voxel-serl.md §4)
    grip_max_kpa_abs: int = 50                 # vacuum request, absolute kPa (URCap "POS 50")
    grip_min_kpa_abs: int = 90                 # min vacuum (advanced mode only), absolute kPa (= -10 kPa)
    grip_timeout_s: float = 2.0                # EPick grip timeout byte, 0.1 s units
    gripper_timeout_s: float = 1.0             # one request/answer round trip
    modbus_baudrate: int = 115200
    modbus_device_id: int = 9
    # cameras (voxel-serl.md §5, sim.md §4a)
    width: int = 640
    height: int = 480
    fps: int = 15
    decimation: int = 2
    depth_min_m: float = 0.0
    depth_max_m: float = 0.25
    temporal: tuple = (0.53, 24.0, 2)          # alpha, delta, persistence
    camera_timeout_s: float = 5.0
    fusion_angle_deg: float = 31.0             # paper time; HEAD 30.5
    fusion_x_distance: float = 0.205           # m; HEAD 0.185
    fusion_y_distance: float = 0.0             # m; HEAD -0.01
    # fused camera frame -> TOOL frame (cup lip, +z approach): the cup lip's z in the fused frame. 0.085 m matches the
    # sim mount (env.FUSED_Z_IN_TOOL = -0.085), so env.voxelize's tool-frame box is the reference's fused-frame box
    # z 0.075..0.155 m; measure it on your mount (the voxel box must start just past the lip).
    cup_lip_z_in_fused_m: float = 0.085

    @classmethod
    def from_json(cls, path: str) -> "RealConfig":
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: real-robot config file not found")
        try:
            data = json.load(open(path))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object of RealConfig fields")
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data: dict, where: str = "RealConfig", base: "RealConfig | None" = None) -> "RealConfig":
        """RealConfig fields from a dict (JSON values: lists become tuples where the field is a tuple) on top of
        `base` (default: the defaults); unknown keys and invalid values -> one ValueError naming `where`."""
        names = {f.name for f in dataclasses.fields(cls)}
        for k in data:
            if k not in names:
                raise ValueError(f"{where}: unknown key {k!r} (RealConfig fields: {', '.join(sorted(names))})")
        values = {k: (tuple(v) if isinstance(getattr(cls, k, None), tuple) and isinstance(v, list) else v)
                  for k, v in data.items()}
        cfg = dataclasses.replace(base or cls(), **values)
        cfg.validate(where)
        return cfg

    def to_json(self, path: str) -> None:
        _atomic_write_text(path, json.dumps(dataclasses.asdict(self), indent=2))

    def validate(self, where: str = "RealConfig") -> None:
        for name, poses, n in (("reset_poses", self.reset_poses, 6), ("reset_q", self.reset_q, 6)):
            for i, p in enumerate(poses):
                if len(p) != n or not np.all(np.isfinite(p)):
                    raise ValueError(f"{where}: {name}[{i}] must be {n} finite numbers, got {p!r}")
        if self.reset_q and len(self.reset_q) != len(self.reset_poses):
            raise ValueError(f"{where}: reset_q has {len(self.reset_q)} entries but reset_poses has {len(self.reset_poses)}")
        if self.box_names and len(self.box_names) != len(self.reset_poses):
            raise ValueError(f"{where}: box_names has {len(self.box_names)} entries but reset_poses has {len(self.reset_poses)}")
        low, high = np.asarray(self.pos_low, float), np.asarray(self.pos_high, float)
        if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
            raise ValueError(f"{where}: pos_low {self.pos_low} must be below pos_high {self.pos_high} (3 values each)")
        for i, p in enumerate(self.reset_poses):
            if np.any(np.asarray(p[:3]) < low) or np.any(np.asarray(p[:3]) > high):
                raise ValueError(f"{where}: reset_poses[{i}] position {p[:3]} is outside the safety box {low}..{high}")
        if self.gripper not in ("urcap", "modbus", "none"):
            raise ValueError(f"{where}: gripper must be 'urcap', 'modbus' or 'none', got {self.gripper!r}")
        if isinstance(self.camera_serials, str) or not all(isinstance(c, (str, int)) for c in self.camera_serials):
            raise ValueError(f"{where}: camera_serials must be a list of serial strings (camera 1 first), "
                             f"got {self.camera_serials!r}")
        if len(self.forcemode_limits) != 6 or min(self.forcemode_limits) <= 0:
            raise ValueError(f"{where}: forcemode_limits must be 6 positive speeds, got {self.forcemode_limits}")


def make_config(config: "RealConfig | str | dict | None" = None, **fields) -> RealConfig:
    """The backend's configuration: `config` (a RealConfig, a JSON file path, a dict of fields or None = defaults)
    with `fields` (RealConfig field names, e.g. the flat `--env-kw` JSON) on top. Bad keys/values -> one ValueError."""
    if isinstance(config, str):
        base = RealConfig.from_json(config)
    elif isinstance(config, dict):
        base = RealConfig.from_dict(config, "config")
    elif config is None or isinstance(config, RealConfig):
        base = config or RealConfig()
    else:
        raise ValueError(f"config must be a RealConfig, a JSON path or a dict of RealConfig fields, got {config!r}")
    names = {f.name for f in dataclasses.fields(RealConfig)}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise ValueError(f"real backend: unknown keyword(s) {unknown}; give RealBackend's own (config, dry_run, obs, "
                         f"controller_config) or RealConfig fields ({', '.join(sorted(names))})")
    return RealConfig.from_dict(fields, "real backend kwargs", base=base)


def _atomic_write_text(path: str, text: str) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------------------------
# Poses and the safety box
# ---------------------------------------------------------------------------------------------------------------------
def ur_pose_to_pos_quat(pose: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """UR TCP pose [x, y, z, rx, ry, rz] (rotation vector) -> (pos (3,), quat (4,) xyzw)."""
    pose = np.asarray(pose, dtype=float)
    return pose[:3].copy(), R.from_rotvec(pose[3:6]).as_quat()


def pos_quat_to_ur_pose(pos, quat) -> list[float]:
    return [*map(float, pos), *map(float, R.from_quat(quat).as_rotvec())]


def clip_to_safety_box(pos, quat, reset_quat, cfg: RealConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clip a target into the workspace box (absolute base frame) and the orientation limits relative to the reset
    orientation: mrp(R_target * R_reset^-1) clipped per axis (voxel-serl.md §2 `clip_safety_box`)."""
    pos = np.clip(np.asarray(pos, float), cfg.pos_low, cfg.pos_high)
    r_reset = R.from_quat(reset_quat)
    mrp = (R.from_quat(quat) * r_reset.inv()).as_mrp()
    lim = np.asarray(cfg.rot_limit_mrp, float)
    quat = (R.from_mrp(np.clip(mrp, -lim, lim)) * r_reset).as_quat()
    return pos, quat


def grip_status(obj: int, pressure_kpa: float) -> float:
    """The reference's 2nd gripper entry: OBJ 0 -> -1, 1/2 -> +1, 3 -> 0; +1 whenever pressure > 0 (voxel-serl.md §2).
    Same as env.grip_status (not imported: env imports this module)."""
    absolute = ATMOSPHERE_KPA + pressure_kpa
    pressure = absolute / 98.0 if absolute < 99 else 0.0
    status = (-1.0, 1.0, 1.0, 0.0)[int(obj) & 3]
    return 1.0 if pressure > 0 else status


# ---------------------------------------------------------------------------------------------------------------------
# UR5e kinematics: the reset's lift near the elbow singularity (speedJ instead of speedL, voxel-serl.md §2 "Reset")
# ---------------------------------------------------------------------------------------------------------------------
# UR's official UR5e DH table (standard DH, theta_i = q_i, no offsets): UR's article "DH parameters for calculations
# of kinematics and dynamics" via Universal_Robots_ROS2_Description ur5e/default_kinematics.yaml (reference/sim.md §3;
# ur5e.urdf uses the same). Frame 0 is the controller's base frame, the one getActualTCPPose reports in.
UR5E_DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)             # m
UR5E_DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)                  # m
UR5E_DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)  # rad
SPEEDJ_BELOW_Q2 = 0.5   # rad: lift with speedJ when Q[2] (the elbow; the reference's comment calls it the shoulder)
                        #   is below this, i.e. the arm is near stretched (voxel-serl.md §2 "Reset")
LIFT_DLS_DAMPING = 0.02  # m (lambda of the damped least squares below; our choice). Far from singularities the
                        #   UR5e Jacobian's singular values are ~0.2-1.9, so the lift is the exact inverse within
                        #   ~1 %; at a singularity |qd| <= up_speed / (2 lambda) = 6.25 rad/s before the joint cap


def ur5e_frames(q: Sequence[float]) -> list[np.ndarray]:
    """[T_0 = I, T_1, .., T_6]: (4, 4) base -> DH frame i at joint positions q (6,) rad; T_6 is the flange (tool0),
    z along the tool axis. T_i = T_{i-1} Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    out = [np.eye(4)]
    for th, d, a, al in zip(q, UR5E_DH_D, UR5E_DH_A, UR5E_DH_ALPHA):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        out.append(out[-1] @ np.array([[ct, -st * ca, st * sa, a * ct],
                                       [st, ct * ca, -ct * sa, a * st],
                                       [0.0, sa, ca, d],
                                       [0.0, 0.0, 0.0, 1.0]]))
    return out


def ur5e_jacobian(q: Sequence[float]) -> np.ndarray:
    """(6, 6) geometric Jacobian of the flange in the base frame: [v (m/s); w (rad/s)] = J qd. Joint i turns about
    z of DH frame i-1, so column i = [z_{i-1} x (p_6 - p_{i-1}); z_{i-1}]."""
    frames = ur5e_frames(q)
    p6 = frames[-1][:3, 3]
    J = np.zeros((6, 6))
    for i, T in enumerate(frames[:6]):
        J[:3, i] = np.cross(T[:3, 2], p6 - T[:3, 3])
        J[3:, i] = T[:3, 2]
    return J


def ur5e_lift_qd(q: Sequence[float], speed: float, max_joint_speed: float,
                 damping: float = LIFT_DLS_DAMPING) -> np.ndarray:
    """(6,) joint speeds (rad/s) that move the tool straight up at `speed` (m/s) without turning it, from joint
    positions q: damped least squares qd = J^T (J J^T + lambda^2 I)^-1 [0, 0, speed, 0, 0, 0], then scaled down
    (direction kept) so that max |qd_i| <= max_joint_speed. With zero angular velocity every point of the tool moves
    alike, so the flange Jacobian serves whatever TCP is set on the pendant. The resulting TCP z speed is never
    negative (J J^T (J J^T + lambda^2 I)^-1 is positive semi-definite); at a singularity the unreachable part of
    the motion is dropped instead of blowing up: where straight up would need more than full reach, the arm stays
    stretched and the TCP rises on an arc about the shoulder, drifting inwards (at most 11 mm over the lift to
    z = 0.1 m from the tool-down poses with Q[2] < 0.5 and TCP z in 0..0.1 m, integrated at 100 Hz; orientation
    < 0.1 deg)."""
    J = ur5e_jacobian(q)
    twist = np.array([0.0, 0.0, float(speed), 0.0, 0.0, 0.0])
    qd = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), twist)
    peak = np.max(np.abs(qd))
    return qd * (max_joint_speed / peak) if peak > max_joint_speed else qd


# ---------------------------------------------------------------------------------------------------------------------
# Reachability and lazy imports
# ---------------------------------------------------------------------------------------------------------------------
def probe_tcp(host: str, port: int, timeout_s: float, what: str) -> None:
    """Fail fast (within timeout_s) with a message naming `what` at host:port, before a library would hang on it."""
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        reason = f"no answer within {timeout_s:g} s" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        raise HardwareUnavailable(f"{what} not reachable at {host}:{port} ({reason}); "
                                  f"check the address, the cable and that the device is powered on") from None


def _require(module: str, package: str):
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(f"the real backend needs `{module}` (pip package `{package}`): "
                          f"pip install -r requirements-real.txt") from None


def default_rtde_factory(kind: str, ip: str):
    """ur_rtde's interfaces: kind "receive" -> RTDEReceiveInterface, "control" -> RTDEControlInterface."""
    if kind == "receive":
        return _require("rtde_receive", "ur-rtde").RTDEReceiveInterface(ip)
    if kind == "control":
        return _require("rtde_control", "ur-rtde").RTDEControlInterface(ip)
    raise ValueError(f"rtde kind must be 'receive' or 'control', got {kind!r}")


# ---------------------------------------------------------------------------------------------------------------------
# Gripper: Robotiq EPick, one driver over two transports
# ---------------------------------------------------------------------------------------------------------------------
# Action request fields (Modbus output registers from 0x03E8, sim.md §6): byte 0 = rACT bit0 | rMOD bits1-2 |
# rGTO bit3 | rATR bit4; bytes 1-2 reserved; byte 3 = max vacuum request (abs kPa; URCap "POS"); byte 4 = grip timeout
# (0.1 s; URCap "SPE"); byte 5 = min vacuum (abs kPa; URCap "FOR"). Status (input registers from 0x07D0): byte 0 =
# gACT | gMOD<<1 | gGTO<<3 | gSTA<<4 | gOBJ<<6; byte 1 = gVAS (bits 0-1); byte 2 = gFLT; byte 3 = gPR; byte 4 = gPO.
EPICK_OUT_ADDR = 0x03E8
EPICK_IN_ADDR = 0x07D0


def epick_pack_request(f: dict) -> list[int]:
    """Action fields {ACT, MOD, GTO, ATR, POS, SPE, FOR} -> the three 16-bit output registers (big-endian bytes)."""
    b0 = (f.get("ACT", 0) & 1) | ((f.get("MOD", 0) & 3) << 1) | ((f.get("GTO", 0) & 1) << 3) | ((f.get("ATR", 0) & 1) << 4)
    return [b0 << 8, f.get("POS", 0) & 0xFF, ((f.get("SPE", 0) & 0xFF) << 8) | (f.get("FOR", 0) & 0xFF)]


def epick_unpack_request(regs: Sequence[int]) -> dict:
    b0 = regs[0] >> 8
    return {"ACT": b0 & 1, "MOD": (b0 >> 1) & 3, "GTO": (b0 >> 3) & 1, "ATR": (b0 >> 4) & 1,
            "POS": regs[1] & 0xFF, "SPE": regs[2] >> 8, "FOR": regs[2] & 0xFF}


def epick_pack_status(s: dict) -> list[int]:
    b0 = (s.get("ACT", 0) & 1) | ((s.get("MOD", 0) & 3) << 1) | ((s.get("GTO", 0) & 1) << 3) \
        | ((s.get("STA", 0) & 3) << 4) | ((s.get("OBJ", 0) & 3) << 6)
    return [(b0 << 8) | (s.get("VAS", 0) & 3), ((s.get("FLT", 0) & 0xFF) << 8) | (s.get("PR", 0) & 0xFF),
            (s.get("POS", 0) & 0xFF) << 8]


def epick_unpack_status(regs: Sequence[int]) -> dict:
    """Three input registers from 0x07D0 -> {ACT, MOD, GTO, STA, OBJ, VAS, FLT, PR, POS (= gPO, abs kPa)}."""
    b0, b1, b2, b3, b4 = regs[0] >> 8, regs[0] & 0xFF, regs[1] >> 8, regs[1] & 0xFF, regs[2] >> 8
    return {"ACT": b0 & 1, "MOD": (b0 >> 1) & 3, "GTO": (b0 >> 3) & 1, "STA": (b0 >> 4) & 3, "OBJ": (b0 >> 6) & 3,
            "VAS": b1 & 3, "FLT": b2 & 0x0F, "PR": b3, "POS": b4}


class UrcapTransport:
    """ASCII SET/GET over the Robotiq URCap socket (robot_ip:63352): `SET ACT 1 ATR 1` -> `ack`, `GET POS` -> `POS 50`."""

    def __init__(self, host: str, port: int = URCAP_PORT, timeout_s: float = 1.0):
        self.where = f"{host}:{port}"
        self.timeout_s = timeout_s
        try:
            self.sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        except OSError as e:
            raise HardwareUnavailable(f"gripper URCap socket not reachable at {self.where} ({e.strerror or e}); "
                                      f"is the Robotiq URCap installed and the gripper plugged in?") from None
        self.sock.settimeout(timeout_s)
        self._buf = b""
        self._lock = threading.Lock()

    def _ask(self, line: str) -> str:
        with self._lock:
            try:
                self.sock.sendall((line + "\n").encode())
                deadline = time.monotonic() + self.timeout_s
                while b"\n" not in self._buf:
                    self.sock.settimeout(max(1e-3, deadline - time.monotonic()))
                    chunk = self.sock.recv(1024)
                    if not chunk:
                        raise ConnectionError(f"gripper URCap socket {self.where} closed the connection")
                    self._buf += chunk
            except socket.timeout:
                self._buf = b""
                raise TimeoutError(f"gripper at {self.where} did not answer {line!r} within {self.timeout_s:g} s") from None
            answer, self._buf = self._buf.split(b"\n", 1)
            return answer.decode(errors="replace").strip()

    def set(self, **fields: int) -> None:
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in fields.items())
        answer = self._ask(line)
        if answer != "ack":
            raise RuntimeError(f"gripper at {self.where} answered {answer!r} to {line!r} (expected 'ack')")

    def get(self, *names: str) -> dict:
        out = {}
        for name in names:
            answer = self._ask(f"GET {name}").split()
            if len(answer) != 2 or answer[0] != name or not answer[1].lstrip("-").isdigit():
                raise RuntimeError(f"gripper at {self.where} answered {' '.join(answer)!r} to 'GET {name}'")
            out[name] = int(answer[1])
        return out

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class ModbusTransport:
    """Modbus RTU (pymodbus) over RS-485 ("/dev/ttyUSB0") or RTU framing over TCP ("tcp:HOST:PORT", e.g. an RS-485
    to Ethernet converter, and the tests). Holds a shadow of the action fields; every `set` writes all three registers."""

    def __init__(self, port: str, baudrate: int = 115200, device_id: int = 9, timeout_s: float = 1.0):
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        from pymodbus.framer import FramerType
        self.where, self.device_id = port, device_id
        if port.startswith("tcp:"):
            host, _, p = port[4:].rpartition(":")
            probe_tcp(host, int(p), timeout_s, "gripper (Modbus RTU over TCP)")
            self.client = ModbusTcpClient(host, port=int(p), framer=FramerType.RTU, timeout=timeout_s, retries=0)
        else:
            if not os.path.exists(port):
                raise HardwareUnavailable(f"gripper serial port {port} does not exist; check the RS-485 adapter "
                                          f"(ls /dev/ttyUSB*) and gripper_port")
            _require("serial", "pyserial")
            self.client = ModbusSerialClient(port, framer=FramerType.RTU, baudrate=baudrate, bytesize=8, parity="N",
                                             stopbits=1, timeout=timeout_s, retries=1)
        if not self.client.connect():
            raise HardwareUnavailable(f"gripper not reachable on {port} (Modbus connect failed)")
        self.fields = {"ACT": 0, "MOD": 0, "GTO": 0, "ATR": 0, "POS": 0, "SPE": 0, "FOR": 0}
        self._lock = threading.Lock()

    def _check(self, rr, what: str):
        if rr is None or rr.isError():
            raise TimeoutError(f"gripper on {self.where} (device {self.device_id}) did not answer {what}: {rr}")
        return rr

    def set(self, **fields: int) -> None:
        from pymodbus.exceptions import ModbusException
        with self._lock:
            if fields.get("ACT", 1) == 0:        # deactivation resets the whole request (GTO, ATR, ...)
                self.fields = dict.fromkeys(self.fields, 0)
            self.fields.update({k: int(v) for k, v in fields.items()})
            try:
                self._check(self.client.write_registers(EPICK_OUT_ADDR, epick_pack_request(self.fields),
                                                        device_id=self.device_id), f"the action request {fields}")
            except ModbusException as e:
                raise TimeoutError(f"gripper on {self.where}: action request {fields} failed ({e})") from None

    def get(self, *names: str) -> dict:
        from pymodbus.exceptions import ModbusException
        with self._lock:
            try:
                rr = self._check(self.client.read_input_registers(EPICK_IN_ADDR, count=3, device_id=self.device_id),
                                 "the status read")
            except ModbusException as e:
                raise TimeoutError(f"gripper on {self.where}: status read failed ({e})") from None
        st = epick_unpack_status(rr.registers)
        return {n: st[n] for n in names}

    def close(self) -> None:
        self.client.close()


class Gripper:
    """Robotiq EPick driver over either transport; the same sequences as the reference's URCap driver (§4)."""

    def __init__(self, transport, cfg: RealConfig | None = None):
        self.t = transport
        self.cfg = cfg or RealConfig()

    def activate(self, timeout_s: float = 5.0) -> None:
        """GTO 0, ACT 0, ACT 1, then wait for STA == 3 (operational)."""
        self.t.set(GTO=0)
        self.t.set(ACT=0)
        self.t.set(ACT=1)
        deadline = time.monotonic() + timeout_s
        while self.t.get("STA")["STA"] != 3:
            if time.monotonic() > deadline:
                raise TimeoutError(f"gripper {getattr(self.t, 'where', '')} did not become active within {timeout_s:g} s")
            time.sleep(0.02)

    def grip(self) -> None:
        """Automatic grip: activate (clears a previous release), vacuum request POS + automatic mode, then GTO 1.
        Over Modbus the grip timeout and min vacuum bytes are written too (the URCap keeps its own settings)."""
        self.activate()
        if isinstance(self.t, ModbusTransport):
            self.t.set(POS=self.cfg.grip_max_kpa_abs, MOD=0, SPE=int(round(self.cfg.grip_timeout_s * 10)),
                       FOR=self.cfg.grip_min_kpa_abs)
        else:
            self.t.set(POS=self.cfg.grip_max_kpa_abs, MOD=0)
        self.t.set(GTO=1)

    def release(self) -> None:
        """Automatic release: ACT 1, ATR 1."""
        self.t.set(ACT=1, ATR=1)

    def read(self) -> tuple[float, int]:
        """-> (pressure_kpa relative: 0 atmosphere, -100 vacuum; gOBJ 0..3)."""
        st = self.t.get("POS", "OBJ")
        return float(st["POS"]) - ATMOSPHERE_KPA, int(st["OBJ"])

    def close(self) -> None:
        self.t.close()


def make_gripper(cfg: RealConfig) -> Gripper | None:
    if cfg.gripper == "none":
        return None
    if cfg.gripper == "urcap":
        host, port = cfg.robot_ip, URCAP_PORT
        if cfg.gripper_port:
            host, _, p = str(cfg.gripper_port).rpartition(":")
            host, port = (host or cfg.robot_ip), int(p)
        probe_tcp(host, port, cfg.connect_timeout_s, "gripper (Robotiq URCap socket)")
        return Gripper(UrcapTransport(host, port, cfg.gripper_timeout_s), cfg)
    return Gripper(ModbusTransport(cfg.gripper_port or "/dev/ttyUSB0", cfg.modbus_baudrate, cfg.modbus_device_id,
                                   cfg.gripper_timeout_s), cfg)


# ---------------------------------------------------------------------------------------------------------------------
# Cameras: processing (pure numpy), fusion geometry, capture
# ---------------------------------------------------------------------------------------------------------------------
def _area_bounds(n_in: int, n_out: int) -> np.ndarray:
    """Start index of each output cell when n_in pixels are split evenly into n_out cells (every pixel used once)."""
    return np.floor(np.arange(n_out) * n_in / n_out).astype(int)


def depth_to_128(depth_m: np.ndarray) -> np.ndarray:
    """(480, 640) metres (0 = invalid) -> (128, 128) float32 metres: crop columns 124:604, then pool 3.75x3.75-pixel
    cells. The reference resizes the near-is-bright uint8 image to 384x384 and 3x3 max-pools it; the same thing in
    metres is a min over the valid pixels of each cell (a cell with no valid pixel stays 0 = invalid). Pooling the
    480x480 crop directly keeps every pixel (a resize would drop or blend some)."""
    crop = depth_m[:, RGB_CROP[0]:RGB_CROP[1]].astype(np.float32)        # (480, 480)
    big = np.where(crop > 0, crop, np.inf)
    idx = _area_bounds(crop.shape[0], 128)
    pooled = np.minimum.reduceat(np.minimum.reduceat(big, idx, axis=0), idx, axis=1)   # (128, 128)
    return np.where(np.isfinite(pooled), pooled, 0.0).astype(np.float32)


def rgb_to_128(bgr: np.ndarray) -> np.ndarray:
    """(480, 640, 3) BGR uint8 -> (128, 128, 3) RGB uint8: crop columns 124:604, area-average resize, BGR -> RGB."""
    crop = bgr[:, RGB_CROP[0]:RGB_CROP[1]].astype(np.float32)            # (480, 480, 3)
    idx = _area_bounds(crop.shape[0], 128)
    sums = np.add.reduceat(np.add.reduceat(crop, idx, axis=0), idx, axis=1)   # (128, 128, 3)
    counts = np.diff(np.r_[idx, crop.shape[0]])
    small = sums / (counts[:, None, None] * counts[None, :, None])
    return np.round(small[..., ::-1]).astype(np.uint8)


def deproject(depth_m: np.ndarray, fx: float, fy: float, ppx: float, ppy: float) -> np.ndarray:
    """(H, W) metres -> (N, 3) float32 points in the camera frame (x right, y down, z forward), invalid dropped.
    Pinhole deprojection (the D405's small lens distortion is ignored)."""
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float32)
    return np.stack([(u - ppx) / fx * z, (v - ppy) / fy * z, z], axis=1).astype(np.float32)


def nominal_extrinsics(angle_deg: float = 31.0, x_distance: float = 0.205, y_distance: float = 0.0) -> np.ndarray:
    """(2, 4, 4) camera -> fused-frame transforms (voxel-serl.md §5 PointCloudFusion): camera 1 rotated about x by
    +angle at (y_distance/2, x_distance/2, 0), camera 2 by -angle at the mirrored place."""
    out = np.zeros((2, 4, 4))
    for i, s in enumerate((1.0, -1.0)):
        out[i, :3, :3] = R.from_euler("x", s * angle_deg, degrees=True).as_matrix()
        out[i, :3, 3] = [s * y_distance / 2, s * x_distance / 2, 0.0]
        out[i, 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def save_calibration(path: str, transforms: np.ndarray) -> None:
    """(2, 4, 4) camera -> fused transforms, atomically, as .npy or .json (by extension)."""
    transforms = np.asarray(transforms, dtype=np.float64)
    if transforms.shape != (2, 4, 4):
        raise ValueError(f"{path}: calibration must be (2, 4, 4) transforms, got {transforms.shape}")
    if path.endswith(".json"):
        _atomic_write_text(path, json.dumps({"format": "suction-serl-fusion-v1", "camera_to_fused": transforms.tolist()}))
    elif path.endswith(".npy"):
        tmp = f"{path}.{os.getpid()}.tmp.npy"
        np.save(tmp, transforms)
        os.replace(tmp, path)
    else:
        raise ValueError(f"{path}: calibration file must end in .npy or .json")


def load_calibration(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: calibration file not found (write it with `python real_robot.py calibrate --out {path}`)")
    try:
        T = np.asarray(json.load(open(path))["camera_to_fused"] if path.endswith(".json") else np.load(path), float)
    except (ValueError, KeyError, OSError) as e:
        raise ValueError(f"{path}: not a calibration file ({e})") from None
    if T.shape != (2, 4, 4) or not np.allclose(T[:, 3], [0, 0, 0, 1]) or \
            not np.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-5):
        raise ValueError(f"{path}: expected two rigid 4x4 transforms, got shape {T.shape}")
    return T


class _Camera:
    """One D405 by serial: a daemon reader thread keeps the latest depth (aligned to colour when colour is on),
    colour, and filtered depth (decimation 2, threshold 0-0.25 m, temporal) for point clouds."""

    def __init__(self, rs, serial: str, cfg: RealConfig, color: bool, points: bool):
        self.rs, self.serial, self.cfg, self.color, self.points = rs, serial, cfg, color, points
        self.conf = rs.config()
        self.conf.enable_device(serial)
        self.conf.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        if color:
            self.conf.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.bgr8, cfg.fps)
        self.align = rs.align(rs.stream.color) if color else None
        self.filters = [rs.decimation_filter(cfg.decimation), rs.threshold_filter(cfg.depth_min_m, cfg.depth_max_m),
                        rs.temporal_filter(*cfg.temporal)] if points else []
        self.pipe = rs.pipeline()
        try:
            profile = self.pipe.start(self.conf)
        except RuntimeError as e:
            raise HardwareUnavailable(f"camera {serial}: the streams did not start ({e}); is it on a USB 3 port and "
                                      f"not open in another program?") from None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.latest: dict | None = None
        self.error: BaseException | None = None
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"d405-{serial}", daemon=True)
        self.thread.start()

    def _grab(self) -> dict:
        fs = self.pipe.wait_for_frames(int(self.cfg.camera_timeout_s * 1000))
        out = {"t": time.monotonic()}
        if self.points:
            f = fs.get_depth_frame()
            for flt in self.filters:
                f = flt.process(f)
            intr = f.profile.as_video_stream_profile().get_intrinsics()
            out["filtered"] = np.asanyarray(f.get_data()).astype(np.float32) * self.depth_scale
            out["intrinsics"] = (intr.fx, intr.fy, intr.ppx, intr.ppy)
        if self.align is not None:
            fs = self.align.process(fs)
            out["color"] = np.asanyarray(fs.get_color_frame().get_data()).copy()
        out["depth"] = np.asanyarray(fs.get_depth_frame().get_data()).astype(np.float32) * self.depth_scale
        return out

    def _run(self) -> None:
        restarted = False
        while not self._stop.is_set():
            try:
                frame = self._grab()
            except Exception as e:                   # freeze/unplug: restart the pipeline once, then give up
                if self._stop.is_set():
                    break
                if not restarted:
                    restarted = True
                    try:
                        self.pipe.stop()
                        self.pipe.start(self.conf)
                        continue
                    except Exception:
                        pass
                with self._cv:
                    self.error = RuntimeError(f"camera {self.serial} stopped delivering frames: {e}")
                    self._cv.notify_all()
                break
            restarted = False
            with self._cv:
                self.latest = frame
                self._cv.notify_all()

    def get(self) -> dict:
        deadline = time.monotonic() + self.cfg.camera_timeout_s
        with self._cv:
            while self.latest is None and self.error is None:
                if not self._cv.wait(timeout=max(0.0, deadline - time.monotonic())):
                    break
            if self.error is not None:
                raise self.error
            if self.latest is None or time.monotonic() - self.latest["t"] > self.cfg.camera_timeout_s:
                raise RuntimeError(f"camera {self.serial}: no frame for {self.cfg.camera_timeout_s:g} s")
            return self.latest

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=self.cfg.camera_timeout_s + 1)
        try:
            self.pipe.stop()
        except Exception:
            pass


class RealSenseCameras:
    """The wrist D405s by serial (camera 1 first: it gives the rgb), their processing and the fusion into the TOOL frame.
    The serials are checked at construction; the streams open then (open_now) or at the first `frames` call, with
    colour only if rgb is needed and the point-cloud filters only if points are (reopened if a later call needs more)."""

    def __init__(self, serials: Sequence[str], cfg: RealConfig | None = None, rs=None, need_rgb: bool = True,
                 need_points: bool = True, calibration: str | np.ndarray | None = None, open_now: bool = True):
        self.cfg = cfg or RealConfig()
        self.rs = rs = rs or _require("pyrealsense2", "pyrealsense2")
        self.serials = [str(s) for s in serials]
        found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        for s in serials:
            if str(s) not in found:
                raise HardwareUnavailable(f"RealSense camera serial {s} not found (connected: {', '.join(found) or 'none'}); "
                                          f"check the USB cable and camera_serials")
        if isinstance(calibration, str) and calibration:
            self.camera_to_fused = load_calibration(calibration)
        elif calibration is not None and not isinstance(calibration, str):
            self.camera_to_fused = np.asarray(calibration, float)
        else:
            self.camera_to_fused = nominal_extrinsics(self.cfg.fusion_angle_deg, self.cfg.fusion_x_distance,
                                                      self.cfg.fusion_y_distance)
        self.fused_to_tool = np.eye(4)
        self.fused_to_tool[2, 3] = -self.cfg.cup_lip_z_in_fused_m
        self.cams: list[_Camera] = []
        self.has_rgb = self.has_points = False
        if open_now:
            self.open(need_rgb, need_points)

    def open(self, need_rgb: bool, need_points: bool) -> None:
        self.close()
        try:
            for i, s in enumerate(self.serials):
                self.cams.append(_Camera(self.rs, s, self.cfg, color=(i == 0 and need_rgb), points=need_points))
        except BaseException:
            self.close()
            raise
        self.has_rgb, self.has_points = bool(need_rgb), bool(need_points)

    def raw(self) -> list[dict]:
        return [c.get() for c in self.cams]

    def frames(self, need_rgb: bool, need_depth: bool, need_points: bool) -> dict:
        if not self.cams or (need_rgb and not self.has_rgb) or (need_points and not self.has_points):
            self.open(need_rgb or self.has_rgb, need_points or self.has_points)
        latest = self.raw()
        out = {}
        if need_rgb:
            out["rgb"] = rgb_to_128(latest[0]["color"])                                        # (128, 128, 3)
        if need_depth:
            d = [depth_to_128(f["depth"]) for f in latest]
            while len(d) < 2:
                d.append(np.zeros((128, 128), np.float32))
            out["depth_m"] = np.stack(d[:2])                                                    # (2, 128, 128)
        if need_points:
            out["points"] = [transform_points(self.fused_to_tool @ self.camera_to_fused[i], deproject(f["filtered"], *f["intrinsics"]))
                             for i, f in enumerate(latest)]                                     # [(N_i, 3)] tool frame
        return out

    def close(self) -> None:
        for c in self.cams:
            c.close()
        self.cams = []


def _half_transform(T: np.ndarray) -> np.ndarray:
    """H with H @ H == T (rigid): rotation by half the angle, translation (R_h + I)^-1 t."""
    rh = R.from_matrix(T[:3, :3]) ** 0.5
    H = np.eye(4)
    H[:3, :3] = rh.as_matrix()
    H[:3, 3] = np.linalg.solve(H[:3, :3] + np.eye(3), T[:3, 3])
    return H


def calibrate(sample_source: Callable[[], list], out: str, samples: int = 20, initial: np.ndarray | None = None,
              max_correspondence_m: float = 1e-3, voxel_normal_radius_m: float = 0.005,
              between: Callable[[int], None] | None = None, log=print) -> np.ndarray:
    """Fine-tune the two camera -> fused extrinsics with point-to-plane ICP (voxel-serl.md §5 CalibrationTread).

    `sample_source()` returns [(N1, 3), (N2, 3)] raw camera-frame points; `between(i)` runs between samples (move the
    robot or the scene so the samples differ). Each sample: both clouds into the fused frame with `initial`, normals,
    pairwise point-to-plane ICP of cloud 1 onto cloud 2 from identity. The corrections are averaged (scipy
    Rotation.mean, translation mean), split in half between the cameras, saved atomically to `out` (.npy/.json)."""
    o3d = _require("open3d", "open3d")
    T0 = nominal_extrinsics() if initial is None else np.asarray(initial, float)
    rots, trans = [], []
    for i in range(samples):
        if between is not None and i:
            between(i)
        c1, c2 = sample_source()[:2]
        pcs = []
        for T, c in ((T0[0], c1), (T0[1], c2)):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(transform_points(T, np.asarray(c)).astype(np.float64)))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_normal_radius_m, max_nn=30))
            pcs.append(pc)
        reg = o3d.pipelines.registration.registration_icp(
            pcs[0], pcs[1], max_correspondence_m, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPlane())
        log(f"calibration sample {i + 1}/{samples}: fitness {reg.fitness:.3f}, rmse {reg.inlier_rmse * 1e3:.3f} mm")
        if reg.fitness <= 0:
            continue
        rots.append(np.asarray(reg.transformation)[:3, :3])
        trans.append(np.asarray(reg.transformation)[:3, 3])
    if not rots:
        raise RuntimeError("calibration: ICP found no overlap in any sample; point both cameras at a textured, "
                           "non-planar object in the voxel box and retry")
    T = np.eye(4)
    T[:3, :3] = R.from_matrix(np.stack(rots)).mean().as_matrix()
    T[:3, 3] = np.mean(trans, axis=0)
    H = _half_transform(T)                  # H T0[0] c1 ~ H^-1 T0[1] c2  (since H H = T)
    result = np.stack([H @ T0[0], np.linalg.inv(H) @ T0[1]])
    save_calibration(out, result)
    log(f"calibration: {len(rots)} samples, correction {np.degrees(R.from_matrix(T[:3, :3]).magnitude()):.3f} deg, "
        f"{np.linalg.norm(T[:3, 3]) * 1e3:.3f} mm -> {out}")
    return result


# ---------------------------------------------------------------------------------------------------------------------
# The backend
# ---------------------------------------------------------------------------------------------------------------------
class RealBackend:
    """env.py's Backend on the UR5e (see the module docstring for the constructor and its kwargs)."""

    def __init__(self, robot_ip: str | None = None, camera_serials: Sequence[str] | None = None,
                 gripper: str | None = None, gripper_port: str | None = None, calibration: str | None = None,
                 config: RealConfig | str | None = None, dry_run: bool = False, obs: Sequence[str] | None = None,
                 controller_config: ControllerConfig | None = None, *, rtde_factory=None, realsense=None,
                 gripper_driver=None, log: Callable[[str], None] = print, handle_sigint: bool = True,
                 **config_fields):
        explicit = {name: value for name, value in (("robot_ip", robot_ip), ("gripper", gripper),
                                                    ("gripper_port", gripper_port), ("calibration", calibration))
                    if value is not None}
        if camera_serials is not None:           # (a bare string is left for validate to reject)
            explicit["camera_serials"] = camera_serials if isinstance(camera_serials, str) else tuple(camera_serials)
        cfg = make_config(config, **config_fields, **explicit)
        if not cfg.robot_ip:
            raise ValueError("robot_ip is not set: pass robot_ip=... (or --robot-ip) or set it in the config JSON")
        self.cfg, self.dry_run, self.log = cfg, bool(dry_run), log
        obs = tuple(obs) if obs is not None else None      # None: serials checked now, streams opened on first use
        self.n_boxes = max(1, len(cfg.reset_poses))
        self._rtde_r = self._rtde_c = None
        self.gripper: Gripper | None = None
        self.cameras: RealSenseCameras | None = None
        self._closed, self._robot_stopped = False, False
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._tick_cv = threading.Condition()
        self._ticks = self._last_goal = 0
        self._error: BaseException | None = None
        self._prev_sigint = None
        self.reconnects, self.step_overruns, self.tick_overruns, self._failures = 0, 0, 0, 0
        try:
            # 1. reachability first: seconds, one message naming the address (no hang inside a library)
            if rtde_factory is None:
                probe_tcp(cfg.robot_ip, RTDE_PORT, cfg.connect_timeout_s, "robot (RTDE)")
                if not self.dry_run:
                    probe_tcp(cfg.robot_ip, SCRIPT_PORT, cfg.connect_timeout_s, "robot (script interface)")
                rtde_factory = default_rtde_factory
            self._rtde_factory = rtde_factory
            self.gripper = gripper_driver if gripper_driver is not None else make_gripper(cfg)
            if cfg.camera_serials and (obs is None or any(k in obs for k in ("rgb", "depth", "voxel"))):
                keys = obs or ()
                self.cameras = RealSenseCameras(cfg.camera_serials, cfg, realsense, need_rgb="rgb" in keys,
                                                need_points="voxel" in keys, calibration=cfg.calibration or None,
                                                open_now=obs is not None)
            # 2. connect (dry run: no control interface -> no script on the robot, nothing can move)
            self._rtde_r = rtde_factory("receive", cfg.robot_ip)
            if not self.dry_run:
                self._rtde_c = rtde_factory("control", cfg.robot_ip)
                self._rtde_c.zeroFtSensor()
            self.ctrl = ImpedanceController(controller_config or ControllerConfig())
            self.suction_logic = SuctionLogic()
            self._f_lp, self._tau_lp, self._raw_ft = np.zeros(3), np.zeros(3), np.zeros(6)
            self._pressure, self._obj = 0.0, 3
            if self.gripper is not None:
                self._pressure, self._obj = self.gripper.read()
            self._state = self._read_state()
            self.ctrl.reset(self._state)
            self.target = (self._state.pos.copy(), self._state.quat.copy())
            self._reset_quat = self._state.quat.copy()
            self._mode, self._mode_ack = "idle", "idle"
            self._truncated, self._box = False, 0
            self.last_wrench = np.zeros(6)
            self._gripper_q: queue.Queue = queue.Queue()
            # 3. threads, Ctrl-C, exit
            self._threads = [threading.Thread(target=self._control_loop, name="real-control", daemon=True),
                             threading.Thread(target=self._gripper_loop, name="real-gripper", daemon=True)]
            for t in self._threads:
                t.start()
            if handle_sigint and threading.current_thread() is threading.main_thread():
                self._prev_sigint = signal.signal(signal.SIGINT, self._on_sigint)
            atexit.register(self.close)
        except BaseException:
            self.close()
            raise

    # -- Backend contract ---------------------------------------------------------------------------------------------
    def box_name(self, i: int) -> str:
        return self.cfg.box_names[i] if i < len(self.cfg.box_names) else f"real_box_{i}"

    def nominal_start(self, i: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The configured reset pose of box i (the env adds the start offset)."""
        if not self.cfg.reset_poses:
            raise ValueError("RealConfig.reset_poses is empty: put one TCP pose [x, y, z, rx, ry, rz] per box in the "
                             "config JSON (`python real_robot.py check` prints the current pose)")
        self._box = int(i) % len(self.cfg.reset_poses)
        return ur_pose_to_pos_quat(self.cfg.reset_poses[self._box])

    def reset(self, pos, quat) -> None:
        """Stop force mode, release, move up to safe_z, moveJ/moveL to the box's reset pose, damping + zero F/T, then
        the (perturbed) start pose under impedance control until |v| < settle_vel."""
        self._check()
        try:
            pos = np.clip(np.asarray(pos, float), self.cfg.pos_low, self.cfg.pos_high)
            quat = np.asarray(quat, float) / np.linalg.norm(quat)
            self._set_mode("idle")               # the control thread stops sending force mode ...
            self._call_c("forceModeStop")        # ... and force mode is off whatever it was before
            with self._lock:
                self.suction_logic.reset()
            self._gripper_q.put("release")
            t_rel = time.monotonic() + 1.0       # let the box go before moving up (the read-back says no object)
            while not self.dry_run and self.gripper is not None and self._obj != 3 and time.monotonic() < t_rel:
                self._wait_ticks(1)
            if self.dry_run:
                self.log(f"[dry-run] reset: would move up to z >= {self.cfg.safe_z} m, to reset pose {self._box}, "
                         f"then to {np.round(pos, 4).tolist()}")
            else:
                self._move_to_reset_pose()
            self._call_c("forceModeSetDamping", self.cfg.forcemode_damping)
            self._call_c("zeroFtSensor")
            time.sleep(0.05)
            with self._lock:
                self._f_lp[:], self._tau_lp[:] = 0.0, 0.0
                self._reset_quat = quat.copy()
                self.ctrl.reset(self._state)
                self.target = (pos.copy(), quat.copy())
                self.ctrl.set_target(pos, quat)
                self._truncated = False
            self._set_mode("force")
            t_end = time.monotonic() + self.cfg.settle_timeout_s
            self._wait_ticks(int(0.2 * self.cfg.hz))
            while np.linalg.norm(self._state.lin_vel) >= self.cfg.settle_vel and time.monotonic() < t_end:
                self._wait_ticks(1)
            if time.monotonic() >= t_end:
                self.log(f"[real] reset: still moving at {np.linalg.norm(self._state.lin_vel):.3f} m/s after "
                         f"{self.cfg.settle_timeout_s:g} s; starting anyway")
            with self._lock:                   # the approach to the start pose does not count against the episode
                self._truncated = False
                self.ctrl.truncated = False
            with self._tick_cv:
                self._last_goal = self._ticks      # the episode's step clock starts now
        except BaseException:
            self.close()
            raise

    def set_target(self, pos, quat) -> None:
        self._check()
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):   # e.g. a NaN action: never to forceMode
            raise ValueError(f"set_target: non-finite target pos {np.asarray(pos).tolist()}, "
                             f"quat {np.asarray(quat).tolist()}; the previous target is kept")
        pos, quat = clip_to_safety_box(pos, quat, self._reset_quat, self.cfg)
        with self._lock:
            self.target = (pos, quat)
            self.ctrl.set_target(pos, quat)

    def suction(self, cmd: float) -> None:
        """The raw a[6]; controller.SuctionLogic turns it into grip/release at the control rate."""
        with self._lock:
            self.suction_logic.set_command(cmd)

    def advance(self, n_ticks: int) -> bool:
        """Wall clock: return n control ticks after the previous advance returned, i.e. fill the step period like the
        reference's step (the env's own work between steps counts; an overrun is logged and at least one tick
        passes). True when the episode is truncated (force, forceMode failure, RTDE drop)."""
        self._check()
        with self._tick_cv:
            goal = self._last_goal + int(n_ticks)
            if goal <= self._ticks:
                self.step_overruns += 1
                self.log(f"[real] step overran by {(self._ticks + 1 - goal) * 1e3 / self.cfg.hz:.0f} ms")
                goal = self._ticks + 1
            self._last_goal = goal
        self._wait_until(goal)
        return bool(self._truncated)

    def _wait_until(self, goal: int) -> None:
        """Block until the control thread has run tick `goal` (closes the backend on any error or Ctrl-C)."""
        try:
            with self._tick_cv:
                deadline = time.monotonic() + 4.0 * max(goal - self._ticks, 0) / self.cfg.hz + 2.0
                while self._ticks < goal and not self._stop.is_set():
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"control loop stalled: {goal - self._ticks} ticks missing")
                    self._tick_cv.wait(timeout=0.05)
        except BaseException:
            self.close()
            raise
        self._check()

    def _wait_ticks(self, n: int) -> None:
        self._wait_until(self._ticks + int(n))

    def state(self) -> RobotState:
        self._check()
        with self._lock:
            s = self._state
            return dataclasses.replace(s, pos=s.pos.copy(), quat=s.quat.copy(), lin_vel=s.lin_vel.copy(),
                                       ang_vel=s.ang_vel.copy(), force=s.force.copy(), torque=s.torque.copy())

    def frames(self, need_rgb: bool, need_depth: bool, need_points: bool) -> dict:
        if not (need_rgb or need_depth or need_points):
            return {}
        if self.cameras is None:
            raise ValueError("camera frames requested but no cameras are open (camera_serials empty or obs had no "
                             "rgb/depth/voxel)")
        try:
            return self.cameras.frames(need_rgb, need_depth, need_points)
        except BaseException:
            self.close()
            raise

    def info(self) -> dict:
        with self._lock:
            seal = self._obj in (1, 2)
        return {"seal": seal, "seal_fail": "", "grasped": seal}   # the cause of a failed seal is not observable here

    def close(self) -> None:
        """Clean stop: forceModeStop + speedStop, suction released, threads joined, devices disconnected. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        with self._tick_cv:
            self._tick_cv.notify_all()
        me = threading.current_thread()
        for t in self._threads:
            if t is not me and t.is_alive():
                t.join(timeout=5.0)
        self._stop_robot()
        if self.gripper is not None:
            if not self._threads:            # the gripper thread releases on its way out; without it, do it here
                self._release_quietly()
            try:
                self.gripper.close()
            except Exception:
                pass
        if self.cameras is not None:
            self.cameras.close()
        for obj, names in ((self._rtde_c, ("stopScript", "disconnect")), (self._rtde_r, ("disconnect",))):
            for name in names:
                try:
                    if obj is not None and hasattr(obj, name):
                        getattr(obj, name)()
                except Exception:
                    pass
        if self._prev_sigint is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._prev_sigint)
            self._prev_sigint = None
        try:
            atexit.unregister(self.close)
        except Exception:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- internals ----------------------------------------------------------------------------------------------------
    def _check(self) -> None:
        if self._error is not None:
            err = self._error
            self.close()
            raise RuntimeError(f"real robot stopped: {type(err).__name__}: {err}") from err
        if self._closed:
            raise RuntimeError("real robot backend is closed")

    def _on_sigint(self, signum, frame):
        self._stop.set()                     # the control thread stops force mode at once, whatever the main thread does
        raise KeyboardInterrupt

    def _call_c(self, name: str, *args):
        if self._rtde_c is not None:
            return getattr(self._rtde_c, name)(*args)
        return None

    def _read_state(self, _retries: int | None = None) -> RobotState:
        """One RTDE read -> RobotState (low-pass F/T). A dropped connection truncates + reconnects (_recover) and reads
        again, at most cfg.reconnect_attempts times in a row, then HardwareUnavailable (no unbounded recursion when a
        reconnect 'succeeds' but the reads keep failing)."""
        r = self._rtde_r
        try:
            pose, speed, ft, q = r.getActualTCPPose(), r.getActualTCPSpeed(), r.getActualTCPForce(), r.getActualQ()
            if hasattr(r, "isConnected") and not r.isConnected():
                raise ConnectionError("RTDE receive interface disconnected")
        except Exception as e:
            if hasattr(r, "isConnected") and r.isConnected() and not isinstance(e, ConnectionError):
                raise
            left = self.cfg.reconnect_attempts if _retries is None else _retries
            if left <= 0:
                raise HardwareUnavailable(f"RTDE reads from {self.cfg.robot_ip} keep failing after "
                                          f"{self.cfg.reconnect_attempts} reconnects: {e}") from e
            self._recover(f"RTDE dropped ({e})")
            return self._read_state(left - 1)
        if len(pose) != 6 or len(speed) != 6 or len(ft) != 6 or len(q) != 6:
            raise RuntimeError(f"RTDE returned a malformed state: pose {pose}, speed {speed}, force {ft}, joints {q}")
        self._q = np.asarray(q, float)           # joint positions (rad), for the reset's speedJ lift
        pos, quat = ur_pose_to_pos_quat(pose)
        ft = np.asarray(ft, float)
        self._raw_ft = ft
        a = self.cfg.force_lp_alpha
        self._f_lp = a * ft[:3] + (1 - a) * self._f_lp
        self._tau_lp = a * ft[3:] + (1 - a) * self._tau_lp
        speed = np.asarray(speed, float)
        return RobotState(pos=pos, quat=quat, lin_vel=speed[:3], ang_vel=speed[3:], force=self._f_lp.copy(),
                          torque=self._tau_lp.copy(), pressure_kpa=float(self._pressure), obj_status=int(self._obj))

    def _recover(self, reason: str) -> None:
        """Truncate the episode, reconnect RTDE (both interfaces), hold the current pose, carry on."""
        self._truncated = True
        self.reconnects += 1
        self.log(f"[real] {reason}: truncating the episode and reconnecting RTDE")
        try:
            self._call_c("forceModeStop")
        except Exception:
            pass
        for attempt in range(1, self.cfg.reconnect_attempts + 1):
            try:
                for kind in (("receive", "control") if self._rtde_c is not None else ("receive",)):
                    obj = self._rtde_r if kind == "receive" else self._rtde_c
                    if hasattr(obj, "isConnected") and obj.isConnected() and kind == "receive":
                        continue
                    ok = obj.reconnect() if hasattr(obj, "reconnect") else False
                    if not ok:
                        obj = self._rtde_factory(kind, self.cfg.robot_ip)
                        if kind == "receive":
                            self._rtde_r = obj
                        else:
                            self._rtde_c = obj
                pose = self._rtde_r.getActualTCPPose()
                self._call_c("forceModeSetDamping", self.cfg.forcemode_damping)
                with self._lock:
                    p, q = ur_pose_to_pos_quat(pose)
                    if hasattr(self, "_state"):          # (not yet during construction: its first read follows)
                        self._state = dataclasses.replace(self._state, pos=p, quat=q)
                        self.ctrl.reset(self._state)    # hold here until the env resets
                        self.target = (p, q)
                return
            except Exception as e:
                self.log(f"[real] reconnect attempt {attempt}/{self.cfg.reconnect_attempts} failed: {e}")
                time.sleep(0.5)
        raise HardwareUnavailable(f"RTDE connection to {self.cfg.robot_ip} lost and not restored after "
                                  f"{self.cfg.reconnect_attempts} attempts")

    def _set_mode(self, mode: str, timeout_s: float = 2.0) -> None:
        with self._lock:
            self._mode = mode
        deadline = time.monotonic() + timeout_s
        while self._mode_ack != mode:
            self._check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"control thread did not switch to {mode!r} within {timeout_s:g} s")
            time.sleep(0.002)
        with self._tick_cv:
            self._last_goal = self._ticks          # the step clock (advance) starts now

    def _control_loop(self) -> None:
        period, next_t = 1.0 / self.cfg.hz, time.monotonic()
        try:
            while not self._stop.is_set():
                self._tick()
                with self._tick_cv:
                    self._ticks += 1
                    self._tick_cv.notify_all()
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -4 * period:        # overran by > 40 ms: count it and re-anchor the clock
                    self.tick_overruns += 1
                    next_t = time.monotonic()
        except BaseException as e:
            self._error = e
            self._error_tb = traceback.format_exc()
            self._stop.set()
        finally:
            self._stop_robot()
            with self._tick_cv:
                self._tick_cv.notify_all()

    def _tick(self) -> None:
        state = self._read_state()
        with self._lock:
            self._state = state
            mode = self._mode
            if mode == "force":      # the controller low-passes the raw F/T sample itself (truncation, softening)
                wrench = np.asarray(self.ctrl.wrench(state, raw_force=self._raw_ft[:3]), float)
                if not np.all(np.isfinite(wrench)):   # a NaN reading: stop (forceModeStop, speedStop), never send it
                    raise RuntimeError(f"non-finite wrench {wrench.tolist()} from state pos {state.pos.tolist()}, "
                                       f"vel {state.lin_vel.tolist()}, force {self._raw_ft.tolist()}")
                self.last_wrench = wrench
                if self.ctrl.truncated:
                    self._truncated = True
        if mode == "force":
            if self.dry_run:
                if self._ticks % int(self.cfg.hz / 10) == 0:
                    self.log(f"[dry-run] wrench F {np.round(wrench[:3], 2).tolist()} N, "
                             f"tau {np.round(wrench[3:], 3).tolist()} N m")
            elif self._rtde_c.forceMode(TASK_FRAME, SELECTION, wrench.tolist(), FORCE_MODE_TYPE,
                                        list(self.cfg.forcemode_limits)):
                self._failures = 0
            else:
                self._failures += 1              # a reconnect that does not help (protective stop) must not loop
                if self._failures > self.cfg.reconnect_attempts:
                    raise HardwareUnavailable(f"forceMode keeps failing after {self._failures - 1} reconnects "
                                              f"(protective stop? check the pendant)")
                self._recover("forceMode returned False")
        elif self._mode_ack == "force":
            self._call_c("forceModeStop")
        self._mode_ack = mode
        with self._lock:                         # the stored a[6] is consumed by a grip/release (SuctionLogic)
            action = self.suction_logic.tick(None, grip_status(state.obj_status, state.pressure_kpa), time.monotonic())
        if action is not None:
            self._gripper_q.put(action)

    def _gripper_loop(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    action = self._gripper_q.get(timeout=0.02)
                except queue.Empty:
                    action = None
                if self.gripper is None:
                    continue
                if action is not None:
                    if self.dry_run:
                        self.log(f"[dry-run] gripper: would {action}")
                    else:
                        (self.gripper.grip if action == "grip" else self.gripper.release)()
                p, obj = self.gripper.read()
                with self._lock:
                    self._pressure, self._obj = p, obj
        except BaseException as e:
            if self._error is None:
                self._error = e
            self._stop.set()
        finally:
            self._release_quietly()

    def _release_quietly(self) -> None:
        if self.gripper is not None and not self.dry_run:
            try:
                self.gripper.release()
            except Exception as e:
                self.log(f"[real] could not release the suction: {e}")

    def _stop_robot(self) -> None:
        with self._lock:
            if self._robot_stopped or self._rtde_c is None:
                return
            self._robot_stopped = True
        for name in ("forceModeStop", "speedStop"):
            try:
                getattr(self._rtde_c, name)()
            except Exception as e:
                self.log(f"[real] {name} failed during stop: {e}")

    def _move_to_reset_pose(self) -> None:
        """Move up to safe_z (voxel-serl.md §2 "Reset"), then moveJ (reset_q) / moveL to the box's reset pose.
        The lift is a speedL straight up, or, when the elbow Q[2] < SPEEDJ_BELOW_Q2 (arm near stretched, where
        speedL would run into the singularity), a speedJ whose joint speeds are recomputed every control tick from
        the current joints (ur5e_lift_qd). Either command is re-sent every tick until the TCP z >= safe_z, within
        motion_timeout_s; speedStop always follows."""
        cfg, c = self.cfg, self._rtde_c
        if not cfg.reset_poses:
            raise ValueError("RealConfig.reset_poses is empty: cannot move to a reset pose")
        self._wait_ticks(2)                      # a state (pose, joints) read after this call began
        if self._state.pos[2] < cfg.safe_z:
            use_speedj = self._q[2] < SPEEDJ_BELOW_Q2
            deadline = time.monotonic() + cfg.motion_timeout_s
            try:
                while self._state.pos[2] < cfg.safe_z:
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"reset: TCP did not reach z = {cfg.safe_z} m within {cfg.motion_timeout_s:g} s "
                                           f"({'speedJ' if use_speedj else 'speedL'} lift)")
                    if use_speedj:
                        qd = ur5e_lift_qd(self._q, cfg.up_speed, cfg.up_max_joint_speed)
                        ok = c.speedJ(qd.tolist(), cfg.up_joint_acc)
                    else:
                        ok = c.speedL([0.0, 0.0, cfg.up_speed, 0.0, 0.0, 0.0], cfg.up_acc)
                    if ok is False:
                        raise RuntimeError(f"reset: the robot refused the {'speedJ' if use_speedj else 'speedL'} "
                                           f"lift (protective stop?)")
                    self._wait_ticks(1)
            finally:
                c.speedStop()
        if cfg.reset_q:
            ok = c.moveJ(list(cfg.reset_q[self._box]), cfg.movej_speed, cfg.movej_acc)
        else:
            ok = c.moveL(list(cfg.reset_poses[self._box]), cfg.movel_speed, cfg.movel_acc)
        if ok is False:
            raise RuntimeError(f"reset: the move to reset pose {self._box} was refused by the robot "
                               f"(protective stop? unreachable pose?)")


# ---------------------------------------------------------------------------------------------------------------------
# CLI (a hardware tool): check | calibrate | dry-run
# ---------------------------------------------------------------------------------------------------------------------
def _cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="real_robot.py", description="Real UR5e + EPick + D405 hardware tool")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, helptext in (("check", "reachability + one read-back of arm, gripper and cameras (no motion)"),
                           ("dry-run", "connect, hold the current pose virtually and print the wrenches (no motion)"),
                           ("calibrate", "ICP fine-calibration of the two camera extrinsics")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--robot-ip", default=None)
        p.add_argument("--config", default=None, help="RealConfig JSON")
        p.add_argument("--camera-serials", nargs="*", default=None)
        p.add_argument("--gripper", choices=("urcap", "modbus", "none"), default=None)
        p.add_argument("--gripper-port", default=None)
        p.add_argument("--env-kw", default="", help="the JSON object given to train/evaluate/teleop --env-kw "
                       "(backend kwargs and RealConfig fields; the flags above override it, env-only keys are ignored)")
        if name == "dry-run":
            p.add_argument("--seconds", type=float, default=5.0)
        if name == "calibrate":
            p.add_argument("--out", required=True, help="file to write (.npy or .json)")
            p.add_argument("--samples", type=int, default=20)
    a = ap.parse_args(argv)
    try:
        kw = _cli_backend_kwargs(a)
        if a.cmd == "calibrate":
            cfg = make_config(kw.pop("config", None), **kw)
            cams = RealSenseCameras(cfg.camera_serials, cfg, need_rgb=False, need_points=True)
            try:
                def sample():
                    return [deproject(f["filtered"], *f["intrinsics"]) for f in cams.raw()]
                calibrate(sample, a.out, samples=a.samples,
                          between=lambda i: (print(f"move the object / arm a little ({i})"), time.sleep(1.0)))
            finally:
                cams.close()
            return 0
        with RealBackend(**kw, dry_run=True,
                         obs=("state", "rgb", "depth", "voxel") if a.cmd == "check" else ("state",)) as b:
            s = b.state()
            print(f"robot {b.cfg.robot_ip}: TCP pose {np.round(pos_quat_to_ur_pose(s.pos, s.quat), 4).tolist()}, "
                  f"force {np.round(s.force, 2).tolist()} N, gripper {s.pressure_kpa:+.0f} kPa, OBJ {s.obj_status}")
            if a.cmd == "check":
                if hasattr(b._rtde_r, "getActualQ"):
                    print(f"joints (for reset_q) {np.round(b._rtde_r.getActualQ(), 4).tolist()}")
                if b.cameras is not None:
                    f = b.frames(True, True, True)
                    print(f"cameras {b.cfg.camera_serials}: rgb {f['rgb'].shape}, valid depth "
                          f"{[(d > 0).mean().round(3) for d in f['depth_m']]}, points {[len(p) for p in f['points']]}")
                print("check OK")
            else:
                b._set_mode("force")
                b.advance(int(a.seconds * b.cfg.hz))
        return 0
    except (HardwareUnavailable, ImportError, ValueError, FileNotFoundError, TimeoutError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def _cli_backend_kwargs(a: argparse.Namespace) -> dict:
    """--env-kw (parsed like train/evaluate's, env.parse_env_kw) minus the BoxPickEnv-only keys and the ones the CLI
    sets itself (dry_run, obs), with the explicit flags on top."""
    import inspect
    import env                                   # lazily: the one --env-kw parser; env imports this module lazily too
    kw = env.parse_env_kw(a.env_kw)
    env_only = set(inspect.signature(env.BoxPickEnv.__init__).parameters) - {"self", "kw"}
    kw = {k: v for k, v in kw.items() if k not in env_only | {"dry_run", "obs"}}
    for name in ("robot_ip", "camera_serials", "gripper", "gripper_port", "config"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    return kw


if __name__ == "__main__":
    sys.exit(_cli())
