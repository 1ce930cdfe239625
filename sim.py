"""sim.py — the pybullet backend (`SimBackend`): UR5e from ur5e.urdf under torque-level impedance control, an
EPick-like suction cup with a ray-cast Dex-Net-3.0-style seal model, compound boxes with zip-ties / holes / dents /
tilt, and two D405-like wrist cameras with their noise model (`d405_noise`); the per-episode perturbations of
perturb.py that act on the dynamics and the cameras (`set_perturbation`). The seal model's judgement is pure numpy
on the ray hits and lives in seal.py (`ray_kinds`, `classify_seal`, `hold_ratio`, re-exported here): only the ray
casting needs pybullet.

Implements backend.Backend; env.BoxPickEnv chooses it with backend="pybullet". Never imports env.py.
Specification: reference/sim.md (seal recipe, UR5e DH, D405, boxes, EPick read-back); the models are described in
docs/SIM.md.

Deliberate deviations from the robot (each for a reason):
- the controller gains differ from the robot's (controller.SIM_CONTROLLER_CONFIG, reasons there) and the law runs at
  the 200 Hz physics rate (finer for stiffer damping: `physics_substeps`); UR force mode's speed limits are emulated
  as extra damping above the limit.
- voxel point clouds come from 96 px renders (the depth/rgb observations are 128 px): 98 % of the 128 px occupancy at
  58 % of the cost; the wrist renders leave out what they cannot see (identical observations, fewer pixels).
- the suction constraint's force is capped at the vacuum force dP*A; the seal tears when the box slips off the lip
  (pull > dP*A) or, hanging free, on shear/peel/torsion beyond Dex-Net 3.0's contact limits (`hold_ratio`).
"""
from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import CONTROL_HZ, DEPTH_CAP_M, IMG, Backend, BoxSpec, RobotState, grip_status
from controller import SIM_CONTROLLER_CONFIG, ControllerConfig, ImpedanceController, SuctionLogic
from seal import (  # noqa: F401  (re-exported: sim.classify_seal, sim.CUP_RADIUS, ... as before the split)
    CUP_AREA,
    CUP_BEND,
    CUP_MU,
    CUP_RADIUS,
    GRIP_TIMEOUT_S,
    LEAK_KPA,
    PRESSURE_TAU_S,
    SEAL_ANGLE_DEG,
    SEAL_ANGLE_SOFT_DEG,
    SEAL_DISC_N,
    SEAL_DRIFT,
    SEAL_GAP,
    SEAL_RAY_REACH,
    SEAL_RING_N,
    SEAL_TOL_HOLE,
    SEAL_TOL_OBST,
    SEAL_TOL_PLANE,
    SIDE_DEPTH,
    TIE_RAY_ABOVE,
    TIE_RAY_BAND,
    VACUUM_MAX_KPA,
    VACUUM_MIN_KPA,
    RayHits,
    classify_seal,
    hold_ratio,
    ray_kinds,
    seal_ray_pattern,
)
from surfaces import surface_failures, wrinkle_heights

START_HEIGHT = 0.04           # m, nominal start: cup lip this far above the box top centre


# ---------------------------------------------------------------------------------------------------------------
# pybullet backend
URDF_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "ur5e.urdf")
PHYSICS_HZ = 200              # physics + control-law rate, stable with SIM_CONTROLLER_CONFIG: 2 substeps per tick
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ
# The torque loop is integrated explicitly: a translation damping kd is stable only while kd * dt stays below the tool's
# effective mass (measured at 200 Hz: kd 900 N s/m stops after a move, 1200 runs away at ~0.1 m/s). Stiffer gains
# (perturb `gains`) get a finer physics step, so the row measures the stiffer controller, not the integrator.
MAX_DAMPING_MASS = 3.75       # kg, the largest kd * dt used (kd 750 at 200 Hz; x5 gains, kd 1500, runs at 400 Hz)
SOLVER_ITERATIONS = 15        # pybullet constraint-solver iterations per physics step (sim choice)
JOINT_EFFORT = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])  # N m (UR5e joint_limits.yaml)
JOINT_DAMPING = 0.5           # N m s/rad, viscous joint damping added to the torque command
CUP_CONTACT_STIFFNESS = 1000.0  # N/m, compliant cup/bellows contact (soft contact of the tool link)
CUP_CONTACT_DAMPING = 60.0      # N s/m
# UR force mode limits the speed of compliant axes (FORCEMODE_LIMITS at paper time, voxel-serl §4): emulated by extra
# damping on the part of the TCP velocity above the limit
FORCEMODE_SPEED_LIMIT = np.array([0.5, 0.5, 0.1, 1.0, 1.0, 1.0])   # m/s, rad/s (base frame)
FORCEMODE_LIMIT_DAMPING = np.array([1500.0, 1500.0, 1500.0, 10.0, 10.0, 10.0])  # N s/m, N m s/rad
GROUP_WORLD, GROUP_ROBOT = 1, 2  # collision filter groups: seal rays see only the world (boxes, wedges, ground)
# D405-like camera (sim.md §4): 480x480 centre crop of 848x480 scaled to 128 -> f = 113.8 px, 58.7 deg FOV
CAM_F = 426.564 * IMG / 480.0
CAM_FOV_DEG = math.degrees(2 * math.atan(IMG / 2 / CAM_F))
CAM_NEAR, CAM_FAR = 0.07, 0.50    # m: D405 min-Z at 848x480; beyond 0.5 m invalid
D405_F_NATIVE, D405_BASELINE, D405_SUBPIXEL = 426.564, 0.018, 0.08   # RMS_z = z^2 s / (f B)
VOXEL_RENDER_PX = 96          # render size for the point clouds (voxel obs): 1.8 mm/px at 16 cm, 58 % of 128 px's cost
DEPTH_DROPOUT = 0.02          # random invalid pixels (passive stereo on low texture)
DEPTH_EDGE_DROP = 0.5         # probability to drop a pixel at a depth edge (> 1 cm jump)
BOX_PLACE_XY_NOISE = 0.01     # m, boxes never go back exactly where they were (paper V)
BOX_PLACE_YAW_NOISE = math.radians(3.0)
PARK = np.array([10.0, 10.0])  # boxes not in use wait far away
TIE_W, TIE_H = 0.0048, 0.0013   # zip-tie strap width/height (sim.md §5)
TIE_HEAD = (0.007, 0.006, 0.005)
TAPE_RGBA = (0.80, 0.64, 0.40, 1.0)   # packing tape (hard tier: glossy, see surfaces.py)


