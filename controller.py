"""controller.py — the 100 Hz impedance control law and the suction command logic, shared by both backends.

Owns: `RobotState` (what a backend reports, base frame, SI units), `ControllerConfig` (gains; defaults = the real
robot's values from voxel-serl's `ur5_controller.py`, reference voxel-serl.md §4), `ImpedanceController` (wrench from
state and target: clipped pose error, damping on velocity, contact softening, low-pass base-z force truncation) and
`SuctionLogic` (grip/release thresholds and the 2 s re-grip timeout, reference §2 "Action space").
Pure numpy (the rotation error is written out, tested against scipy's Rotation): real_robot.py imports this
without pulling in pybullet.

F/T input: `wrench(state)` treats `state.force` as the latest F/T sample and keeps its own low-pass (`force_lp`,
EMA 0.1/0.9 at 100 Hz) for the softening and the truncation test; a backend that has the raw sample and reports a
filtered `state.force` passes `wrench(state, raw_force=...)`. The sim hands the raw per-substep sample in
`state.force` and reports `force_lp` from its `state()`.

Sim vs robot gains (`SIM_CONTROLLER_CONFIG`, used by env.SimBackend):
  the real UR5e turns the wrench into motion through `forceMode`, an internal force/admittance loop with its own
  damping and speed limits (FORCEMODE_LIMITS z 0.1 m/s at paper time), so on the robot kp = 15000 N/m mostly saturates
  against those limits and kd = 3300 N s/m is harmless. The pybullet arm is torque controlled (tau = J^T F + gravity/
  Coriolis compensation, see env.SimBackend) and integrated explicitly at 200 Hz: a damping gain d is stable only while
  d * dt / m_eff < ~1 (m_eff: the tool's effective mass/inertia incl. the modelled motor armature; sim.physics_substeps
  shortens dt for stiffer perturbed gains), and a 300 N push
  (15000 N/m * 2 cm) into a box makes a heavy torque-controlled arm bounce between contact and the softening's +20 N
  pull, with the low-pass force near the 20 N truncation. The sim therefore uses kp 3000 N/m, kd 300 N s/m
  (terminal speed kp*e/kd = 0.2 m/s at e = 2 cm, above the emulated 0.1 m/s force-mode limit, so free motion is the same
  as the robot's), kp_rot 100 N m/rad (robot), kd_rot 6 N m s/rad (robot 22, unstable here). Pressing down at full
  action then gives a steady 4-6 N contact force, as on the robot (the BT's -3 N contact test).
  The sim evaluates the law at the physics rate (cfg.hz = 200); the low-pass filter coefficient is rescaled so its time
  constant equals the robot's EMA (0.1 new / 0.9 old at 100 Hz).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RobotState:
    """Everything in the robot BASE frame (world in sim), SI units."""
    pos: np.ndarray            # (3,) cup lip centre (the TCP), m
    quat: np.ndarray           # (4,) xyzw, tool frame (+z = approach axis)
    lin_vel: np.ndarray        # (3,) m/s
    ang_vel: np.ndarray        # (3,) rad/s
    force: np.ndarray          # (3,) external force ON the tool, N (low-pass filtered where the backend filters)
    torque: np.ndarray         # (3,) external torque on the tool about the TCP, N m
    pressure_kpa: float = 0.0  # relative kPa (EPick gPO - 100): 0 atmosphere, -100 perfect vacuum
    obj_status: int = 3        # EPick gOBJ: 0 regulating, 1 object at min pressure, 2 at max, 3 no object


@dataclass
class ControllerConfig:
    """Impedance gains. Defaults = the real robot's (voxel-serl.md §4); the sim passes SIM_CONTROLLER_CONFIG."""
    kp: float = 15000.0              # N/m, translation stiffness (voxel-serl env: kp=15000)
    kd: float = 3300.0               # N s/m, translation damping (kd=3300)
    kp_rot: float = 100.0            # N m/rad (hard-coded 100 in _calculate_force)
    kd_rot: float = 22.0             # N m s/rad (hard-coded 22)
    error_delta: float = 0.05        # m, |e| <= Delta per axis (ERROR_DELTA)
    rot_error_delta: float = 0.2     # rad, rotation error clipped likewise, per rotvec axis (reference: position only)
    force_truncation_n: float = 20.0  # N, low-pass base-z force above this -> truncated
    soften_raw_n: float = 3.5        # N, contact softening engages when the raw base-z force exceeds this (§4)
    max_force_n: float = 150.0       # N, |F| cap (direction kept): the UR e-Series default safety force limit (Normal
                                     #   mode); NOT in the reference, whose kp*Delta alone is 750 N. Sim: never binds
    max_torque_nm: float = 20.0      # N m, |tau| cap (direction kept) = kp_rot * rot_error_delta; NOT in the reference
    hz: float = 100.0                # control-law evaluation rate, Hz
    lp_alpha_100hz: float = 0.1      # EMA weight of the new sample at 100 Hz (0.1 new + 0.9 old)


