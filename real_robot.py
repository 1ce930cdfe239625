"""real_robot.py — the real backend: the env's Backend contract on a UR5e with an EPick gripper and two D405s.

Owns: `RealBackend` (the env.py Backend contract on hardware: a 100 Hz control thread sending controller.py's wrench
through ur_rtde forceMode, a gripper thread, the reset motion), `RealConfig` (hardware.HardwareConfig plus per-box
reset poses, safety box, force-mode and reset-motion settings; JSON-loadable) and `make_config`, the safety clipping
(`clip_to_safety_box`), the reset's lift (with hardware.ur5e_lift_qd), and a small hardware CLI
(`python real_robot.py check | dry-run | calibrate`: `check` prints one pass/fail row per pre-flight check). The
device drivers (ur_rtde factory, EPick, RealSense) are hardware.py's, the calibration calibration.py's; the control
law is controller.py's; observation building (depth_to_uint8, voxelize) is env.py's. Hardware libraries (ur_rtde,
pyrealsense2, open3d, pyserial) are imported lazily, only here (`pip install -r requirements-real.txt`).

Constructor (env.py does `RealBackend(**kw)` with the kwargs given to `BoxPickEnv(backend="real", **kw)`):

    RealBackend(robot_ip="192.168.1.10",            # UR controller (RTDE 30004, script 30003; URCap gripper 63352)
                camera_serials=("2186...", "2186..."),  # D405 serials, camera 1 first (rgb); () = no cameras
                gripper="urcap",                    # "urcap" (robot_ip:63352) | "modbus" (RS-485) | "none"
                gripper_port=None,                  # urcap: port or "host:port";
                                                    #   modbus: "/dev/ttyUSB0" or "tcp:HOST:PORT"
                calibration=None,                   # fusion extrinsics file written by `calibrate` (.npy or .json)
                config=None,                        # RealConfig, path to its JSON or a dict (reset poses, limits)
                dry_run=False,                      # connect + read + print wrenches; moves neither arm nor gripper
                obs=None,                           # env obs keys: cameras opened only for rgb/depth/voxel;
                                                    #   None: serials checked now, streams opened at first frames()
                controller_config=None,             # controller.ControllerConfig (defaults = the robot's values)
                **fields)                           # any other RealConfig field (reset_poses=[...], pos_low=...):
                                                    #   a flat --env-kw JSON works as is (docs/REAL_ROBOT.md)

Explicit arguments override the config's fields. Tests inject fakes with the keyword-only `rtde_factory(kind, ip)`,
`realsense` (a pyrealsense2-like module) and `gripper_driver`. Construction without hardware fails within seconds
(a TCP probe of at most `connect_timeout_s` = 2 s per address, before ur_rtde is handed the address) with one
`HardwareUnavailable` error naming the address, serial or port it could not reach; a missing library raises ImportError
naming its pip package.

Safety (all on): targets clipped to the workspace box and the orientation limits (voxel-serl.md §2), non-finite targets
refused and non-finite wrenches never sent, force truncation (controller.py), forceMode failure or RTDE drop -> truncate
+ reconnect, the safety state polled every tick (a protective or emergency stop ends the episode, is said in one line,
and is never followed by an automatic reconnect or script upload), the RTDE watchdog (setWatchdog after each connect,
kicked every tick: the robot stops the arm itself when the control thread stalls), the reset's lift by speedJ from the
UR5e kinematics near the elbow singularity, the pre-flight checks at every start (the pendant's TCP must match
tcp_offset within 1 mm / 1 deg, the payload is set from the config; hardware.preflight), the reset moves in ur_rtde's
asynchronous form, stopped with stopL / stopJ on Ctrl-C, an error or a safety stop, and a clean stop (forceModeStop,
speedStop, suction released, threads joined) on any exception, on Ctrl-C and at exit.
"""
from __future__ import annotations

