"""behavior_tree.py — the paper's behaviour-tree baseline (Sec. III-A) and a privileged scripted expert.

Owns: `bt_action` (the BT as a plain function of the 27-D state, for teaching), `BehaviorTree` (the same as a
policy object), `ScriptedExpert` (sim only: reads the box geometry through env.unwrapped.privileged() to pick a
safe grasp point; used for demonstrations and as `evaluate.py --policy expert`).
It must not touch the env's internals beyond privileged() and the observation.

Actions are start-frame deltas: [dx, dy, dz] x 2 cm, [rx, ry, rz] MRP x 0.025, suction; +z = down towards the box.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import ACTION_SCALE_POS, ACTION_SCALE_ROT, STATE_LAYOUT

# ------------------------------------------------------------------------------------ behaviour tree
DOWN = np.array([0, 0, 1, 0, 0, 0, 0], dtype=np.float32)   # full-speed descent, 2 cm/step (reference §10)
UP = np.array([0, 0, -1, 0, 0, 0, 0], dtype=np.float32)
SUCK = np.array([0, 0, 1, 0, 0, 0, 1], dtype=np.float32)   # keep pushing down while sucking
CONTACT_FORCE_N = -3.0      # state[11] (force z, N, x1) below this = contact; contact pushes the tool back (< 0)
STATUS_GRIPPED = 0.5        # state[8] (grip status) above this = object attached
STATUS_EMPTY = -0.5         # state[8] below this = sucking with nothing attached
N_UP, N_SIDE, N_SUCK = 4, 6, 3   # failed grip: 4x up then 6x a random unit xy step; contact: 3x suck
I_PRESSURE = STATE_LAYOUT["gripper"].start      # 27-D state index of the pressure register (7)
I_STATUS = STATE_LAYOUT["gripper"].start + 1      # ... of the grip status (8)
I_FORCE_Z = STATE_LAYOUT["force"].start + 2       # ... of the force's z (start frame, N) (11)


@dataclass
class BTMemory:
    """What the tree remembers between steps: queued actions (returned first) and the latched 'gripped'."""
    queue: list = field(default_factory=list)
    gripped: bool = False


def _retry_queue(rng: np.random.Generator) -> list:
    """A failed grip: 4x up, then 6x one random unit xy direction (reference: uniform in a square, normalised)."""
    d = rng.random(2) - 0.5
    d = d / max(np.linalg.norm(d), 1e-9)
    side = np.array([d[0], d[1], 0, 0, 0, 0, 0], dtype=np.float32)
    return [UP.copy() for _ in range(N_UP)] + [side.copy() for _ in range(N_SIDE)]


def bt_action(state: np.ndarray, memory: BTMemory, rng: np.random.Generator,
              retry_lost_grip: bool = False) -> np.ndarray:
    """One tick of the paper's behaviour tree (Sec. III-A, reference §10), on the 27-D state. Mutates `memory`.
    1. a queued action is returned first; 2. grip status > 0.5 -> up (latched); 3. force z < -3 N (contact):
    status < -0.5 (sucking, nothing attached) -> queue 4x up then 6x a random unit xy direction, else queue
    3x suck; 4. otherwise down.
    Default: the public code's latch (once gripped, up for good) — the code that produced the paper's BT numbers.
    `retry_lost_grip=True` follows the paper's prose (Sec. III-A: "moves up and is finished if the grasp is still
    active, else it ascends, changes its position randomly in the XY-plane and reattempts"): a grip lost on the
    way up (status back <= 0.5, e.g. a leaky seal over a zip tie letting go) counts as a failed grip -> the retry."""
    state = np.asarray(state, dtype=np.float32).reshape(-1)
    if memory.queue:
        return memory.queue.pop(0).copy()
    gripped_now = state[I_STATUS] > STATUS_GRIPPED
    if memory.gripped and not gripped_now and retry_lost_grip:
        memory.gripped = False                          # the grasp was lost on the lift: re-attempt elsewhere
        memory.queue = _retry_queue(rng)
        return memory.queue.pop(0).copy()
    if memory.gripped or gripped_now:
        memory.gripped = True
        return UP.copy()
    if state[I_FORCE_Z] < CONTACT_FORCE_N:
        memory.queue = _retry_queue(rng) if state[I_STATUS] < STATUS_EMPTY else [SUCK.copy() for _ in range(N_SUCK)]
        return memory.queue.pop(0).copy()
    return DOWN.copy()


class BehaviorTree:
    """The BT as a policy: reset(seed) re-seeds the retry directions and clears the memory; act(obs) reads
    obs["state"]. `retry_lost_grip=True` re-attempts after a grip lost on the lift (paper III-A; see bt_action)."""
    obs_keys = ("state",)

    def __init__(self, seed: int | None = None, retry_lost_grip: bool = False):
        self.seed = seed
        self.retry_lost_grip = retry_lost_grip
        self.reset(seed)

    def reset(self, seed: int | None = None):
        self.rng = np.random.default_rng(self.seed if seed is None else seed)
        self.memory = BTMemory()

    def act(self, obs: dict) -> np.ndarray:
        if "state" not in obs:
            raise ValueError(f"BehaviorTree needs obs['state'] (27-D), got keys {sorted(obs)}")
        return bt_action(obs["state"], self.memory, self.rng, self.retry_lost_grip)


# ------------------------------------------------------------------------------------- scripted expert
TIE_HALF_WIDTH = 0.0045      # m: half of a 4.8 mm strap plus its ~7 mm locking head (sim.md §5), conservative
GRID_STEP = 0.004            # m, candidate spacing on the top face
HOVER = 0.015                # m above the chosen point (along the top's normal) before the final descent
PRESS = 0.003                # m, descent target below the top face (a light press seals the lip)
SLOW_ZONE = 0.02             # m above the face: descend at half speed there (keeps the contact force low)
ALIGN_TOL_POS = 0.003        # m, hover reached
ALIGN_TOL_ROT = np.deg2rad(1.5)
SUCK_STEPS = 8               # steps of sucking before a grasp attempt counts as failed
RETRY_UP = 0.03              # m to back off along the normal after a failed attempt
EXCLUDE_R = 0.02             # m, a failed point excludes candidates this close
SEALED_REGISTER = (0.1, 0.9)  # pressure register of a real seal: abs 10..88 kPa (< -12 kPa relative)
HOLD_REGISTER = 0.5          # lift once the register reads < 0.5 (abs < 49 kPa: near the -60 kPa setpoint) ...
HOLD_STEPS = 6               # ... or after this many steps of holding still
LIFT_SPEED = (0.3, 0.6, 1.0)  # lift speed ramp (fraction of 2 cm/step): a jerk tears heavy boxes off the cup
CLEAR_ENOUGH = 0.012         # m of rim clearance beyond which the expert prefers points nearer the centre


def _unit(v):
    return v / max(np.linalg.norm(v), 1e-12)


def _scaled(v, scale):
    """v / scale, scaled down uniformly (direction kept) so that max |component| <= 1."""
    a = np.asarray(v, dtype=np.float64) / scale
    m = np.max(np.abs(a))
    return a / m if m > 1 else a


def safe_grasp_points(box, cup_radius: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate cup centres (N, 2) on the top face (box-top frame: origin at the top's centre, axes box x/y) and
    their clearance (N,) m: the distance from the cup's rim to the nearest edge, zip tie, hole or dent crease.
    Only points with clearance > margin are returned, best first (clearance up to 12 mm, then centre distance)."""
    sx, sy = box.size[0], box.size[1]
    xs = np.arange(-sx / 2, sx / 2 + 1e-9, GRID_STEP)
    ys = np.arange(-sy / 2, sy / 2 + 1e-9, GRID_STEP)
    p = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)    # (N, 2)
    clear = np.minimum(sx / 2 - np.abs(p[:, 0]), sy / 2 - np.abs(p[:, 1])) - cup_radius   # edges
    for off, yaw_deg in box.zip_ties:
        yaw = np.deg2rad(yaw_deg)
        normal = np.array([-np.sin(yaw), np.cos(yaw)])                    # strap along (cos, sin), offset along normal
        clear = np.minimum(clear, np.abs(p @ normal - off) - TIE_HALF_WIDTH - cup_radius)
    if box.hole is not None:
        cx, cy, w, h = box.hole
        dx = np.maximum(np.abs(p[:, 0] - cx) - w / 2, 0)                 # distance to the rectangle (0 inside)
        dy = np.maximum(np.abs(p[:, 1] - cy) - h / 2, 0)
        clear = np.minimum(clear, np.hypot(dx, dy) - cup_radius)
    if box.dent > 0:
        clear = np.minimum(clear, _dent_clearance(box, p) - cup_radius)
    ok = clear > margin
    p, clear = p[ok], clear[ok]
    # best first: clearance up to CLEAR_ENOUGH (1 mm bins), then nearest the centre (less tipping torque)
    order = np.lexsort((np.linalg.norm(p, axis=1), -np.round(np.minimum(clear, CLEAR_ENOUGH), 3)))
    return p[order], clear[order]