# The pybullet backend's gains (see the module docstring for why kd/kd_rot differ from the robot's).
SIM_CONTROLLER_CONFIG = ControllerConfig(kp=3000.0, kd=300.0, kp_rot=100.0, kd_rot=6.0, hz=200.0)


def _clip(x: np.ndarray, lim) -> np.ndarray:
    """Symmetric clip to +-lim (np.minimum/np.maximum: np.clip's dispatch overhead matters at 200 Hz)."""
    return np.minimum(np.maximum(x, -lim), lim)


def _cap_norm(x: np.ndarray, cap: float) -> np.ndarray:
    """x scaled down to norm `cap` if longer (direction kept); NaN stays NaN (the caller refuses non-finite
    wrenches)."""
    n = math.sqrt(float(x @ x))
    return x * (cap / n) if n > cap else x


def rotvec_error(q_target, q_current) -> np.ndarray:
    """rotvec(R_target * R_current^T) (base frame), for xyzw quaternions. Same as scipy's
    (R.from_quat(qt) * R.from_quat(qc).inv()).as_rotvec() (tested), written out because scipy's per-call overhead
    (~0.1 ms) would dominate the 100-200 Hz control loop."""
    x1, y1, z1, w1 = (float(c) for c in q_target)
    x2, y2, z2, w2 = (float(c) for c in q_current)
    x2, y2, z2 = -x2, -y2, -z2  # conjugate = inverse of a unit quaternion
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    vx = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    vy = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    vz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    if w < 0:
        w, vx, vy, vz = -w, -vx, -vy, -vz
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    k = 2.0 if n < 1e-12 else 2.0 * math.atan2(n, w) / n  # unit quaternions assumed (as pybullet/scipy give)
    return np.array([vx * k, vy * k, vz * k])