import argparse
import atexit
import dataclasses
import queue
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import ENV_KWARGS, grip_status, parse_env_kw, pressure_register
from calibration import run_calibrate
from controller import ControllerConfig, ImpedanceController, RobotState, SuctionLogic
from hardware import (
    RTDE_PORT,
    SAFETY_STOPS,
    SCRIPT_PORT,
    SPEEDJ_BELOW_Q2,
    Gripper,
    HardwareConfig,
    HardwareUnavailable,
    RealSenseCameras,
    default_rtde_factory,
    make_gripper,
    pos_quat_to_ur_pose,
    preflight,
    print_check_table,
    probe_tcp,
    reset_q_mismatch,
    ur5e_lift_qd,
    ur_pose_to_pos_quat,
)

TASK_FRAME = [0.0] * 6       # forceMode task frame = robot base (voxel-serl.md §4)
SELECTION = [1] * 6          # all axes compliant (voxel-serl.md §4)
FORCE_MODE_TYPE = 2          # forceMode type 2: force frame not transformed (voxel-serl.md §4)
OBJ_NONE = 3                 # EPick gOBJ 3: no object (0 regulating, 1 / 2 object at min / max vacuum; sim.md §6)
free_air_vacuum = lambda obj, kpa: obj in (0, OBJ_NONE) and pressure_register(kpa) > 0  # no object, a seal in the state
# the backend's own timings (our choices)
RELEASE_WAIT_S = 1.0         # s, the reset waits at most this for the box to drop (read-back OBJ_NONE)
FT_ZERO_SETTLE_S = 0.05      # s, pause after zeroFtSensor
SETTLE_MIN_S = 0.2           # s, the move to the start pose runs at least this long before |v| is checked
STALL_SLACK, STALL_MARGIN_S = 4.0, 2.0   # a wait for n ticks fails after STALL_SLACK x their time + STALL_MARGIN_S s
OVERRUN_RESET_TICKS = 4      # a control tick this many periods late (40 ms at 100 Hz) re-anchors the clock
RECONNECT_PAUSE_S = 0.5      # s, between RTDE reconnect attempts
JOIN_TIMEOUT_S = 5.0         # s, per thread at close
DRY_RUN_LOG_HZ = 10          # Hz, the dry run's wrench prints
CHECK_READS, CHECK_READ_S = 20, 0.05   # `check` samples the gripper read-back 20 times over 1 s (a wander, too)

# ---------------------------------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class RealConfig(HardwareConfig):
    """Everything the real setup needs: the drivers' settings (hardware.HardwareConfig: addresses, gripper, cameras)
    and the backend's below; defaults are the reference's `UR5CameraConfigFinal` values where it has them."""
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
    hz: float = 100.0                          # Hz, control rate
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
    settle_timeout_s: float = 5.0              # s, then the episode starts anyway (logged)
    motion_timeout_s: float = 10.0             # s, the lift to safe_z must end within this
    reconnect_attempts: int = 3                # RTDE reconnects before giving up
    # RTDE watchdog (ur_rtde setWatchdog): the control script stops the arm on its own when the control thread's
    # kicks (one per tick) arrive less often than this, e.g. Python stalled while force mode was pushing
    watchdog_min_hz: float = 10.0              # Hz (ur_rtde's default); 10 Hz = stop after 100 ms without a kick
    reset_q_tolerance_mm: float = 5.0          # reset_q's forward kinematics vs reset_poses: refuse beyond these
    reset_q_tolerance_deg: float = 2.0
    reset_move_timeout_s: float = 30.0         # s, the asynchronous moveJ / moveL to the reset pose must end within
    stopl_acc: float = 10.0                    # m/s^2, stopL deceleration when a reset move is interrupted (ur_rtde's)
    stopj_acc: float = 2.0                     # rad/s^2, stopJ deceleration (ur_rtde's default)

    def validate(self, where: str = "RealConfig") -> None:
        """The backend's checks, then the drivers' (HardwareConfig.validate); one ValueError naming `where`."""
        for name, poses, n in (("reset_poses", self.reset_poses, 6), ("reset_q", self.reset_q, 6)):
            for i, p in enumerate(poses):
                if len(p) != n or not np.all(np.isfinite(p)):
                    raise ValueError(f"{where}: {name}[{i}] must be {n} finite numbers, got {p!r}")
        for name, entries in (("reset_q", self.reset_q), ("box_names", self.box_names)):
            if entries and len(entries) != len(self.reset_poses):
                raise ValueError(f"{where}: {name} has {len(entries)} entries but reset_poses has "
                                 f"{len(self.reset_poses)}")
        low, high = np.asarray(self.pos_low, float), np.asarray(self.pos_high, float)
        if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
            raise ValueError(f"{where}: pos_low {self.pos_low} must be below pos_high {self.pos_high} (3 values each)")
        for i, p in enumerate(self.reset_poses):
            if np.any(np.asarray(p[:3]) < low) or np.any(np.asarray(p[:3]) > high):
                raise ValueError(f"{where}: reset_poses[{i}] position {p[:3]} is outside the safety box {low}..{high}")
        if self.reset_q and (bad := reset_q_mismatch(self.reset_q, self.reset_poses, self.tcp_offset,
                                                     self.reset_q_tolerance_mm, self.reset_q_tolerance_deg)):
            raise ValueError(f"{where}: {bad}")
        super().validate(where)
        if not 0 < self.watchdog_min_hz < self.hz:
            raise ValueError(f"{where}: watchdog_min_hz must be above 0 and below hz = {self.hz:g} (one kick per "
                             f"control tick), got {self.watchdog_min_hz}")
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
    if unknown := sorted(set(fields) - names):
        raise ValueError(f"real backend: unknown keyword(s) {unknown}; give RealBackend's own (config, dry_run, obs, "
                         f"controller_config) or RealConfig fields ({', '.join(sorted(names))})")
    return RealConfig.from_dict(fields, "real backend kwargs", base=base)


