"""hardware.py — the real robot's device drivers: UR5e RTDE connection, Robotiq EPick gripper, two RealSense D405s.

Owns: `HardwareConfig` (where the devices are and how they are driven; real_robot.RealConfig adds the backend's
fields on top), the fail-fast TCP probe (`probe_tcp`) and the ur_rtde factory (`default_rtde_factory`), the EPick
register layout (`epick_pack_*` / `epick_unpack_*`), its two transports (`UrcapTransport`: ASCII over the URCap socket;
`ModbusTransport`: Modbus RTU) and the driver `Gripper` over either (`make_gripper`), the D405 capture and image
resizing to 128x128 (`RealSenseCameras`, `depth_to_128`, `rgb_to_128`), the camera -> fused-frame extrinsics and their
file I/O (`nominal_extrinsics`, `save_calibration`, `load_calibration`) and
the UR5e's kinematics from its DH table (`ur5e_frames`, `ur5e_jacobian`, `ur5e_lift_qd`: the reset's lift;
`tcp_from_q`, `pose_error`), the UR safety modes and the pre-flight checks of the mount (`preflight`: TCP offset,
payload, force at rest). The cameras open only modes the device lists, with auto-exposure on, and drop (and count)
frames older than frame_max_age_s. The ICP and hand-eye calibration are calibration.py's.
It does not own the control loop, the safety box or the reset motion (real_robot.py), nor observation building
(env.py). Hardware libraries (ur_rtde, pyrealsense2, pymodbus, pyserial, open3d) are imported lazily, only when a
driver is built; install them with `pip install -r requirements-real.txt`. Nothing here moves the arm.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import socket
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import deproject
from files import atomic_write, atomic_write_text

RTDE_PORT = 30004            # UR RTDE interface (ur_rtde receive + control)
SCRIPT_PORT = 30003          # UR real-time/script interface, used by RTDEControlInterface to upload its script
URCAP_PORT = 63352           # Robotiq URCap gripper socket (voxel-serl.md §4)
URCAP_SETTLE_S = 0.005       # s: after `NAME 5` with no terminator, wait this long for more digits (`NAME 50`)
ATMOSPHERE_KPA = 100.0       # EPick pressure bytes are absolute kPa, 100 = atmosphere (sim.md §6)
RGB_CROP = (124, 604)        # columns of the 640x480 image kept -> 480x480 (voxel-serl.md §5)
REFERENCE_SERIALS = ("218622277164", "218622279756")  # the paper's two wrist D405s (voxel-serl.md §5)


class HardwareUnavailable(ConnectionError):
    """A device (robot, gripper, camera) could not be reached; the message names it."""


# ---------------------------------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class HardwareConfig:
    """The drivers' settings; defaults are the reference's `UR5CameraConfigFinal` values where it has them.
    real_robot.RealConfig extends it with the backend's fields (reset poses, safety box, force mode, reset motion)."""
    robot_ip: str = ""
    camera_serials: tuple = REFERENCE_SERIALS  # D405 serials, camera 1 first (it gives the rgb)
    gripper: str = "urcap"                     # "urcap" | "modbus" | "none"
    gripper_port: str = ""                     # urcap: port or "host:port", "" = 63352 on robot_ip;
                                               #   modbus: "/dev/ttyUSB0" (the default) or "tcp:HOST:PORT"
    calibration: str = ""                      # fusion extrinsics file; "" = nominal geometry below
    connect_timeout_s: float = 2.0             # TCP probe timeout per address
    # gripper (sim.md §6, voxel-serl.md §4)
    grip_max_kpa_abs: int = 50                 # vacuum request, absolute kPa (URCap "POS 50")
    grip_min_kpa_abs: int = 90                 # min vacuum (advanced mode only), absolute kPa (= -10 kPa)
    grip_timeout_s: float = 2.0                # EPick grip timeout byte, 0.1 s units
    gripper_timeout_s: float = 1.0             # one request/answer round trip
    modbus_baudrate: int = 115200              # bit/s (EPick RS-485 default)
    modbus_device_id: int = 9                  # EPick Modbus slave id (default)
    # cameras (voxel-serl.md §5, sim.md §4a)
    width: int = 640                           # px, depth and colour streams
    height: int = 480                          # px
    fps: int = 15                              # Hz
    decimation: int = 2                        # point-cloud depth: decimation filter factor
    depth_min_m: float = 0.0                   # point-cloud depth: threshold filter range (m)
    depth_max_m: float = 0.25
    temporal: tuple = (0.53, 24.0, 2)          # point-cloud depth: temporal filter alpha, delta, persistence
    camera_timeout_s: float = 5.0              # no (fresh) frame for this long -> the camera has stopped
    frame_max_age_s: float = 0.2               # s: older frames are dropped and counted, never observed: two control
                                               #   periods of the 10 Hz policy (backend.HZ)
    auto_exposure: bool = True                 # the reference streams with auto-exposure on (voxel-serl.md §5)
    fusion_angle_deg: float = 31.0             # nominal extrinsics (nominal_extrinsics); paper time; HEAD 30.5
    fusion_x_distance: float = 0.205           # m; HEAD 0.185
    fusion_y_distance: float = 0.0             # m; HEAD -0.01
    # fused camera frame -> TOOL frame (cup lip, +z approach): the cup lip's z in the fused frame. 0.085 m matches the
    # sim mount (env.FUSED_Z_IN_TOOL = -0.085), so env.voxelize's tool-frame box is the reference's fused-frame box
    # z 0.075..0.155 m; measure it on your mount (the voxel box must start just past the lip).
    cup_lip_z_in_fused_m: float = 0.085
    # the mount as the pendant must have it (refused otherwise): TCP = flange -> cup lip [x, y, z, rx, ry, rz] (m,
    # rotation vector), the payload (gripper + cameras + cables) and its centre of gravity in the flange frame (m)
    tcp_offset: tuple = ()                     # () = not stated: the arm is not driven (check says what the robot has)
    payload_mass_kg: float = -1.0              # < 0 = not stated: the arm is not driven
    payload_cog_m: tuple = (0.0, 0.0, 0.0)
    tcp_tolerance_mm: float = 1.0              # getTCPOffset() vs tcp_offset: refuse beyond these
    tcp_tolerance_deg: float = 1.0
    force_at_rest_max_n: float = 5.0           # `check` fails above this |F| at rest (payload set, before zeroing)

    @classmethod
    def from_json(cls, path: str) -> "HardwareConfig":
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: real-robot config file not found")
        try:
            data = json.load(open(path))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object of {cls.__name__} fields")
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data: dict, where: str = "", base: "HardwareConfig | None" = None) -> "HardwareConfig":
        """This class's fields (real_robot.RealConfig's too) from a dict (JSON values: lists become tuples where the
        field is a tuple) on top of `base` (default: the defaults); unknown keys and invalid values -> one ValueError
        naming `where` (default: the class name)."""
        where = where or cls.__name__
        names = {f.name for f in dataclasses.fields(cls)}
        for k in data:
            if k not in names:
                raise ValueError(f"{where}: unknown key {k!r} ({cls.__name__} fields: {', '.join(sorted(names))})")
        values = {k: (tuple(v) if isinstance(getattr(cls, k, None), tuple) and isinstance(v, list) else v)
                  for k, v in data.items()}
        cfg = dataclasses.replace(base or cls(), **values)
        cfg.validate(where)
        return cfg

    def to_json(self, path: str) -> None:
        atomic_write_text(path, json.dumps(dataclasses.asdict(self), indent=2))

    def validate(self, where: str = "HardwareConfig") -> None:
        """The drivers' checks; one ValueError naming `where`."""
        if self.gripper not in ("urcap", "modbus", "none"):
            raise ValueError(f"{where}: gripper must be 'urcap', 'modbus' or 'none', got {self.gripper!r}")
        if isinstance(self.camera_serials, str) or not all(isinstance(c, (str, int)) for c in self.camera_serials):
            raise ValueError(f"{where}: camera_serials must be a list of serial strings (camera 1 first), "
                             f"got {self.camera_serials!r}")
        if self.tcp_offset and (len(self.tcp_offset) != 6 or not np.all(np.isfinite(self.tcp_offset))):
            raise ValueError(f"{where}: tcp_offset must be 6 finite numbers [x, y, z, rx, ry, rz], got "
                             f"{self.tcp_offset!r}")
        if len(self.payload_cog_m) != 3 or not np.all(np.isfinite(self.payload_cog_m)):
            raise ValueError(f"{where}: payload_cog_m must be 3 finite numbers (m), got {self.payload_cog_m!r}")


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