def _dent_clearance(box, p: np.ndarray) -> np.ndarray:
    """Distance (N,) from the creases of a dented top. The env builds it as 3x3 flat tiles (centre lowered by the
    dent, edge-middles by half of it, corners full height); each tile is flat, the steps between them leak."""
    tx, ty = box.size[0] / 3, box.size[1] / 3                        # tile size; borders at +-t/2
    return np.minimum(np.abs(np.abs(p[:, 0]) - tx / 2), np.abs(np.abs(p[:, 1]) - ty / 2))


def surface_drop(box, p: np.ndarray) -> np.ndarray:
    """How far (N,) m the top surface at p (N, 2) lies below the nominal top: the dented 3x3 tiles (see above)."""
    if box.dent <= 0:
        return np.zeros(len(p))
    mid = (np.abs(p[:, 0]) < box.size[0] / 6).astype(int) + (np.abs(p[:, 1]) < box.size[1] / 6).astype(int)
    return box.dent * np.array([0.0, 0.5, 1.0])[mid]


class ScriptedExpert:
    """Privileged expert (sim only): chooses a safe top-face point (clear of edges, ties, holes and dent creases by
    more than cup radius + margin; most clearance up to 12 mm, then nearest the top's centre), moves there in the
    start frame, turns the cup axis onto the top's normal, descends until contact, sucks, waits for the vacuum,
    lifts; on a failed or lost grip it releases, backs off and tries the next safe point at least 2 cm away.
    Deterministic given the env state (the seed is accepted for the policy contract; its BT fallback uses it)."""
    obs_keys = ("state",)

    def __init__(self, env, seed: int | None = None, margin: float = 0.004):
        if not hasattr(env.unwrapped, "privileged"):
            raise ValueError("ScriptedExpert needs the sim env (env.unwrapped.privileged()); the real robot has none")
        self.env, self.seed, self.margin = env, seed, margin
        self.reset(seed)

    def reset(self, seed: int | None = None):
        self.phase, self.failed, self.t_phase = "plan", [], 0
        self._bt = BehaviorTree(self.seed if seed is None else seed)   # only if no safe point exists at all

    # -- geometry (world frame, z up) --
    def _top(self, pr):
        """Top-face centre (3,), its rotation (box axes; z = outward normal), from the privileged box pose."""
        box, rb = pr["box"], R.from_quat(pr["box_quat"])
        return np.asarray(pr["box_pos"]) + rb.apply([0, 0, box.size[2] / 2]), rb

    def _plan(self, pr) -> bool:
        box = pr["box"]
        centre, rb = self._top(pr)
        for margin in (self.margin, self.margin / 2, 0.0):
            pts, _ = safe_grasp_points(box, pr["cup_radius"], margin)
            for f in self.failed:
                pts = pts[np.linalg.norm(pts - f, axis=1) > EXCLUDE_R]
            if len(pts):
                break
        if not len(pts):
            return False
        self.uv = pts[0]
        drop = surface_drop(box, self.uv[None])[0]                          # dented tiles sit lower
        self.point = centre + rb.apply([self.uv[0], self.uv[1], -drop])      # world, on the top face
        self.normal = rb.apply([0, 0, 1.0])                                  # outward, up-ish
        return True

    def _desired_rot(self, pr) -> R:
        """Tool orientation with its approach axis (+z) along -normal, reached by the smallest turn from the start."""
        rs = R.from_quat(pr["start_quat"])
        z = rs.apply([0, 0, 1.0])
        want = -self.normal
        axis = np.cross(z, want)
        ang = np.arctan2(np.linalg.norm(axis), np.dot(z, want))
        if ang < np.deg2rad(2.0):
            return rs
        return R.from_rotvec(_unit(axis) * ang) * rs

    def _action(self, pr, pos_target, rot_target: R, suction: float, max_speed: float = 1.0) -> np.ndarray:
        rs = R.from_quat(pr["start_quat"])
        e_pos = rs.inv().apply(np.asarray(pos_target) - np.asarray(pr["tool_pos"]))   # start frame
        a = np.zeros(7, dtype=np.float32)
        a[:3] = _scaled(e_pos, ACTION_SCALE_POS) * max_speed
        r_err = rot_target * R.from_quat(pr["tool_quat"]).inv()               # world-frame turn still to do
        rv = rs.inv().apply(r_err.as_rotvec())                                # in start-frame axes
        a[3:6] = _scaled(R.from_rotvec(rv).as_mrp(), ACTION_SCALE_ROT)
        a[6] = suction
        return a

    def _height(self, pr) -> float:
        """Cup lip height above the chosen point's top-face plane (m, along the normal)."""
        return float(np.dot(np.asarray(pr["tool_pos"]) - self.point, self.normal))

    def _rot_err(self, pr, rot_target: R) -> float:
        return float((rot_target * R.from_quat(pr["tool_quat"]).inv()).magnitude())

    def act(self, obs: dict) -> np.ndarray:
        """phases: plan -> approach (hover over the point, cup turned to the top's normal) -> descend -> suck ->
        hold (vacuum builds) -> lift; a failed seal or a lost grip -> retry (release, back off) -> plan."""
        pr = self.env.unwrapped.privileged()
        state = np.asarray(obs["state"], dtype=np.float32)
        status, fz = float(state[I_STATUS]), float(state[I_FORCE_Z])
        self.t_phase += 1
        if self.phase == "plan":
            if not self._plan(pr):
                return self._bt.act(obs)                                     # no safe point: behave like the BT
            self.rot = self._desired_rot(pr)
            self._go("approach")
        if self.phase in ("approach", "descend", "suck") and status > STATUS_GRIPPED and SEALED_REGISTER[0] < \
                state[I_PRESSURE] < SEALED_REGISTER[1]:
            self._go("hold")                                                  # real vacuum, not just a leak
        if self.phase == "hold":                                              # let the vacuum build before lifting
            if state[I_PRESSURE] < HOLD_REGISTER or self.t_phase > HOLD_STEPS:
                self._go("lift")
            elif status <= STATUS_GRIPPED:
                self.failed.append(self.uv.copy())
                self._go("retry")
            else:
                return self._action(pr, pr["tool_pos"], self.rot, 1.0)
        if self.phase == "approach":
            hover = self.point + self.normal * HOVER
            if (np.linalg.norm(np.asarray(pr["tool_pos"]) - hover) < ALIGN_TOL_POS
                    and self._rot_err(pr, self.rot) < ALIGN_TOL_ROT) or self.t_phase > 25:
                self._go("descend")
            else:
                return self._action(pr, hover, self.rot, 0.0)
        if self.phase == "descend":
            h = self._height(pr)
            if fz < CONTACT_FORCE_N or h < 0.001 or self.t_phase > 15:
                self._go("suck")
            else:
                speed = 0.5 if h < SLOW_ZONE else 1.0
                return self._action(pr, self.point - self.normal * PRESS, self.rot, 0.0, speed)
        if self.phase == "suck":
            if self.t_phase > SUCK_STEPS:
                self.failed.append(self.uv.copy())
                self._go("retry")
            else:
                return self._action(pr, self.point - self.normal * PRESS, self.rot, 1.0, 0.25)
        if self.phase == "lift":
            if status <= STATUS_GRIPPED and self.t_phase > 3:                 # grip lost on the way up
                self.failed.append(self.uv.copy())
                self._go("retry")
            else:
                up = np.asarray(pr["tool_pos"]) + np.array([0, 0, 0.05])
                return self._action(pr, up, self.rot, 0.0, LIFT_SPEED[min(self.t_phase, len(LIFT_SPEED) - 1)])
        if self.phase == "retry":
            back = self.point + self.normal * (HOVER + RETRY_UP)
            if self._height(pr) > HOVER + RETRY_UP - 0.005 or self.t_phase > 8:
                self._go("plan")
                return self.act(obs)
            return self._action(pr, back, self.rot, -1.0)
        raise RuntimeError(f"ScriptedExpert: unknown phase {self.phase!r}")

    def _go(self, phase: str):
        self.phase, self.t_phase = phase, 0