class ImpedanceController:
    """F = kp*clip(p_t - p, +-Delta) + kd*clip(-v, +-2*Delta*100); tau = kp_rot*clip(rotvec(R_t R^T)) - kd_rot*w;
    then |F| <= max_force_n and |tau| <= max_torque_nm (scaled, direction kept).

    `wrench(state)` is called once per control tick; it updates the low-pass force, applies the contact softening
    and latches `truncated` when the low-pass base-z force exceeds cfg.force_truncation_n.
    """

    def __init__(self, cfg: ControllerConfig | None = None):
        # EMA weight per sample (set_config) so the filter's time constant equals 0.1/0.9 at 100 Hz whatever cfg.hz is
        self.set_config(cfg if cfg is not None else ControllerConfig())
        self.target_pos = np.zeros(3)
        self.target_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.force_lp = np.zeros(3)
        self.torque_lp = np.zeros(3)
        self.truncated = False

    def set_config(self, cfg: ControllerConfig) -> None:
        """New gains / rate (a perturbed episode's): the low-pass weight follows cfg.hz."""
        self.cfg = cfg
        self.alpha = 1.0 - (1.0 - cfg.lp_alpha_100hz) ** (100.0 / cfg.hz)

    def reset(self, state: RobotState) -> None:
        """Target := current pose; clear the filters and the truncation latch."""
        self.target_pos = np.asarray(state.pos, float).copy()
        self.target_quat = np.asarray(state.quat, float).copy()
        self.force_lp = np.zeros(3)
        self.torque_lp = np.zeros(3)
        self.truncated = False

    def set_target(self, pos, quat) -> None:
        self.target_pos = np.asarray(pos, float).copy()
        self.target_quat = np.asarray(quat, float).copy()

    def filter(self, force, torque) -> None:
        """Feed one F/T sample (N, N m, base frame) into the low-pass filter."""
        a = self.alpha
        self.force_lp = a * np.asarray(force, float) + (1.0 - a) * self.force_lp
        self.torque_lp = a * np.asarray(torque, float) + (1.0 - a) * self.torque_lp

    def wrench(self, state: RobotState, raw_force=None) -> np.ndarray:
        """(6,) [F(3), tau(3)] in the base frame. `raw_force` (base frame, N): the unfiltered F/T sample if the
        backend has it; otherwise state.force is taken as the sample. Updates force_lp and the truncation latch."""
        c = self.cfg
        raw = np.asarray(state.force if raw_force is None else raw_force, float)
        self.filter(raw, state.torque)
        d = c.error_delta
        e = _clip(self.target_pos - np.asarray(state.pos, float), d)
        v = _clip(-np.asarray(state.lin_vel, float), 2.0 * d * 100.0)
        f = c.kp * e + c.kd * v
        # contact softening (§4): pushing down (F_z < 0) while the raw base-z contact force exceeds 3.5 N
        flp = self.force_lp[2]
        if raw[2] > c.soften_raw_n and f[2] < 0.0:
            f[2] = max(1.5 - flp, 0.0) * f[2] + min(flp - 0.5, 1.0) * 20.0
        er = _clip(rotvec_error(self.target_quat, state.quat), c.rot_error_delta)
        tau = c.kp_rot * er - c.kd_rot * np.asarray(state.ang_vel, float)
        f, tau = _cap_norm(f, c.max_force_n), _cap_norm(tau, c.max_torque_nm)   # force caps (safety, see the config)
        if self.force_lp[2] > c.force_truncation_n:
            self.truncated = True
        return np.concatenate([f, tau])


class SuctionLogic:
    """a[6] thresholds of the reference controller (send_gripper_command, every control tick):
    > threshold -> "grip" if regrip_timeout_s passed since the last grip and status < 0.5;
    < -threshold -> "release" if |status| > 0.5; otherwise None. The command is consumed after a grip/release."""

    def __init__(self, threshold: float = 0.5, regrip_timeout_s: float = 2.0):
        self.threshold = float(threshold)
        self.regrip_timeout_s = float(regrip_timeout_s)
        self.reset()

    def reset(self) -> None:
        self.last_grip_t = -np.inf
        self.cmd = 0.0

    def set_command(self, cmd: float) -> None:
        """Store a new policy command (called at 10 Hz); tick() consumes it."""
        self.cmd = float(cmd)

    def tick(self, cmd: float, status: float, t: float) -> str | None:
        """cmd: the raw a[6] (or None to use the stored command); status: the 2-D gripper state's status (-1/0/+1);
        t: seconds. Returns "grip", "release" or None."""
        if cmd is not None:
            self.cmd = float(cmd)
        if self.cmd > self.threshold:
            if t - self.last_grip_t >= self.regrip_timeout_s and status < 0.5:
                self.last_grip_t = t
                self.cmd = 0.0
                return "grip"
        elif self.cmd < -self.threshold:
            if abs(status) > 0.5:
                self.cmd = 0.0
                return "release"
        return None