# ---------------------------------------------------------------------------------------------------------------------
# The safety box
# ---------------------------------------------------------------------------------------------------------------------
def clip_to_safety_box(pos, quat, reset_quat, cfg: RealConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clip a target into the workspace box (absolute base frame) and the orientation limits relative to the reset
    orientation: mrp(R_target * R_reset^-1) clipped per axis (voxel-serl.md §2 `clip_safety_box`)."""
    pos = np.clip(np.asarray(pos, float), cfg.pos_low, cfg.pos_high)
    r_reset = R.from_quat(reset_quat)
    mrp = (R.from_quat(quat) * r_reset.inv()).as_mrp()
    lim = np.asarray(cfg.rot_limit_mrp, float)
    quat = (R.from_mrp(np.clip(mrp, -lim, lim)) * r_reset).as_quat()
    return pos, quat


# ---------------------------------------------------------------------------------------------------------------------
# The backend
# ---------------------------------------------------------------------------------------------------------------------
class RealBackend:
    """env.py's Backend on the UR5e (see the module docstring for the constructor and its kwargs)."""
    preflight_refuses = True    # a wrong TCP or payload ends the construction; only `check` (_CheckBackend) goes on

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
        self._rtde_r = self._rtde_c = self._prev_sigint = None
        self.gripper: Gripper | None = None
        self.cameras: RealSenseCameras | None = None
        self._closed, self._robot_stopped = False, False
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._tick_cv = threading.Condition()
        self._ticks = self._last_goal = 0
        self._error: BaseException | None = None
        self.reconnects, self.step_overruns, self.tick_overruns, self._failures = 0, 0, 0, 0
        self.safety_stop = ""                    # set once by the control thread: what stopped the arm (one line)
        self.checks: list[tuple[str, bool, str]] = []   # the pre-flight rows (name, passed, detail); `check` prints
        self._moving: str | None = None          # "moveL" / "moveJ" while an asynchronous reset move runs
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
                self.checks = self._preflight()
                for name, ok, detail in self.checks:
                    if not ok and name == "watchdog":
                        raise HardwareUnavailable(detail)
                    if not ok and name in ("TCP offset", "payload") and self.preflight_refuses:
                        raise ValueError(f"robot {cfg.robot_ip}: {name}: {detail}")
                self._rtde_c.zeroFtSensor()         # after the force-at-rest reading (it would zero it)
            self.ctrl = ImpedanceController(controller_config or ControllerConfig())
            self.suction_logic = SuctionLogic()
            self._f_lp, self._tau_lp, self._raw_ft = np.zeros(3), np.zeros(3), np.zeros(6)
            self._pressure, self._obj = 0.0, OBJ_NONE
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
        if self.safety_stop:
            err = HardwareUnavailable(f"{self.safety_stop}; not resetting: clear it on the pendant, then start again "
                                      f"(the control script is not re-uploaded automatically)")
            self.close()
            raise err
        try:
            pos = np.clip(np.asarray(pos, float), self.cfg.pos_low, self.cfg.pos_high)
            quat = np.asarray(quat, float) / np.linalg.norm(quat)
            self._set_mode("idle")               # the control thread stops sending force mode ...
            self._call_c("forceModeStop")        # ... and force mode is off whatever it was before
            with self._lock:
                self.suction_logic.reset()
            self._gripper_q.put("release")
            t_rel = time.monotonic() + RELEASE_WAIT_S    # let the box go before moving up
            while not self.dry_run and self.gripper is not None and self._obj != OBJ_NONE and time.monotonic() < t_rel:
                self._wait_ticks(1)
            if self.dry_run:
                self.log(f"[dry-run] reset: would move up to z >= {self.cfg.safe_z} m, to reset pose {self._box}, "
                         f"then to {np.round(pos, 4).tolist()}")
            else:
                self._move_to_reset_pose()
            self._call_c("forceModeSetDamping", self.cfg.forcemode_damping)
            self._call_c("zeroFtSensor")
            time.sleep(FT_ZERO_SETTLE_S)
            with self._lock:
                self._f_lp[:], self._tau_lp[:] = 0.0, 0.0
                self._reset_quat = quat.copy()
                self.ctrl.reset(self._state)
                self.target = (pos.copy(), quat.copy())
                self.ctrl.set_target(pos, quat)
                self._truncated = False
            self._set_mode("force")
            t_end = time.monotonic() + self.cfg.settle_timeout_s
            self._wait_ticks(int(SETTLE_MIN_S * self.cfg.hz))
            while np.linalg.norm(self._state.lin_vel) >= self.cfg.settle_vel and time.monotonic() < t_end:
                self._wait_ticks(1)
            if time.monotonic() >= t_end:
                self.log(f"[real] reset: still moving at {np.linalg.norm(self._state.lin_vel):.3f} m/s after "
                         f"{self.cfg.settle_timeout_s:g} s; starting anyway")
            with self._lock:                   # the approach to the start pose does not count against the episode
                self._truncated, self.ctrl.truncated = False, False
                p_kpa, obj = self._pressure, self._obj
            if free_air_vacuum(obj, p_kpa):    # `check`'s gripper row, at every reset (no gripper: 0 kPa, OBJ_NONE)
                self.log(f"[real] reset: no object, yet the vacuum read-back is {p_kpa:+.1f} kPa and registers vacuum "
                         f"(the policy sees a seal in free air): pump on, cup blocked, offset or a wander")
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
        passes). True when the episode is truncated (force, forceMode failure, RTDE drop, a safety stop)."""
        self._check()
        with self._tick_cv:
            goal = self._last_goal + int(n_ticks)
            if goal <= self._ticks:
                self.step_overruns += 1
                self.log(f"[real] step overran by {(self._ticks + 1 - goal) * 1e3 / self.cfg.hz:.0f} ms")
                goal = self._ticks + 1
            self._last_goal = goal
        self._wait_until(goal)
        return bool(self._truncated or self.safety_stop)

    def _wait_until(self, goal: int) -> None:
        """Block until the control thread has run tick `goal` (closes the backend on any error or Ctrl-C)."""
        try:
            with self._tick_cv:
                deadline = time.monotonic() + STALL_SLACK * max(goal - self._ticks, 0) / self.cfg.hz + STALL_MARGIN_S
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
        info = {"seal": seal, "seal_fail": "", "grasped": seal}  # the cause of a failed seal is not observable here
        if self.safety_stop:
            info["safety_stop"] = self.safety_stop
        if self.cameras is not None:            # frames older than frame_max_age_s, dropped (never observed)
            info["stale_frames"] = self.cameras.stale_frames
        return info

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
                t.join(timeout=JOIN_TIMEOUT_S)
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
        atexit.unregister(self.close)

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
        self._stop.set()                     # the control thread stops force mode at once, whatever the main
        #                                      thread does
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
        with_control = self._rtde_c is not None and not self.safety_stop   # never re-upload after a safety stop
        for attempt in range(1, self.cfg.reconnect_attempts + 1):
            try:
                for kind in (("receive", "control") if with_control else ("receive",)):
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
                if with_control:
                    self._arm_watchdog()                 # a reconnected control interface runs a new script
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
                time.sleep(RECONNECT_PAUSE_S)
        raise HardwareUnavailable(f"RTDE connection to {self.cfg.robot_ip} lost and not restored after "
                                  f"{self.cfg.reconnect_attempts} attempts")

    def _set_mode(self, mode: str, timeout_s: float = 2.0) -> None:
        with self._lock:
            self._mode = mode
        deadline = time.monotonic() + timeout_s
        while self._mode_ack != mode:
            self._check()
            if self.safety_stop and mode != "idle":
                raise HardwareUnavailable(f"control mode {mode!r} refused: {self.safety_stop}")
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
                elif delay < -OVERRUN_RESET_TICKS * period:      # overran: count it and re-anchor the clock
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

    def _preflight(self) -> list[tuple[str, bool, str]]:
        """hardware.preflight's rows, then the watchdog's (setWatchdog, kicked every control tick)."""
        rows = preflight(self._rtde_c, self._rtde_r, self.cfg)
        try:
            self._arm_watchdog()
            rows.append(("watchdog", True, f"setWatchdog({self.cfg.watchdog_min_hz:g} Hz) accepted; kicked every "
                                           f"control tick"))
        except HardwareUnavailable as e:
            rows.append(("watchdog", False, str(e)))
        return rows

    def _arm_watchdog(self) -> None:
        """setWatchdog once per control script: it stops the arm when kicks stop (the control thread kicks per tick)."""
        if self._rtde_c.setWatchdog(self.cfg.watchdog_min_hz) is False:
            raise HardwareUnavailable(f"robot {self.cfg.robot_ip}: setWatchdog({self.cfg.watchdog_min_hz:g}) refused; "
                                      f"not running force mode without the RTDE watchdog")

    def _safety(self) -> str:
        """'' while the arm may move, else what stopped it (RTDEReceiveInterface's safety state, read every tick)."""
        r = self._rtde_r
        mode = int(r.getSafetyMode())
        if mode in SAFETY_STOPS:
            return f"{SAFETY_STOPS[mode]} (safety mode {mode})"
        if r.isProtectiveStopped():
            return f"protective stop (safety mode {mode})"
        if r.isEmergencyStopped():
            return f"emergency stop (safety mode {mode})"
        return ""

    def _tick(self) -> None:
        state = self._read_state()
        if not self.safety_stop:
            stop = self._safety()
            if stop:                             # latched: the episode ends, nothing more is sent, no reconnects
                with self._lock:
                    self.safety_stop = f"robot {self.cfg.robot_ip}: {stop} at control tick {self._ticks}"
                    self._truncated = True
                    self._mode = "idle"
                self.log(f"[real] {self.safety_stop}: episode ended; clear it on the pendant, then start again "
                         f"(the control script is not re-uploaded automatically)")
        if self._rtde_c is not None and not self.safety_stop:
            self._rtde_c.kickWatchdog()          # every tick: if this thread stalls, the robot stops the arm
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
                if self._ticks % int(self.cfg.hz / DRY_RUN_LOG_HZ) == 0:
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
        elif self._mode_ack == "force" and not self.safety_stop:
            self._call_c("forceModeStop")
        self._mode_ack = mode
        with self._lock:                         # the stored a[6] is consumed by a grip/release (SuctionLogic)
            status = grip_status(int(state.obj_status) & 3, state.pressure_kpa)  # gOBJ is 2 bits
            action = self.suction_logic.tick(None, status, time.monotonic())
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

    def _stop_move(self) -> None:
        """stopL / stopJ the asynchronous reset move if one runs (once, whichever thread comes first)."""
        with self._lock:
            kind, self._moving = self._moving, None
        if kind is not None and self._rtde_c is not None:
            try:
                if kind == "moveJ":
                    self._rtde_c.stopJ(self.cfg.stopj_acc)
                else:
                    self._rtde_c.stopL(self.cfg.stopl_acc)
                self.log(f"[real] reset: {kind} stopped ({'stopJ' if kind == 'moveJ' else 'stopL'})")
            except Exception as e:
                self.log(f"[real] {'stopJ' if kind == 'moveJ' else 'stopL'} failed during stop: {e}")

    def _stop_robot(self) -> None:
        self._stop_move()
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
                    if self.safety_stop:
                        raise HardwareUnavailable(f"reset stopped: {self.safety_stop}")
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"reset: TCP did not reach z = {cfg.safe_z} m within "
                                           f"{cfg.motion_timeout_s:g} s ({'speedJ' if use_speedj else 'speedL'} lift)")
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
        self._reset_move(c)

    def _reset_move(self, c) -> None:
        """moveJ (reset_q) / moveL (reset_pose) in ur_rtde's asynchronous form, polled every control period until
        getAsyncOperationProgress reports this operation ended (a negative value other than the one before it
        started); Ctrl-C, an error, a safety stop or reset_move_timeout_s stop it with stopJ / stopL."""
        cfg = self.cfg
        kind = "moveJ" if cfg.reset_q else "moveL"
        before = c.getAsyncOperationProgress()
        with self._lock:
            self._moving = kind
        try:
            if kind == "moveJ":
                ok = c.moveJ(list(cfg.reset_q[self._box]), cfg.movej_speed, cfg.movej_acc, True)
            else:
                ok = c.moveL(list(cfg.reset_poses[self._box]), cfg.movel_speed, cfg.movel_acc, True)
            if ok is False:
                raise RuntimeError(f"reset: the move to reset pose {self._box} was refused by the robot "
                                   f"(protective stop? unreachable pose?)")
            deadline = time.monotonic() + cfg.reset_move_timeout_s
            while True:
                p = c.getAsyncOperationProgress()
                if p < 0 and p != before:
                    break
                if self._error is not None or self._stop.is_set():
                    raise RuntimeError(f"reset: {kind} interrupted ({self._error or 'the backend is stopping'})")
                if self.safety_stop:
                    raise HardwareUnavailable(f"reset stopped: {self.safety_stop}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"reset: {kind} to reset pose {self._box} did not end within "
                                       f"{cfg.reset_move_timeout_s:g} s")
                time.sleep(1.0 / cfg.hz)
        except BaseException:
            self._stop_move()
            raise
        with self._lock:
            self._moving = None