# UR safety modes (RTDEReceiveInterface.getSafetyMode(); UR's RTDE guide): 1 normal and 2 reduced let the arm move,
# these stop it (the control script stops; it needs the pendant, then a fresh start, never an automatic re-upload)
SAFETY_STOPS = {3: "protective stop", 5: "safeguard stop", 6: "system emergency stop", 7: "robot emergency stop",
                8: "safety violation", 9: "safety fault", 12: "automatic-mode safeguard stop",
                13: "three-position enabling stop"}


def print_check_table(rows: list[tuple[str, bool, str]]) -> int:
    """`real_robot.py check`'s table: one row per check (name, pass / FAIL, detail), then a verdict naming every failed
    check. -> the exit status: 0 when every row passes, else 1."""
    width = max(len(r[0]) for r in rows)
    print(f"{'check':<{width}}  result  detail")
    for name, ok, detail in rows:
        print(f"{name:<{width}}  {'pass' if ok else 'FAIL':<6}  {detail}")
    failed = [name for name, ok, _ in rows if not ok]
    print("check OK" if not failed else f"check FAILED: {', '.join(failed)}")
    return 1 if failed else 0


def preflight(c, r, cfg: HardwareConfig) -> list[tuple[str, bool, str]]:
    """Before anything moves: safety and robot mode, the TCP (getTCPOffset vs tcp_offset), the payload
    (setPayload from the config, read back), the force at rest with that payload (before zeroFtSensor), the
    -> [(name, passed, detail)]; c, r: ur_rtde's control and receive interfaces. real_robot.RealBackend adds the
    watchdog's row and refuses to run on a wrong TCP, payload or watchdog."""
    rows = []
    mode = int(r.getSafetyMode())
    what = SAFETY_STOPS.get(mode, {1: "normal", 2: "reduced"}.get(mode, "not normal"))
    rows.append(("safety mode", mode in (1, 2), f"{mode} ({what})"))
    rmode = int(r.getRobotMode())
    what = "running" if rmode == 7 else "not running: power on and release the brakes"
    rows.append(("robot mode", rmode == 7, f"{rmode} ({what})"))
    tcp = [float(v) for v in c.getTCPOffset()]
    if not cfg.tcp_offset:
        rows.append(("TCP offset", False, f"tcp_offset is not stated in the config; the robot's is "
                                          f"{np.round(tcp, 4).tolist()} (set the pendant's TCP to the cup lip, "
                                          f"then state it as tcp_offset)"))
    else:
        d_mm, d_deg = pose_error(tcp, cfg.tcp_offset)
        ok = d_mm <= cfg.tcp_tolerance_mm and d_deg <= cfg.tcp_tolerance_deg
        fix = "" if ok else "; set the pendant's TCP to the cup lip or fix tcp_offset"
        rows.append(("TCP offset", ok, f"robot {np.round(tcp, 4).tolist()} vs config {list(cfg.tcp_offset)}: "
                                       f"{d_mm:.2f} mm, {d_deg:.2f} deg (limit {cfg.tcp_tolerance_mm:g} mm, "
                                       f"{cfg.tcp_tolerance_deg:g} deg){fix}"))
    if cfg.payload_mass_kg < 0:
        rows.append(("payload", False, f"payload_mass_kg is not stated in the config (the robot has "
                                       f"{r.getPayload():.3f} kg); weigh gripper + cameras + cables"))
    else:
        ok = c.setPayload(float(cfg.payload_mass_kg), [float(v) for v in cfg.payload_cog_m]) is not False
        m, cog = float(r.getPayload()), np.asarray(r.getPayloadCog(), float)
        ok = ok and abs(m - cfg.payload_mass_kg) < 1e-3 and np.allclose(cog, cfg.payload_cog_m, atol=1e-4)
        rows.append(("payload", ok, f"setPayload({cfg.payload_mass_kg:g} kg, cog {list(cfg.payload_cog_m)} m); "
                                    f"the robot reads back {m:.3f} kg, cog {np.round(cog, 4).tolist()}"))
    f = np.asarray(r.getActualTCPForce(), float)
    fn = float(np.linalg.norm(f[:3]))
    rows.append(("force at rest", fn <= cfg.force_at_rest_max_n,
                 f"|F| {fn:.1f} N (limit {cfg.force_at_rest_max_n:g} N; more: wrong payload or TCP, or touching)"))
    return rows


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


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] -> (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = R.from_rotvec(np.asarray(pose[3:6], float)).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def tcp_from_q(q: Sequence[float], tcp_offset: Sequence[float]) -> list[float]:
    """The TCP pose [x, y, z, rx, ry, rz] at joints q: UR5e forward kinematics (ur5e_frames) to the flange,
    then the TCP offset."""
    T = ur5e_frames(q)[-1] @ pose_to_matrix(tcp_offset)
    return [*T[:3, 3], *R.from_matrix(T[:3, :3]).as_rotvec()]


def pose_error(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """(mm, deg) between two UR poses: position distance, rotation angle of a^-1 b."""
    d = np.linalg.norm(np.asarray(a[:3], float) - np.asarray(b[:3], float)) * 1e3
    ang = (R.from_rotvec(np.asarray(a[3:6], float)).inv() * R.from_rotvec(np.asarray(b[3:6], float))).magnitude()
    return float(d), float(np.degrees(ang))


def ur_pose_to_pos_quat(pose: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """UR TCP pose [x, y, z, rx, ry, rz] (rotation vector) -> (pos (3,), quat (4,) xyzw)."""
    pose = np.asarray(pose, dtype=float)
    return pose[:3].copy(), R.from_rotvec(pose[3:6]).as_quat()


def pos_quat_to_ur_pose(pos, quat) -> list[float]:
    """(pos (3,), quat (4,) xyzw) -> UR TCP pose [x, y, z, rx, ry, rz] (rotation vector)."""
    return [*map(float, pos), *map(float, R.from_quat(quat).as_rotvec())]


def reset_q_mismatch(reset_q, reset_poses, tcp_offset, tol_mm: float, tol_deg: float) -> str | None:
    """Each reset_q entry's TCP by forward kinematics (tcp_from_q) against its reset_poses entry: what is wrong, in one
    line, or None when every pair agrees within tol_mm / tol_deg."""
    if not tcp_offset:
        return "reset_q is given but tcp_offset is not: it is needed to check reset_q against reset_poses (forward " \
               "kinematics)"
    for i, (q, pose) in enumerate(zip(reset_q, reset_poses)):
        d_mm, d_deg = pose_error(tcp_from_q(q, tcp_offset), pose)
        if d_mm > tol_mm or d_deg > tol_deg:
            return (f"reset_q[{i}] puts the TCP {d_mm:.1f} mm / {d_deg:.1f} deg from reset_poses[{i}] (UR5e forward "
                    f"kinematics; limit {tol_mm:g} mm / {tol_deg:g} deg): read both at the same pose with `check`")
    return None


# ---------------------------------------------------------------------------------------------------------------------
# Gripper: Robotiq EPick, one driver over two transports
# ---------------------------------------------------------------------------------------------------------------------
# Action request fields (Modbus output registers from 0x03E8, written with FC16, sim.md §6): byte 0 = rACT bit0 |
# rMOD bits1-2 | rGTO bit3 | rATR bit4; bytes 1-2 reserved; byte 3 = max vacuum request (abs kPa; URCap "POS");
# byte 4 = grip timeout (0.1 s; URCap "SPE"); byte 5 = min vacuum (abs kPa; URCap "FOR"). Status (from 0x07D0, read
# with FC03 = read holding registers, as Robotiq's manual and the public drivers do; not FC04): byte 0 = gACT |
# gMOD<<1 | gGTO<<3 | gSTA<<4 | gOBJ<<6; byte 1 = gVAS (bits 0-1); byte 2 = gFLT (bits 0-3); byte 3 = gPR; byte 4 = gPO.
EPICK_OUT_ADDR = 0x03E8      # first action request (output) register (sim.md §6)
EPICK_IN_ADDR = 0x07D0       # first gripper status register, read with FC03 (sim.md §6)


def epick_pack_request(f: dict) -> list[int]:
    """Action fields {ACT, MOD, GTO, ATR, POS, SPE, FOR} -> the three 16-bit output registers (big-endian bytes)."""
    b0 = (f.get("ACT", 0) & 1) | ((f.get("MOD", 0) & 3) << 1) | ((f.get("GTO", 0) & 1) << 3) \
        | ((f.get("ATR", 0) & 1) << 4)
    return [b0 << 8, f.get("POS", 0) & 0xFF, ((f.get("SPE", 0) & 0xFF) << 8) | (f.get("FOR", 0) & 0xFF)]


def epick_unpack_request(regs: Sequence[int]) -> dict:
    """The three output registers -> the action fields (the inverse of epick_pack_request)."""
    b0 = regs[0] >> 8
    return {"ACT": b0 & 1, "MOD": (b0 >> 1) & 3, "GTO": (b0 >> 3) & 1, "ATR": (b0 >> 4) & 1,
            "POS": regs[1] & 0xFF, "SPE": regs[2] >> 8, "FOR": regs[2] & 0xFF}


def epick_pack_status(s: dict) -> list[int]:
    """Status fields -> the three input registers (the inverse of epick_unpack_status; the tests' fake EPick)."""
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
    """ASCII SET/GET over the Robotiq URCap socket (robot_ip:63352): `SET ACT 1 ATR 1` -> `ack`,
    `GET POS` -> `POS 50`."""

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

    def _drain(self) -> None:
        """Drop bytes a previous request left (a late answer after a timeout), so each answer meets its request."""
        self._buf = b""
        self.sock.setblocking(False)
        try:
            while self.sock.recv(1024):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        finally:
            self.sock.settimeout(self.timeout_s)

    @staticmethod
    def _complete(buf: bytes, expect: bytes) -> int:
        """Length of a whole answer at the start of buf (0: not yet). The URCap sends no terminator: `ack`, or
        `NAME <int>`; an answer that ends in a newline (other firmware, other servers) is whole at the newline."""
        if b"\n" in buf:
            return buf.index(b"\n") + 1
        if expect == b"ack":
            return 3 if buf.startswith(b"ack") else 0
        m = re.fullmatch(rb"[A-Z]+ -?\d+", buf)
        return len(buf) if m else 0

    def _ask(self, line: str, expect: bytes) -> str:
        """Send one request, read its answer: whole once it parses (a value's digits split over two packets wait
        URCAP_SETTLE_S for the rest), or at a newline."""
        with self._lock:
            try:
                self._drain()
                self.sock.sendall((line + "\n").encode())
                deadline = time.monotonic() + self.timeout_s
                while True:
                    n = self._complete(self._buf, expect)
                    if n and (expect == b"ack" or self._buf.endswith(b"\n") or len(self._buf) >= len(expect) + 4):
                        break                     # ack, a terminated line, or `NAME ddd` (a byte: 3 digits at most)
                    self.sock.settimeout(URCAP_SETTLE_S if n else max(1e-3, deadline - time.monotonic()))
                    try:
                        chunk = self.sock.recv(1024)
                    except socket.timeout:
                        if n:                     # a whole `NAME value` and nothing more followed: done
                            break
                        raise
                    if not chunk:
                        raise ConnectionError(f"gripper URCap socket {self.where} closed the connection")
                    self._buf += chunk
            except socket.timeout:
                got, self._buf = self._buf, b""
                raise TimeoutError(f"gripper at {self.where} did not answer {line!r} within {self.timeout_s:g} s"
                                   + (f" (got {got!r})" if got else "")) from None
            finally:
                self.sock.settimeout(self.timeout_s)
            answer, self._buf = self._buf[:n], self._buf[n:]
            return answer.decode(errors="replace").strip()

    def set(self, **fields: int) -> None:
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in fields.items())
        answer = self._ask(line, b"ack")
        if answer != "ack":
            raise RuntimeError(f"gripper at {self.where} answered {answer!r} to {line!r} (expected 'ack')")

    def get(self, *names: str) -> dict:
        out = {}
        for name in names:
            answer = self._ask(f"GET {name}", name.encode()).split()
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
    to Ethernet converter, and the tests). Holds a shadow of the action fields; every `set` writes all three
    registers."""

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
                rr = self._check(self.client.read_holding_registers(             # FC03, as the manual says
                    EPICK_IN_ADDR, count=3, device_id=self.device_id), "the status read")
            except ModbusException as e:
                raise TimeoutError(f"gripper on {self.where}: status read failed ({e})") from None
        st = epick_unpack_status(rr.registers)
        return {n: st[n] for n in names}

    def close(self) -> None:
        self.client.close()


class Gripper:
    """Robotiq EPick driver over either transport; the same sequences as the reference's URCap driver (§4)."""

    def __init__(self, transport, cfg: HardwareConfig | None = None):
        self.t = transport
        self.cfg = cfg or HardwareConfig()

    def activate(self, timeout_s: float = 5.0) -> None:
        """GTO 0, ACT 0, ACT 1, then wait for STA == 3 (operational)."""
        self.t.set(GTO=0)
        self.t.set(ACT=0)
        self.t.set(ACT=1)
        deadline = time.monotonic() + timeout_s
        while self.t.get("STA")["STA"] != 3:
            if time.monotonic() > deadline:
                raise TimeoutError(f"gripper {getattr(self.t, 'where', '')} did not become active "
                                   f"within {timeout_s:g} s")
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


def make_gripper(cfg: HardwareConfig) -> Gripper | None:
    """The EPick driver `cfg.gripper` names (None for "none"); the URCap socket is probed first (fails in seconds)."""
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
# Cameras: image processing (pure numpy)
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
    """(480, 640, 3) BGR uint8 -> (128, 128, 3) RGB uint8: crop columns 124:604, resize (cv2.resize as the
    reference does; INTER_AREA, the exact pixel-area average at this 3.75x shrink), BGR -> RGB."""
    cv2 = _require("cv2", "opencv-python-headless")
    crop = np.ascontiguousarray(bgr[:, RGB_CROP[0]:RGB_CROP[1]])                # (480, 480, 3)
    small = cv2.resize(crop, (128, 128), interpolation=cv2.INTER_AREA)         # (128, 128, 3)
    return np.ascontiguousarray(small[..., ::-1])


# ---------------------------------------------------------------------------------------------------------------------
# Fusion geometry: camera -> fused-frame extrinsics and their files
# ---------------------------------------------------------------------------------------------------------------------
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
    """(N, 3) points -> (N, 3) float32 points moved by the rigid (4, 4) transform T."""
    return (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def save_calibration(path: str, transforms: np.ndarray) -> None:
    """(2, 4, 4) camera -> fused transforms, atomically, as .npy or .json (by extension)."""
    transforms = np.asarray(transforms, dtype=np.float64)
    if transforms.shape != (2, 4, 4):
        raise ValueError(f"{path}: calibration must be (2, 4, 4) transforms, got {transforms.shape}")
    if path.endswith(".json"):
        atomic_write_text(path, json.dumps({"format": "suction-serl-fusion-v1",
                                            "camera_to_fused": transforms.tolist()}))
    elif path.endswith(".npy"):
        atomic_write(path, lambda f: np.save(f, transforms))
    else:
        raise ValueError(f"{path}: calibration file must end in .npy or .json")


def load_calibration(path: str) -> np.ndarray:
    """The (2, 4, 4) camera -> fused transforms of a file save_calibration wrote; one clear error otherwise."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: calibration file not found "
                                f"(write it with `python real_robot.py calibrate --out {path}`)")
    try:
        T = np.asarray(json.load(open(path))["camera_to_fused"] if path.endswith(".json") else np.load(path), float)
    except (ValueError, KeyError, OSError) as e:
        raise ValueError(f"{path}: not a calibration file ({e})") from None
    if T.shape != (2, 4, 4) or not np.allclose(T[:, 3], [0, 0, 0, 1]) or \
            not np.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-5):
        raise ValueError(f"{path}: expected two rigid 4x4 transforms, got shape {T.shape}")
    return T


# ---------------------------------------------------------------------------------------------------------------------
# Cameras: capture
# ---------------------------------------------------------------------------------------------------------------------
class _Camera:
    """One D405 by serial: a daemon reader thread keeps the latest depth (aligned to colour when colour is on),
    colour, and filtered depth (decimation 2, threshold 0-0.25 m, temporal) for point clouds."""

    def __init__(self, rs, serial: str, cfg: HardwareConfig, color: bool, points: bool):
        self.rs, self.serial, self.cfg, self.color, self.points = rs, serial, cfg, color, points
        self.conf = rs.config()
        self.conf.enable_device(serial)
        sensor = self._check_modes(color)
        if cfg.auto_exposure and sensor.supports(rs.option.enable_auto_exposure):    # as the reference streams
            sensor.set_option(rs.option.enable_auto_exposure, 1.0)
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
        self.stale = 0                          # frames older than frame_max_age_s met by get(): dropped, counted
        self._counted = None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.latest: dict | None = None
        self.error: BaseException | None = None
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"d405-{serial}", daemon=True)
        self.thread.start()

    def _check_modes(self, color: bool):
        """The device's own stream list (get_stream_profiles on its sensors; a D405's colour comes from the same
        stereo module as its depth): a mode it does not list -> one ValueError naming what it has. -> depth sensor."""
        rs, cfg = self.rs, self.cfg
        dev = next(d for d in rs.context().query_devices() if d.get_info(rs.camera_info.serial_number) == self.serial)
        listed = set()
        for sensor in dev.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.is_video_stream_profile():
                    v = p.as_video_stream_profile()
                    listed.add((str(p.stream_type()), str(p.format()), v.width(), v.height(), p.fps()))
        want = [(rs.stream.depth, rs.format.z16)] + ([(rs.stream.color, rs.format.bgr8)] if color else [])
        name = lambda x: str(x).rsplit(".", 1)[-1]          # noqa: E731  (rs.stream.depth prints stream.depth)
        for stream, fmt in want:
            if (str(stream), str(fmt), cfg.width, cfg.height, cfg.fps) in listed:
                continue
            rates: dict = {}
            for s_, f_, w, h, r in listed:
                if (s_, f_) == (str(stream), str(fmt)):
                    rates.setdefault((w, h), set()).add(r)
            modes = ", ".join(f"{w}x{h} at {'/'.join(map(str, sorted(r)))} fps"
                              for (w, h), r in sorted(rates.items(), reverse=True)) or "none"
            raise ValueError(f"camera {self.serial}: {name(stream)} {name(fmt)} {cfg.width}x{cfg.height} at "
                             f"{cfg.fps} fps is not a mode it lists; it has {name(stream)} {name(fmt)}: {modes} "
                             f"(set width, height, fps)")
        return dev.first_depth_sensor()

    def _grab(self) -> dict:
        fs = self.pipe.wait_for_frames(int(self.cfg.camera_timeout_s * 1000))
        # capture time: the frame's own timestamp when it is on the host clock (global / system time), else arrival
        age = 0.0
        if str(fs.get_frame_timestamp_domain()) in (str(self.rs.timestamp_domain.global_time),
                                                     str(self.rs.timestamp_domain.system_time)):
            age = max(0.0, time.time() - fs.get_timestamp() / 1e3)
        out = {"t": time.monotonic() - age}
        if self.points:
            f = fs.get_depth_frame()
            for flt in self.filters:
                f = flt.process(f)
            intr = f.profile.as_video_stream_profile().get_intrinsics()
            out["filtered"] = np.asanyarray(f.get_data()).astype(np.float32) * self.depth_scale
            out["intrinsics"] = (intr.fx, intr.fy, intr.ppx, intr.ppy)
        if self.align is not None:
            fs = self.align.process(fs)
            cf = fs.get_color_frame()
            out["color"] = np.asanyarray(cf.get_data()).copy()
            ci = cf.profile.as_video_stream_profile().get_intrinsics()
            out["color_intrinsics"] = (ci.fx, ci.fy, ci.ppx, ci.ppy, tuple(ci.coeffs))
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

    def get(self, max_age_s: float | None = None) -> dict:
        """The latest frame; with max_age_s, only one captured at most that long ago: an older one is dropped and
        counted (`stale`, once per frame) and the next one awaited, up to camera_timeout_s."""
        deadline = time.monotonic() + self.cfg.camera_timeout_s
        with self._cv:
            while True:
                if self.error is not None:
                    raise self.error
                f = self.latest
                if f is not None and (max_age_s is None or time.monotonic() - f["t"] <= max_age_s):
                    return f
                if f is not None and f is not self._counted:
                    self.stale += 1
                    self._counted = f
                left = deadline - time.monotonic()
                if left <= 0:
                    what = f" ({self.stale} stale frames dropped)" if self.stale else ""
                    raise RuntimeError(f"camera {self.serial}: no fresh frame for {self.cfg.camera_timeout_s:g} s"
                                       + what)
                self._cv.wait(timeout=left)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=self.cfg.camera_timeout_s + 1)
        try:
            self.pipe.stop()
        except Exception:
            pass


class RealSenseCameras:
    """The wrist D405s by serial (camera 1 first: it gives the rgb), their processing and the fusion into the TOOL
    frame. The serials are checked at construction; the streams open then (open_now) or at the first `frames` call,
    with colour only if rgb is needed and the point-cloud filters only if points are (reopened if a later call needs
    more)."""

    def __init__(self, serials: Sequence[str], cfg: HardwareConfig | None = None, rs=None, need_rgb: bool = True,
                 need_points: bool = True, calibration: str | np.ndarray | None = None, open_now: bool = True):
        self.cfg = cfg or HardwareConfig()
        self.rs = rs = rs or _require("pyrealsense2", "pyrealsense2")
        self.serials = [str(s) for s in serials]
        found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        for s in serials:
            if str(s) not in found:
                raise HardwareUnavailable(f"RealSense camera serial {s} not found "
                                          f"(connected: {', '.join(found) or 'none'}); "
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
        self.all_color = False                 # colour on every camera (hand-eye calibration), not only camera 1
        self._stale_before = 0                 # stale frames counted by cameras since closed (reopen)
        if open_now:
            self.open(need_rgb, need_points)

    def open(self, need_rgb: bool, need_points: bool) -> None:
        self.close()
        try:
            for i, s in enumerate(self.serials):
                self.cams.append(_Camera(self.rs, s, self.cfg, color=(i == 0 or self.all_color) and need_rgb,
                                         points=need_points))
        except BaseException:
            self.close()
            raise
        self.has_rgb, self.has_points = bool(need_rgb), bool(need_points)

    @property
    def stale_frames(self) -> int:
        """Frames dropped as older than frame_max_age_s (never observed), all cameras, since construction."""
        return self._stale_before + sum(c.stale for c in self.cams)

    def raw(self, max_age_s: float | None = None) -> list[dict]:
        return [c.get(max_age_s) for c in self.cams]

    def frames(self, need_rgb: bool, need_depth: bool, need_points: bool) -> dict:
        if not self.cams or (need_rgb and not self.has_rgb) or (need_points and not self.has_points):
            self.open(need_rgb or self.has_rgb, need_points or self.has_points)
        latest = self.raw(self.cfg.frame_max_age_s)
        out = {}
        if need_rgb:
            out["rgb"] = rgb_to_128(latest[0]["color"])                                        # (128, 128, 3)
        if need_depth:
            d = [depth_to_128(f["depth"]) for f in latest]
            while len(d) < 2:
                d.append(np.zeros((128, 128), np.float32))
            out["depth_m"] = np.stack(d[:2])                                                    # (2, 128, 128)
        if need_points:
            out["points"] = [transform_points(self.fused_to_tool @ self.camera_to_fused[i],
                                              deproject(f["filtered"], *f["intrinsics"]))
                             for i, f in enumerate(latest)]                                     # [(N_i, 3)] tool frame
        return out

    def close(self) -> None:
        for c in self.cams:
            c.close()
            self._stale_before += c.stale
        self.cams = []