def physics_substeps(kd: float) -> int:
    """Physics steps per 100 Hz control tick for translation damping kd (N s/m): SUBSTEPS (200 Hz) or more, so that
    kd * dt <= MAX_DAMPING_MASS (the sim's gains: 2; x5 gains: 4; the robot's kd 3300: 9)."""
    return max(SUBSTEPS, math.ceil(kd / (MAX_DAMPING_MASS * CONTROL_HZ) - 1e-9))


def _slots(n: int):
    """Box slot i: (x, y, yaw) around the robot (radius 0.45-0.57 m, spread over +-52 deg, distinct yaws)."""
    yaws = np.radians([0, 20, -15, 35, 10, -30, 45, 5, -10, 25, 15, -5, 30, -20, 40, -40])
    out = []
    for i in range(n):
        phi = -0.9 + 1.8 * i / max(n - 1, 1)
        r = 0.51 + 0.06 * ((i % 3) - 1)
        out.append((r * math.cos(phi), r * math.sin(phi), phi + yaws[i % len(yaws)]))
    return out


def d405_noise(z: np.ndarray, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """Passive-stereo depth noise on metric depth z (0 = invalid): RMS_z = z^2 s/(f B) Gaussian noise, random dropout,
    dropped depth edges, 0.1 mm steps. scale multiplies the RMS and both drop rates (0 = exact render, 1 = the D405
    model, k > 1 = a k times worse sensor, for robustness tests: `--env-kw '{"camera_noise": 3}'`)."""
    if scale == 0:
        return z
    valid = z > 0
    rms = z * z * (scale * D405_SUBPIXEL / (D405_F_NATIVE * D405_BASELINE))
    z = z + rng.standard_normal(z.shape, dtype=np.float32) * rms
    drop = rng.random(z.shape, dtype=np.float32) < min(1.0, scale * DEPTH_DROPOUT)
    edge = np.zeros(z.shape, bool)
    edge[:, 1:] |= np.abs(np.diff(z, axis=1)) > 0.01
    edge[1:, :] |= np.abs(np.diff(z, axis=0)) > 0.01
    drop |= edge & (rng.random(z.shape, dtype=np.float32) < min(1.0, scale * DEPTH_EDGE_DROP))
    z = np.round(z * 1e4) * np.float32(1e-4)
    return np.where(valid & ~drop & (z <= CAM_FAR), z, 0.0).astype(np.float32)


class SimBackend(Backend):
    """pybullet backend: one physics client (`Client`) per env (DIRECT, or GUI for render_mode="human")."""

    def __init__(self, boxes: list, gui: bool = False, controller_cfg: ControllerConfig | None = None,
                 camera_noise: float = 1.0, realtime: bool = False):
        """camera_noise: the depth noise scale of d405_noise (0 / False: exact renders, 1 / True: the D405 model,
        k: k times worse). realtime: pace advance() on the wall clock like the real backend (a metronome: each call
        returns n control ticks after the previous one returned, so the caller's own work between steps counts; an
        overrun is counted in step_overruns and resets the beat). For the GUI, keyboard teleop and timing the async
        actor as on the robot. Off (default): the sim runs as fast as it can."""
        try:
            self.camera_noise = float(camera_noise)
        except (TypeError, ValueError):
            self.camera_noise = float("nan")
        if not (math.isfinite(self.camera_noise) and self.camera_noise >= 0):
            raise ValueError(f"SimBackend: camera_noise must be a finite scale >= 0 (0 = off, 1 = the D405 model), "
                             f"got {camera_noise!r}")
        if controller_cfg is not None and not isinstance(controller_cfg, ControllerConfig):
            raise ValueError(f"SimBackend: controller_cfg must be a controller.ControllerConfig (or None), got "
                             f"{controller_cfg!r}")
        import pybullet as pb
        self.realtime, self.step_overruns, self._beat = bool(realtime), 0, None
        self.pb = pb
        self.p = Client(pb.GUI if gui else pb.DIRECT)
        p = self.p
        self.boxes = list(boxes)
        self.n_boxes = len(self.boxes)
        self.gui = gui
        p.setGravity(0, 0, -9.81)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, numSolverIterations=SOLVER_ITERATIONS)
        # ground: an infinite collision plane whose visual is a 0.6 m floor tile that follows the current box
        # (TinyRenderer draws a body without a visual from its collision shape, and big floor triangles reaching
        # behind the camera cost it several ms per image)
        gcol = p.createCollisionShape(pb.GEOM_PLANE)
        tvis = p.createVisualShape(pb.GEOM_BOX, halfExtents=[0.3, 0.3, 0.001], visualFramePosition=[0, 0, -0.0011],
                                   rgbaColor=[0.42, 0.42, 0.40, 1])
        self.ground = p.createMultiBody(0, gcol, tvis, [0, 0, 0])
        p.changeDynamics(self.ground, -1, lateralFriction=0.6)
        self.robot = p.loadURDF(URDF_PATH, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE)
        names = {p.getJointInfo(self.robot, j)[12].decode(): j for j in range(p.getNumJoints(self.robot))}
        self.J6 = list(range(6))
        self.TCP, self.FLANGE = names["tcp"], names["flange"]
        self.CAMS = (names["cam1"], names["cam2"])
        for j in range(-1, p.getNumJoints(self.robot)):
            p.setCollisionFilterGroupMask(self.robot, j, GROUP_ROBOT, GROUP_WORLD)
        p.setJointMotorControlArray(self.robot, self.J6, pb.VELOCITY_CONTROL, forces=[0.0] * 6)
        p.changeDynamics(self.robot, self.FLANGE, contactStiffness=CUP_CONTACT_STIFFNESS,
                         contactDamping=CUP_CONTACT_DAMPING, lateralFriction=1.0)
        self.lower = np.array([p.getJointInfo(self.robot, j)[8] for j in self.J6])
        self.upper = np.array([p.getJointInfo(self.robot, j)[9] for j in self.J6])
        # boxes: one body each (+ a fixed wedge for tilted ones), parked until used
        self.slots = _slots(self.n_boxes)
        self.box_ids, self.wedge_ids, self.neighbor_ids = [], [], {}
        for i, spec in enumerate(self.boxes):
            bid, wid = self._build_box(spec, i)
            self.box_ids.append(bid)
            self.wedge_ids.append(wid)
        self.cur = 0
        self._cfg0 = dataclasses.replace(controller_cfg or SIM_CONTROLLER_CONFIG)
        self.substeps = physics_substeps(self._cfg0.kd)
        p.setTimeStep(1.0 / (self.substeps * CONTROL_HZ))
        self.ctrl = ImpedanceController(dataclasses.replace(self._cfg0, hz=float(self.substeps * CONTROL_HZ)))
        self._camera_noise0 = self.camera_noise
        self._extrinsics, self._box_dyn, self._latency, self._pending = [], None, 0, None
        self._box_dyn_changed = set()
        self.logic = SuctionLogic()
        self.rng = np.random.default_rng(0)
        self.t = 0.0
        self._init_gripper()
        # camera geometry (tool frame) from the URDF
        for j, qv in zip(self.J6, [math.pi, -1.9, 1.9, -1.57, -1.57, 0.0]):
            p.resetJointState(self.robot, j, qv)
        tp, tq = self._link_pose(self.TCP)
        rt = R.from_quat(tq)
        self.cam_in_tool = []
        for c in self.CAMS:
            cp, cq = self._link_pose(c)
            self.cam_in_tool.append((rt.inv().apply(cp - tp), (rt.inv() * R.from_quat(cq)).as_matrix()))
        self._cam_cache = {}
        self._rgba = {(self.ground, -1): [0.42, 0.42, 0.40, 1.0]}
        self._visible = {}
        # the arm behind the wrist cameras is never in their view: hide it (TinyRenderer would still draw its
        # triangles); render_third_person shows it again
        self._arm_rgba = {}  # (link, shape index) -> rgba
        for vs in p.getVisualShapeData(self.robot):
            if vs[1] < self.FLANGE:
                k = sum(1 for (j, _) in self._arm_rgba if j == vs[1])
                self._arm_rgba[(vs[1], k)] = list(vs[7])
        self._show_arm(gui)
        self.state_id = p.saveState()
        self.ring_xy, self.disc_xy = seal_ray_pattern()

    # ---- scene -------------------------------------------------------------------------------------------------
    def _build_box(self, spec: BoxSpec, i: int):
        """Compound box (<= 16 children: pybullet silently drops more), the same parts as visual shapes."""
        p, pb = self.p, self.pb
        sx, sy, sz = spec.size
        col = list(spec.color) + [1.0]
        parts = []  # (half extents, centre, quat, rgba)
        top = sz / 2
        if spec.hole is not None or spec.dent > 0 or spec.wrinkles > 0:
            layer = min(0.04, 0.4 * sz) if spec.hole is not None else min(max(spec.dent + spec.wrinkles + 0.01, 0.02),
                                                                            0.6 * sz)
            zb = top - layer
            parts.append(((sx / 2, sy / 2, (zb + sz / 2) / 2), (0, 0, (zb - sz / 2) / 2), col))
            def slab(x0, x1, y0, y1, z1, c=col):
                if x1 - x0 > 1e-4 and y1 - y0 > 1e-4 and z1 - zb > 1e-4:
                    parts.append((((x1 - x0) / 2, (y1 - y0) / 2, (z1 - zb) / 2),
                                  ((x0 + x1) / 2, (y0 + y1) / 2, (zb + z1) / 2), c))
            if spec.hole is not None:
                cx, cy, w, h = spec.hole
                hx0, hx1 = max(cx - w / 2, -sx / 2), min(cx + w / 2, sx / 2)
                hy0, hy1 = max(cy - h / 2, -sy / 2), min(cy + h / 2, sy / 2)
                slab(-sx / 2, hx0, -sy / 2, sy / 2, top)
                slab(hx1, sx / 2, -sy / 2, sy / 2, top)
                slab(hx0, hx1, -sy / 2, hy0, top)
                slab(hx0, hx1, hy1, sy / 2, top)
            elif spec.wrinkles > 0:  # a wrinkled soft top: 5 x 3 flat tiles at slightly different heights
                heights = wrinkle_heights(spec.name, spec.wrinkles)
                xs, ys = np.linspace(-sx / 2, sx / 2, heights.shape[0] + 1), np.linspace(-sy / 2, sy / 2,
                                                                                         heights.shape[1] + 1)
                for a in range(heights.shape[0]):
                    for b in range(heights.shape[1]):
                        slab(xs[a], xs[a + 1], ys[b], ys[b + 1], top + heights[a, b])
            else:  # 3x3 tiles: centre lowered by dent, edge-middles by dent/2, corners at full height
                xs, ys = np.linspace(-sx / 2, sx / 2, 4), np.linspace(-sy / 2, sy / 2, 4)
                for a in range(3):
                    for b in range(3):
                        drop = spec.dent * {0: 0.0, 1: 0.5, 2: 1.0}[(a == 1) + (b == 1)]
                        shade = [c * (1 - 0.6 * drop / max(spec.dent, 1e-9) * 0.15) for c in col[:3]] + [1]
                        slab(xs[a], xs[a + 1], ys[b], ys[b + 1], top - drop, shade)
        else:
            parts.append(((sx / 2, sy / 2, sz / 2), (0, 0, 0), col))
        tie_col = [0.95, 0.95, 0.95, 1.0] if sum(spec.color) < 2.2 else [0.1, 0.1, 0.1, 1.0]
        for off, yaw_deg in spec.zip_ties:
            y = math.radians(yaw_deg)
            u, n = np.array([math.cos(y), math.sin(y)]), np.array([-math.sin(y), math.cos(y)])
            s0, s1 = _chord(off * n, u, sx / 2, sy / 2)
            if s1 - s0 < 1e-3:
                continue
            c = off * n + u * (s0 + s1) / 2
            q = tuple(R.from_euler("z", y).as_quat())
            parts.append((((s1 - s0) / 2, TIE_W / 2, TIE_H / 2), (c[0], c[1], top + TIE_H / 2), tie_col, q))
            hc = off * n + u * (s0 + 0.7 * (s1 - s0))
            parts.append(((TIE_HEAD[0] / 2, TIE_HEAD[1] / 2, TIE_HEAD[2] / 2), (hc[0], hc[1], top + TIE_HEAD[2] / 2),
                          tie_col, q))
        for off, yaw_deg, w, th in spec.tapes:   # glossy packing tape across the whole top
            y = math.radians(yaw_deg)
            u, n = np.array([math.cos(y), math.sin(y)]), np.array([-math.sin(y), math.cos(y)])
            s0, s1 = _chord(off * n, u, sx / 2, sy / 2)
            if s1 - s0 > 1e-3:
                c = off * n + u * (s0 + s1) / 2
                parts.append((((s1 - s0) / 2, w / 2, th / 2), (c[0], c[1], top + th / 2), list(TAPE_RGBA),
                              tuple(R.from_euler("z", y).as_quat())))
        for cx, cy, w, h, th in spec.labels:      # paper labels
            parts.append(((w / 2, h / 2, th / 2), (cx, cy, top + th / 2), [0.95, 0.95, 0.93, 1.0]))
        if len(parts) > 16:
            raise ValueError(f"BoxSpec {spec.name!r}: zip_ties, tapes, labels, hole, dent and wrinkles make "
                             f"{len(parts)} parts > 16 (pybullet drops compound children): fewer of them")
        he = [pt[0] for pt in parts]
        pos = [pt[1] for pt in parts]
        rgba = [pt[2] for pt in parts]
        orn = [pt[3] if len(pt) > 3 else (0, 0, 0, 1) for pt in parts]
        cs = p.createCollisionShapeArray([pb.GEOM_BOX] * len(parts), halfExtents=he, collisionFramePositions=pos,
                                         collisionFrameOrientations=orn)
        vs = p.createVisualShapeArray([pb.GEOM_BOX] * len(parts), halfExtents=he, visualFramePositions=pos,
                                      visualFrameOrientations=orn, rgbaColors=rgba)
        bid = p.createMultiBody(spec.mass, cs, vs, [PARK[0] + i, PARK[1], sz / 2])
        p.changeDynamics(bid, -1, lateralFriction=spec.friction, spinningFriction=0.001)
        p.setCollisionFilterGroupMask(bid, -1, GROUP_WORLD, GROUP_WORLD | GROUP_ROBOT)
        wid = None
        if spec.tilt:
            whe = [sx / 2 + 0.01, sy / 2 + 0.01, 0.1]  # no wider than the box, so it never towers over its top
            wc = p.createCollisionShape(pb.GEOM_BOX, halfExtents=whe)
            wv = p.createVisualShape(pb.GEOM_BOX, halfExtents=whe, rgbaColor=[0.35, 0.3, 0.25, 1])
            wid = p.createMultiBody(0, wc, wv, [PARK[0] + i, PARK[1] + 3, -0.5])
            p.changeDynamics(wid, -1, lateralFriction=1.0)
            p.setCollisionFilterGroupMask(wid, -1, GROUP_WORLD, GROUP_WORLD | GROUP_ROBOT)
        if spec.neighbor_gap is not None:   # a static box like this one beside its +x face (hard tier)
            nc = p.createCollisionShape(pb.GEOM_BOX, halfExtents=[sx / 2, sy / 2, sz / 2])
            nv = p.createVisualShape(pb.GEOM_BOX, halfExtents=[sx / 2, sy / 2, sz / 2],
                                     rgbaColor=[c * 0.92 for c in spec.color] + [1.0])
            self.neighbor_ids[i] = p.createMultiBody(0, nc, nv, [PARK[0] + i, PARK[1] + 6, sz / 2])
            p.setCollisionFilterGroupMask(self.neighbor_ids[i], -1, 0, 0)
        return bid, wid

    def _link_pose(self, link):
        ls = self.p.getLinkState(self.robot, link, computeForwardKinematics=1)
        return np.array(ls[4]), np.array(ls[5])

    def box_name(self, i: int) -> str:
        return self.boxes[i].name

    def nominal_start(self, i: int, rng: np.random.Generator):
        """Restore the initial scene, place box i at its slot with placement noise, return the pose 4 cm above the
        centre of its top face, tool z down, tool x along the box x axis (the 'estimate', before the start error)."""
        p = self.p
        self._detach()
        p.restoreState(self.state_id)
        self.rng = rng
        self.cur = i
        for k, bid in enumerate(self.box_ids):  # only box i collides; parked ones drift far away, costing nothing
            m = GROUP_WORLD if k == i else 0
            p.setCollisionFilterGroupMask(bid, -1, m, (GROUP_WORLD | GROUP_ROBOT) if k == i else 0)
            if k in self.neighbor_ids:
                p.setCollisionFilterGroupMask(self.neighbor_ids[k], -1, m, (GROUP_WORLD | GROUP_ROBOT) if k == i else 0)
        spec = self.boxes[i]
        sx, sy, yaw = self.slots[i]
        x = sx + rng.uniform(-BOX_PLACE_XY_NOISE, BOX_PLACE_XY_NOISE)
        y = sy + rng.uniform(-BOX_PLACE_XY_NOISE, BOX_PLACE_XY_NOISE)
        yaw = yaw + rng.uniform(-BOX_PLACE_YAW_NOISE, BOX_PLACE_YAW_NOISE)
        rz = R.from_euler("z", yaw)
        h = spec.size[2] / 2
        if spec.tilt:
            rb = rz * R.from_euler("y", math.radians(spec.tilt))
            # wedge: a fixed slab whose top face passes through the slot, tilted like the box, low edge above the floor
            rest = np.array([x, y, 0.01 + spec.size[0] / 2 * math.sin(math.radians(spec.tilt))])
            wq = rb.as_quat()
            p.resetBasePositionAndOrientation(self.wedge_ids[i], rest - rb.apply([0, 0, 0.1]), wq)
            bpos = rest + rb.apply([0, 0, h + 0.0005])
        else:
            rb = rz
            bpos = np.array([x, y, h + 0.0005])
        p.resetBasePositionAndOrientation(self.box_ids[i], bpos, rb.as_quat())
        if self._box_dyn is not None or i in self._box_dyn_changed:   # perturb.py "friction", "mass"
            f, m = self._box_dyn or (1.0, 1.0)
            p.changeDynamics(self.box_ids[i], -1, lateralFriction=spec.friction * f, mass=spec.mass * m)
            (self._box_dyn_changed.add if self._box_dyn is not None else self._box_dyn_changed.discard)(i)
        p.resetBasePositionAndOrientation(self.ground, [x, y, 0.0], rz.as_quat())  # plane: only the tile moves
        if self.gui:
            p.resetDebugVisualizerCamera(0.9, math.degrees(math.atan2(y, x)) - 90.0, -35.0, [x, y, 0.15])
        p.resetBaseVelocity(self.box_ids[i], [0, 0, 0], [0, 0, 0])
        if i in self.neighbor_ids:
            p.resetBasePositionAndOrientation(self.neighbor_ids[i], bpos + rb.apply([spec.size[0] + spec.neighbor_gap,
                                                                                    0, 0]), rb.as_quat())
        top = bpos + rb.apply([0, 0, h])
        if spec.start_shift is not None:   # the start estimate off the top's centre (hard tier)
            top = top + rb.apply([spec.start_shift[0], spec.start_shift[1], 0.0])
        start_pos = top + np.array([0, 0, START_HEIGHT])
        start_quat = (rz * R.from_euler("x", math.pi)).as_quat()
        return start_pos, start_quat

    def _ik(self, pos, quat):
        p = self.p
        phi = math.atan2(pos[1], pos[0])
        rest = [phi + math.pi, -1.9, 1.9, -1.57 - 0.0, -1.57, 0.0]
        for j in self.J6:
            p.resetJointState(self.robot, j, rest[j])
        ranges = list(self.upper - self.lower)
        for _ in range(6):
            sol = p.calculateInverseKinematics(self.robot, self.TCP, list(pos), list(quat),
                                               lowerLimits=list(self.lower), upperLimits=list(self.upper),
                                               jointRanges=ranges, restPoses=rest, maxNumIterations=200,
                                               residualThreshold=1e-7)
            for j in self.J6:
                p.resetJointState(self.robot, j, sol[j], 0.0)
        return np.array(sol[:6])

    def reset(self, pos, quat) -> None:
        """Release suction, teleport the arm by IK to the (perturbed) start pose, settle under control, zero F/T.
        A non-finite pose is refused (pybullet's IK never returns on NaN)."""
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise ValueError(f"SimBackend.reset: the start pose must be finite, got pos {list(pos)}, quat {list(quat)}")
        self._beat = None                   # realtime: the first step after a reset starts a new beat
        self._pending = None
        self._detach()
        self._init_gripper()
        self.logic.reset()
        self._ik(pos, quat)
        self.ctrl.reset(self.state())
        self.ctrl.set_target(pos, quat)
        for _ in range(int(0.15 * self.substeps * CONTROL_HZ)):
            self._substep()
        self.ctrl.force_lp[:] = 0.0
        self.ctrl.torque_lp[:] = 0.0
        self.ctrl.truncated = False
        self.t = 0.0

    def set_target(self, pos, quat) -> None:
        if self._latency:
            self._pending = [self._latency, (pos, quat), self._pending[2] if self._pending else None]
        else:
            self.ctrl.set_target(pos, quat)

    def suction(self, cmd: float) -> None:
        if self._latency:
            self._pending = [self._latency, self._pending[1] if self._pending else None, cmd]
        else:
            self.logic.set_command(cmd)

    def set_perturbation(self, camera_noise=None, extrinsics=(), gains=1.0, friction=1.0, mass=1.0,
                         latency=0) -> None:
        """One episode's camera and dynamics perturbation (perturb.Draw.dynamics; env.BoxPickEnv calls it before
        nominal_start): the d405_noise scale (None: the constructor's), the fusion extrinsics error per camera
        [(shift (3,) m, rotation (3, 3))] ([] exact), kp/kd x gains, the box's friction and mass x these factors (set
        at nominal_start), `latency` control ticks before a new target / suction command takes effect."""
        self.camera_noise = self._camera_noise0 if camera_noise is None else float(camera_noise)
        self._extrinsics = list(extrinsics)
        c = self._cfg0
        self.substeps = physics_substeps(c.kd * gains)
        self.p.setTimeStep(1.0 / (self.substeps * CONTROL_HZ))
        self.ctrl.set_config(dataclasses.replace(c, kp=c.kp * gains, kd=c.kd * gains,
                                                 hz=float(self.substeps * CONTROL_HZ)))
        self._box_dyn = (friction, mass) if (friction, mass) != (1.0, 1.0) else None
        self._latency = int(latency)
        self._pending = None

    def _apply_pending(self) -> None:
        """Latency: the pending target / suction command reaches the controller when its tick count runs out."""
        if self._pending is None:
            return
        if self._pending[0] > 0:
            self._pending[0] -= 1
            return
        _, target, cmd = self._pending
        if target is not None:
            self.ctrl.set_target(*target)
        if cmd is not None:
            self.logic.set_command(cmd)
        self._pending = None

    # ---- physics -----------------------------------------------------------------------------------------------
    def _ext_wrench(self, tcp_pos):
        """External force/torque ON the tool (base frame; torque about the TCP): contacts on the tool links plus the
        suction constraint's reaction."""
        p = self.p
        f = np.zeros(3)
        tq = np.zeros(3)
        for c in p.getContactPoints(bodyA=self.robot):
            if c[3] < 5:
                continue
            # normal force along the normal on B (towards A) + both friction components (sign checked: dragging the
            # cup along +x over a box reads -x)
            fc = c[9] * np.asarray(c[7]) + c[10] * np.asarray(c[11]) + c[12] * np.asarray(c[13])
            f += fc
            tq += np.cross(np.asarray(c[5]) - tcp_pos, fc)
        if self.cid is not None:
            cs = p.getConstraintState(self.cid)  # [F, tau] on the tool, world frame, about the TCP (calibrated:
            f += np.asarray(cs[:3])              # holding a box still reads -m g z and m g x offset-arm torque)
            tq += np.asarray(cs[3:6])
        return f, tq

    def _substep(self):
        p = self.p
        js = p.getJointStates(self.robot, self.J6)
        q = [s[0] for s in js]
        dq = [s[1] for s in js]
        ls = p.getLinkState(self.robot, self.TCP, computeLinkVelocity=1, computeForwardKinematics=1)
        pos = np.array(ls[4])
        f, tq = self._ext_wrench(pos)
        st = RobotState(pos, np.array(ls[5]), np.array(ls[6]), np.array(ls[7]), f, tq)
        w = self.ctrl.wrench(st)
        vel = np.concatenate([st.lin_vel, st.ang_vel])
        lim = FORCEMODE_SPEED_LIMIT
        w = w - FORCEMODE_LIMIT_DAMPING * (vel - np.minimum(np.maximum(vel, -lim), lim))
        jl, ja = p.calculateJacobian(self.robot, self.TCP, [0, 0, 0], q, dq, [0.0] * 6)
        jac = np.vstack([np.asarray(jl), np.asarray(ja)])
        g = np.asarray(p.calculateInverseDynamics(self.robot, q, dq, [0.0] * 6))
        tau = np.minimum(np.maximum(jac.T @ w + g - JOINT_DAMPING * np.asarray(dq), -JOINT_EFFORT), JOINT_EFFORT)
        p.setJointMotorControlArray(self.robot, self.J6, self.pb.TORQUE_CONTROL, forces=list(tau))
        p.stepSimulation()

    def advance(self, n_ticks: int) -> bool:
        for _ in range(n_ticks):
            if self._pending is not None:
                self._apply_pending()
            status = grip_status(self.gobj, self.pressure)
            cmd = self.logic.tick(None, status, self.t)
            if cmd == "grip":
                self._grip()
            elif cmd == "release":
                self._release()
            for _ in range(self.substeps):
                self._substep()
            self.t += 1.0 / CONTROL_HZ
            self._gripper_tick()
        if self.realtime:
            self._pace(n_ticks / CONTROL_HZ)
        return bool(self.ctrl.truncated)

    def _pace(self, period: float) -> None:
        """Sleep until the next beat, `period` s after the previous one (see __init__: realtime)."""
        now = time.monotonic()
        goal = (now if self._beat is None else self._beat) + period
        if goal < now:                      # the step (physics + the caller's work) took longer than its period
            self.step_overruns += 1
            goal = now
        time.sleep(max(0.0, goal - now))
        self._beat = goal

    def state(self) -> RobotState:
        ls = self.p.getLinkState(self.robot, self.TCP, computeLinkVelocity=1, computeForwardKinematics=1)
        return RobotState(np.array(ls[4]), np.array(ls[5]), np.array(ls[6]), np.array(ls[7]),
                          self.ctrl.force_lp.copy(), self.ctrl.torque_lp.copy(), float(self.pressure), int(self.gobj))

    # ---- suction -----------------------------------------------------------------------------------------------
    def _init_gripper(self):
        self.cid = None
        self.pump = False
        self.pressure = 0.0
        self.p_target = 0.0
        self.gobj = 3
        self.grip_t0 = 0.0
        self.seal_fail = ""
        self.torn = False
        self._seal_key, self._seal_last = None, None

    def _detach(self):
        if getattr(self, "cid", None) is not None:
            self.p.removeConstraint(self.cid)
            self.cid = None

    def _grip(self):
        self.pump = True
        self.grip_t0 = self.t
        self.gobj = 0
        self.seal_fail = ""
        self.torn = False
        self._try_seal()

    def _release(self):
        self._detach()
        self.pump = False
        self.p_target = 0.0
        self.gobj = 3

    def _try_seal(self):
        # the rays only need recasting when the cup or the box moved (> 0.2 mm / 0.002 rad) since the last test
        tp, tq = self._link_pose(self.TCP)
        bp, bq = self.p.getBasePositionAndOrientation(self.box_ids[self.cur])
        key = np.concatenate([tp, tq, bp, bq])
        if self._seal_key is not None and np.max(np.abs(key - self._seal_key)) < 2e-4:
            ok, q, fail = self._seal_last
        else:
            ok, q, fail = self.seal_check()
            self._seal_key, self._seal_last = key, (ok, q, fail)
        if ok:
            p = self.p
            tp, tq = self._link_pose(self.TCP)
            bp, bq = p.getBasePositionAndOrientation(self.box_ids[self.cur])
            inv_p, inv_q = p.invertTransform(bp, bq)
            cp, cq = p.multiplyTransforms(inv_p, inv_q, tp, tq)  # TCP pose in the box frame
            self.cid = p.createConstraint(self.robot, self.TCP, self.box_ids[self.cur], -1, self.pb.JOINT_FIXED,
                                          [0, 0, 0], [0, 0, 0], cp, [0, 0, 0, 1], cq)
            p.changeConstraint(self.cid, maxForce=1.0)
            self.attach_rel = (np.asarray(p.invertTransform(cp, cq)[0]), np.asarray(p.invertTransform(cp, cq)[1]))
            self.seal_fail = ""
            self.p_target = VACUUM_MAX_KPA * q
        else:
            # within one grip attempt a later "no_contact" (cup lifted away) keeps the more telling earlier reason
            if not (fail == "no_contact" and self.seal_fail):
                self.seal_fail = fail
            self.p_target = LEAK_KPA[fail]

    def _gripper_tick(self):
        dt = 1.0 / CONTROL_HZ
        if self.pump and self.cid is None and self.gobj != 3 and not self.torn:
            self._try_seal()
        if not self.pump:
            self.p_target = 0.0
        self.pressure += (self.p_target - self.pressure) * (1.0 - math.exp(-dt / PRESSURE_TAU_S))
        if self.cid is not None:
            # the constraint can pull with at most the vacuum force dP*A (the lagged pressure carries the seal
            # quality); a heavier load makes the box slip off the lip -> drift -> torn seal
            vacuum_n = -self.pressure * 1e3 * CUP_AREA
            self.p.changeConstraint(self.cid, maxForce=max(vacuum_n, 1.0))
            if self._drift() > SEAL_DRIFT or self._hold_ratio(vacuum_n) > 1.0:
                self._detach()
                self.torn = True
                self.p_target = 0.0
                self.seal_fail = "leak"  # the load tore the seal (too heavy / badly sealed)
        if self.pump:
            if self.cid is not None or self.pressure < VACUUM_MIN_KPA:
                if self.pressure <= VACUUM_MAX_KPA + 5.0:
                    self.gobj = 2
                elif self.pressure <= VACUUM_MIN_KPA:
                    self.gobj = 1
                else:
                    self.gobj = 0
            elif self.gobj in (1, 2):  # object lost in transit
                self.gobj = 3
                self.pump = False
            elif self.t - self.grip_t0 > GRIP_TIMEOUT_S:
                self.gobj = 3
                self.pump = False

    def _drift(self) -> float:
        """How far (m; + 0.02 m per rad) the box has slipped off the lip since it was sealed (TCP frame)."""
        p = self.p
        tp, tq = self._link_pose(self.TCP)
        bp, bq = p.getBasePositionAndOrientation(self.box_ids[self.cur])
        ip, iq = p.invertTransform(tp.tolist(), tq.tolist())
        rp, rq = p.multiplyTransforms(ip, iq, bp, bq)  # box in the TCP frame now
        d = np.asarray(rp) - self.attach_rel[0]
        ang = 2 * math.acos(min(1.0, abs(float(np.dot(rq, self.attach_rel[1])))))
        return float(max(d[2], 0.0) + math.hypot(d[0], d[1]) + 0.02 * ang)  # pressing in (d_z < 0) is no slip

    def _hold_ratio(self, vacuum_n: float) -> float:
        """`hold_ratio` of the suction constraint's wrench (world, on the tool, about the TCP) in the tool frame;
        0 while the box rests on something: the rigid constraint then also carries the arm-vs-support torques that
        a real bellows would absorb by bending (the pull is capped by the constraint's maxForce -> drift)."""
        cs = np.asarray(self.p.getConstraintState(self.cid), float)
        _, tq = self._link_pose(self.TCP)
        rinv = R.from_quat(tq).inv()
        force, torque = rinv.apply(cs[:3]), rinv.apply(cs[3:6])
        box = self.box_ids[self.cur]
        if any(c[2] != self.robot for c in self.p.getContactPoints(bodyA=box)):
            return 0.0
        return hold_ratio(force, torque, vacuum_n)

    def seal_check(self):
        """Seal test at the current TCP pose: cast the rays (`_cast_seal_rays`), judge them (`classify_seal`).
        Returns (ok, quality in (0, 1], fail in {"", edge, hole, zip_tie, tilt, leak, no_contact})."""
        ring, disc, axis = self._cast_seal_rays()
        return classify_seal(ring, disc, axis, self.boxes[self.cur].rigidity)

    def _cast_seal_rays(self):
        """Cast the ring and disc rays along the cup axis (through the world only: boxes, wedges, ground) and say
        where each landed on the current box. Returns (ring RayHits, disc RayHits, cup axis (3,) world)."""
        p = self.p
        spec = self.boxes[self.cur]
        box = self.box_ids[self.cur]
        tp, tq = self._link_pose(self.TCP)
        rm = R.from_quat(tq).as_matrix()
        ax = rm[:, 2]
        xy = np.concatenate([self.ring_xy, self.disc_xy])
        pts = tp + xy[:, :1] * rm[:, 0] + xy[:, 1:] * rm[:, 1]
        fr, to = pts - SEAL_RAY_REACH * ax, pts + SEAL_RAY_REACH * ax
        hits = p.rayTestBatch(fr.tolist(), to.tolist(), numThreads=1, collisionFilterMask=GROUP_WORLD)
        bp, bq = p.getBasePositionAndOrientation(box)
        rbm = R.from_quat(bq).as_matrix()  # box -> world; world -> box is x @ rbm
        on_box = np.array([h[0] for h in hits]) == box
        frac = np.array([h[2] for h in hits])
        points = np.array([h[3] for h in hits], float)
        depth = np.where(on_box, -SEAL_RAY_REACH + 2 * SEAL_RAY_REACH * frac, np.inf)
        kind = ray_kinds(spec, on_box, (points - bp) @ rbm, (fr - bp) @ rbm, (to - bp) @ rbm)
        n = SEAL_RING_N
        return RayHits(depth[:n], points[:n], kind[:n]), RayHits(depth[n:], points[n:], kind[n:]), ax

    def info(self) -> dict:
        return {"seal": self.cid is not None, "seal_fail": self.seal_fail, "grasped": self.cid is not None}

    # ---- cameras -----------------------------------------------------------------------------------------------
    def _cam_setup(self, res: int):
        """Projection matrix and per-pixel unit-depth rays in the tool frame for a res x res render (same FOV)."""
        if res not in self._cam_cache:
            f = CAM_F * res / IMG
            c = (res - 1) / 2.0
            proj = self.p.computeProjectionMatrixFOV(CAM_FOV_DEG, 1.0, CAM_NEAR, CAM_FAR)
            v, u = np.mgrid[0:res, 0:res]
            rays = np.stack([(u - c) / f, (v - c) / f, np.ones_like(u, float)], -1).reshape(-1, 3)
            dirs = [(rays @ rmat.T).astype(np.float32) for _, rmat in self.cam_in_tool]  # (res*res, 3) per camera
            self._cam_cache[res] = (proj, dirs)
        return self._cam_cache[res]

    def _render(self, k: int, res: int = IMG):
        """Camera k (0/1) at res x res: rgb (res, res, 3) uint8 and metric z-depth (res, res) float32, 0 = nothing."""
        p = self.p
        proj, _ = self._cam_setup(res)
        cp, cq = self._link_pose(self.CAMS[k])
        rm = R.from_quat(cq).as_matrix()
        view = p.computeViewMatrix(cp.tolist(), (cp + rm[:, 2]).tolist(), (-rm[:, 1]).tolist())
        _, _, rgba, dbuf, _ = p.getCameraImage(res, res, view, proj, shadow=0, renderer=self.pb.ER_TINY_RENDERER,
                                               flags=self.pb.ER_NO_SEGMENTATION_MASK)
        rgba = np.asarray(rgba, np.uint8).reshape(res, res, 4)
        d = np.asarray(dbuf, np.float32).reshape(res, res)
        z = CAM_FAR * CAM_NEAR / (CAM_FAR - (CAM_FAR - CAM_NEAR) * d)  # z-buffer -> metric depth (sim.md §4c)
        z[d >= 1.0 - 1e-6] = 0.0
        return rgba[..., :3], z

    def _surface(self, k: int, z: np.ndarray) -> np.ndarray:
        """The hard tier's stereo failures on camera k's render z (surfaces.surface_failures): which pixels show
        the current box's top and its tape, from the render deprojected into the box frame; z itself on a plain box."""
        spec = self.boxes[self.cur]
        if spec.surface == "matte" and not spec.tapes:
            return z
        res = z.shape[0]
        f, c = CAM_F * res / IMG, (res - 1) / 2.0
        v, u = np.mgrid[0:res, 0:res]
        cam = np.stack([(u - c) / f * z, (v - c) / f * z, z], -1).reshape(-1, 3)   # camera frame (x right, y down)
        cp, cq = self._link_pose(self.CAMS[k])
        bp, bq = self.p.getBasePositionAndOrientation(self.box_ids[self.cur])
        world = cp + cam @ R.from_quat(cq).as_matrix().T
        loc = (world - np.asarray(bp)) @ R.from_quat(bq).as_matrix()              # box frame
        sx, sy, sz = spec.size
        on_top = ((np.abs(loc[:, 0]) <= sx / 2) & (np.abs(loc[:, 1]) <= sy / 2) & (loc[:, 2] > sz / 2 - 0.006)
                  & (z.reshape(-1) > 0))
        on_tape = np.zeros_like(on_top)
        for off, yaw_deg, w, _ in spec.tapes:
            yr = math.radians(yaw_deg)
            on_tape |= np.abs(-math.sin(yr) * loc[:, 0] + math.cos(yr) * loc[:, 1] - off) < w / 2
        return surface_failures(z, on_top.reshape(z.shape), (on_tape & on_top).reshape(z.shape), spec.surface,
                                self.rng)

    def _noisy(self, z):
        return d405_noise(z, self.rng, self.camera_noise)

    def frames(self, need_rgb: bool, need_depth: bool, need_points: bool) -> dict:
        """rgb: camera 1 at 128 px; depth_m: both cameras at 128 px; points: both cameras rendered at VOXEL_RENDER_PX
        (pixel footprint <= 2 mm at 16 cm), deprojected into the tool frame. The floor tile is left out of renders
        that cannot show it (no rgb, and the floor beyond the 20 cm depth cap / below the voxel grid): same
        observations, half the pixels to draw."""
        out = {}
        tcp_z = float(self._link_pose(self.TCP)[0][2])
        if need_rgb or need_depth:
            zs = []
            # depth cap 20 cm: the nearest floor point seen is >= 0.87 * camera height (FOV edge 29 deg off the
            # 31 deg-tilted axis); the cameras sit 8.5 cm above the lip; 2 cm margin for tool tilt
            hide = not need_rgb and not self.gui and 0.87 * (tcp_z + 0.085) > DEPTH_CAP_M + 0.02
            self._set_visible(self.ground, -1, not hide)
            for k in ([0, 1] if need_depth else [0]):
                rgb, z = self._render(k, IMG)
                if k == 0 and need_rgb:
                    out["rgb"] = rgb
                zs.append(self._noisy(self._surface(k, z)))
            if need_depth:
                out["depth_m"] = np.stack(zs).astype(np.float32)
        if need_points:
            _, dirs = self._cam_setup(VOXEL_RENDER_PX)
            # the grid reaches 7 cm below the lip and 7 cm aside: the floor is out of it when the lip is this high
            self._set_visible(self.ground, -1, self.gui or not tcp_z > 0.07 + 0.05 + 0.01)
            pts = []
            for k in (0, 1):
                z = self._noisy(self._surface(k, self._render(k, VOXEL_RENDER_PX)[1])).reshape(-1)
                idx = np.flatnonzero(z)
                ray = z[idx, None] * dirs[k][idx]
                origin = self.cam_in_tool[k][0].astype(np.float32)
                if self._extrinsics:   # the fusion's belief of camera k's pose is off (perturb.py "extrinsics")
                    shift, turn = self._extrinsics[k]
                    ray, origin = ray @ turn.T.astype(np.float32), origin + shift.astype(np.float32)
                pts.append(ray + origin)
            out["points"] = pts
        self._set_visible(self.ground, -1, True)
        return out

    def _set_visible(self, body, link, visible: bool):
        """TinyRenderer skips fully transparent shapes, so hiding what a camera cannot see saves its triangles."""
        if self._visible.get((body, link), True) != visible:
            self.p.changeVisualShape(body, link, rgbaColor=self._rgba[(body, link)][:3] + [1.0 if visible else 0.0])
            self._visible[(body, link)] = visible

    def _show_arm(self, visible: bool):
        for (j, k), rgba in self._arm_rgba.items():
            self.p.changeVisualShape(self.robot, j, shapeIndex=k, rgbaColor=rgba[:3] + [rgba[3] if visible else 0.0])

    def render_third_person(self, width=320, height=240) -> np.ndarray:
        self._show_arm(True)
        try:
            return self._render_third_person(width, height)
        finally:
            self._show_arm(self.gui)

    def _render_third_person(self, width, height) -> np.ndarray:
        p = self.p
        tp, _ = self._link_pose(self.TCP)
        bp = np.asarray(p.getBasePositionAndOrientation(self.box_ids[self.cur])[0])
        tgt = (tp + bp) / 2
        d = np.array([bp[0], bp[1], 0.0])
        d = d / (np.linalg.norm(d) + 1e-9)
        eye = tgt + 0.7 * d + np.array([0.3 * -d[1], 0.3 * d[0], 0.35])
        view = p.computeViewMatrix(eye.tolist(), tgt.tolist(), [0, 0, 1])
        proj = p.computeProjectionMatrixFOV(50, width / height, 0.05, 5.0)
        _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj, shadow=0, renderer=self.pb.ER_TINY_RENDERER,
                                            flags=self.pb.ER_NO_SEGMENTATION_MASK)
        return np.asarray(rgba, np.uint8).reshape(height, width, 4)[..., :3].copy()

    def privileged(self) -> dict:
        p = self.p
        bp, bq = p.getBasePositionAndOrientation(self.box_ids[self.cur])
        tp, tq = self._link_pose(self.TCP)
        return {"box": self.boxes[self.cur], "box_pos": np.array(bp), "box_quat": np.array(bq),
                "tool_pos": tp, "tool_quat": tq, "cup_radius": CUP_RADIUS}

    def close(self) -> None:
        try:
            self.p.disconnect()
        except Exception:
            pass