# ---------------------------------------------------------------------------------------------------------------------
# CLI (a hardware tool): check | calibrate | dry-run
# ---------------------------------------------------------------------------------------------------------------------
def _cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="real_robot.py", description="Real UR5e + EPick + D405 hardware tool")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, helptext in (("check", "reachability + read-backs of arm, gripper (1 s) and cameras (no motion)"),
                           ("dry-run", "connect, hold the current pose virtually and print the wrenches (no motion)"),
                           ("calibrate", "camera extrinsics: ICP between the cameras, or --hand-eye")):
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
            p.add_argument("--out", required=True, help="file to write (.npy or .json; --hand-eye: .json)")
            p.add_argument("--samples", type=int, default=20, help="ICP samples, or arm poses with --hand-eye")
            p.add_argument("--hand-eye", action="store_true", help="camera -> flange from a ChArUco board seen at "
                           "--samples arm poses (cv2.calibrateHandEye), instead of the camera-to-camera ICP")
    a = ap.parse_args(argv)
    try:
        kw = _cli_backend_kwargs(a)
        if a.cmd == "calibrate":
            return run_calibrate(make_config(kw.pop("config", None), **kw), a.out, a.samples, a.hand_eye)
        if a.cmd == "check":
            return _check(kw)
        with RealBackend(**kw, dry_run=True, obs=("state",)) as b:
            s = b.state()
            print(f"robot {b.cfg.robot_ip}: TCP pose {np.round(pos_quat_to_ur_pose(s.pos, s.quat), 4).tolist()}, "
                  f"force {np.round(s.force, 2).tolist()} N, gripper {s.pressure_kpa:+.0f} kPa, OBJ {s.obj_status}")
            b._set_mode("force")
            b.advance(int(a.seconds * b.cfg.hz))
        return 0
    except (HardwareUnavailable, ImportError, ValueError, FileNotFoundError, TimeoutError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


class _CheckBackend(RealBackend):
    """`check`'s backend: a failed pre-flight row is reported, not raised (not an --env-kw option: no run skips it)."""
    preflight_refuses = False


def _check(kw: dict) -> int:
    """`check`: connect (the control script is uploaded, nothing moves), run the pre-flight checks, read the
    gripper and the cameras once; print one table row per check; 0 when every row passes, else 1."""
    with _CheckBackend(**kw, dry_run=False, obs=("state", "rgb", "depth", "voxel")) as b:
        s = b.state()
        rows = [("robot (RTDE)", True, f"{b.cfg.robot_ip}: TCP pose "
                                       f"{np.round(pos_quat_to_ur_pose(s.pos, s.quat), 4).tolist()}, joints (for "
                                       f"reset_q) {np.round(b._rtde_r.getActualQ(), 4).tolist()}")]
        rows += b.checks
        if b.gripper is not None:  # no object held, yet a read-back registers vacuum (<= -1 kPa): offset or wander
            reads = [s]
            while len(reads) < CHECK_READS:
                time.sleep(CHECK_READ_S)
                reads.append(b.state())
            kpa = [r.pressure_kpa for r in reads]
            n = sum(free_air_vacuum(r.obj_status, r.pressure_kpa) for r in reads)
            why = f"; no object, yet {n} of {len(reads)} reads register vacuum: pump on, cup blocked, offset or wander"
            rows.append(("gripper", n == 0, f"{b.cfg.gripper}: {min(kpa):+.1f} .. {max(kpa):+.1f} kPa over "
                                            f"{len(reads)} reads, OBJ {reads[-1].obj_status}{why if n else ''}"))
        if b.cameras is not None:
            try:
                f = b.cameras.frames(True, True, True)
                rows.append(("cameras", True, f"{list(b.cfg.camera_serials)}: {b.cfg.width}x{b.cfg.height} at "
                                              f"{b.cfg.fps} fps, rgb {f['rgb'].shape}, valid depth "
                                              f"{[float((d > 0).mean().round(3)) for d in f['depth_m']]}, points "
                                              f"{[len(p) for p in f['points']]}, stale frames dropped "
                                              f"{b.cameras.stale_frames}"))
            except (RuntimeError, HardwareUnavailable) as e:
                rows.append(("cameras", False, str(e)))
    return print_check_table(rows)


def _cli_backend_kwargs(a: argparse.Namespace) -> dict:
    """--env-kw (parsed like train/evaluate's, backend.parse_env_kw) minus BoxPickEnv's own keys (backend.ENV_KWARGS)
    and the ones the CLI sets itself (dry_run, obs), with the explicit flags on top."""
    kw = parse_env_kw(a.env_kw)
    kw = {k: v for k, v in kw.items() if k not in set(ENV_KWARGS) | {"dry_run", "obs"}}
    for name in ("robot_ip", "camera_serials", "gripper", "gripper_port", "config"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    return kw


if __name__ == "__main__":
    sys.exit(_cli())