class Client:
    """One pybullet physics client: pybullet's functions with this client's id filled in, like
    pybullet_utils.bullet_client.BulletClient, but connected without an options string (BulletClient passes
    options="", and pybullet's C side then prints "argv[0]=" to stdout at every connect)."""

    def __init__(self, mode: int):
        import pybullet
        self._pb, self._pid = pybullet, os.getpid()
        self._id = pybullet.connect(mode)
        if self._id < 0:
            raise RuntimeError(f"pybullet: cannot connect (mode {mode})")

    def __getattr__(self, name):
        attr = getattr(self._pb, name)
        return functools.partial(attr, physicsClientId=self._id) if inspect.isbuiltin(attr) else attr

    def disconnect(self):
        if self._id >= 0:
            self._pb.disconnect(physicsClientId=self._id)
            self._id = -1

    def __del__(self):
        if getattr(self, "_pid", None) != os.getpid():   # a forked child leaves its parent's client alone
            return
        try:
            self.disconnect()
        except Exception:   # the interpreter is shutting down, or the server is already gone
            pass


def _chord(p0, u, hx, hy):
    """Parameter range [s0, s1] of the line p0 + s*u inside the rectangle |x| <= hx, |y| <= hy."""
    s0, s1 = -1e9, 1e9
    for k, h in ((0, hx), (1, hy)):
        if abs(u[k]) < 1e-12:
            if abs(p0[k]) > h:
                return 0.0, 0.0
            continue
        a, b = (-h - p0[k]) / u[k], (h - p0[k]) / u[k]
        s0, s1 = max(s0, min(a, b)), min(s1, max(a, b))
    return s0, s1

