"""backend.py — what BoxPickEnv and its backends (sim.py, real_robot.py) share; it imports neither of them.

Owns: the timing, action and observation constants of the contract (paper Sec. IV-A..C, V; reference
voxel-serl.md §2, §5), the 27-D state layout, the box specs and box sets (`BoxSpec`, `BOX_SETS`, `load_boxes`;
`parse_env_kw` for the scripts' --env-kw), the sensor helpers both backends use (`depth_to_uint8`, `deproject`,
`voxelize`, `pressure_register`, `grip_status`) and the `Backend` interface that env.py drives. Imports only numpy and
controller.py.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields

import numpy as np

from controller import RobotState

HZ = 10                       # policy rate, Hz (paper IV-A)
CONTROL_HZ = 100              # impedance controller rate, Hz (paper IV-A)
MAX_STEPS = 100               # steps per episode (10 s; paper V)
ACTION_SCALE_POS = 0.02       # m per unit action (voxel-serl ACTION_SCALE[0])
ACTION_SCALE_ROT = 0.1 / 4    # MRP per unit action (ACTION_SCALE[1] / 4 -> ~0.1 rad)

IMG = 128                     # camera resolution (paper V)
DEPTH_CAP_M = 0.20            # depth observation cap (paper V)
VOXEL_SIZE = 0.002            # m (paper V: 50x50x40 voxels of 2 mm)
VOXEL_SHAPE = (50, 50, 40)
FUSED_Z_IN_TOOL = -0.085      # m, the fused camera frame sits 8.5 cm behind the lip along the approach axis
VOXEL_LO = np.array([-0.05, -0.05, 0.075 + FUSED_Z_IN_TOOL])  # tool frame (fused-frame bounds 0.075..0.155, §5)

# state layout (voxel-serl §2 "Flattened 27-D state": gymnasium Dict keys sorted alphabetically)
STATE_LAYOUT = {"action": slice(0, 7), "gripper": slice(7, 9), "force": slice(9, 12), "pos": slice(12, 15),
                "mrp": slice(15, 18), "torque": slice(18, 21), "lin_vel": slice(21, 24), "ang_vel": slice(24, 27)}
STATE_SCALE = {"force": 1.0, "pos": 100.0, "mrp": 10.0, "torque": 10.0, "lin_vel": 100.0, "ang_vel": 10.0}
OBS_KEYS = ("state", "rgb", "depth", "voxel")
STATE_DIM = 27               # length of the state vector (STATE_LAYOUT)
ACTION_DIM = 7               # [dx, dy, dz, MRP (3), suction]


# ---------------------------------------------------------------------------------------------------------------
# boxes
SURFACES = ("matte", "textureless", "dark", "glossy")   # BoxSpec.surface: how the D405 sees the top


@dataclass
class BoxSpec:
    """One box. size (x, y, z) m; color rgb 0..1; rigidity 1 rigid .. 0 very soft; zip_ties [(offset_m, yaw_deg)]:
    a strap across the top at that signed perpendicular offset from the top's centre and that angle from box x;
    hole (cx, cy, w, h) m on the top face relative to its centre, or None; dent: depth m of a concave dent in the top;
    tilt: degrees the box rests tilted (about its y axis, on a fixed wedge).
    The hard tier's fields (boxes_hard.json; docs/SIM.md): surface: how the D405 sees the top ("matte"; "textureless",
    "dark", "glossy": depth holes, flying pixels at its edges, glossy: also wrong depths); tapes [(offset_m, yaw_deg,
    width_m, thickness_m)]: glossy packing tape across the top (a 0.2-0.5 mm step at its edges, depth holes on it);
    labels [(cx, cy, w, h, thickness_m)]: paper labels (a step at their edges); wrinkles: m, the height range of a
    wrinkled soft top (5 x 3 flat tiles, the centre one at full height); neighbor_gap: m, a second box like this one
    beside its +x face this far away (None: none); start_shift (dx, dy) m: the start estimate off the top's centre
    (box axes), e.g. towards the gap; start_error (xy_m, deg): this box's start error, uniform +-xy and +-deg per axis
    (None: the env's)."""
    name: str
    size: tuple
    mass: float = 0.5
    color: tuple = (0.72, 0.55, 0.35)
    friction: float = 0.6
    rigidity: float = 1.0
    zip_ties: list = field(default_factory=list)
    hole: tuple | None = None
    dent: float = 0.0
    tilt: float = 0.0
    surface: str = "matte"
    tapes: list = field(default_factory=list)
    labels: list = field(default_factory=list)
    wrinkles: float = 0.0
    neighbor_gap: float | None = None
    start_shift: tuple | None = None
    start_error: tuple | None = None

    def __post_init__(self):
        """Every field checked (finite numbers, the right count, in range): a bad one is one ValueError naming it.
        The number fields keep the values given; size, color, zip_ties and hole become float tuples."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"BoxSpec: name must be a non-empty string, got {self.name!r}")
        self.size = self._numbers("size", self.size, 3, "3 numbers (x, y, z) m")
        self.color = self._numbers("color", self.color, 3, "3 numbers (r, g, b) in 0..1")
        ties = self.zip_ties
        if isinstance(ties, (str, bytes, dict)) or not hasattr(ties, "__iter__"):
            raise ValueError(f"BoxSpec {self.name!r}: zip_ties must be a list of [offset_m, yaw_deg] pairs, "
                             f"got {ties!r}")
        self.zip_ties = [self._numbers("zip_ties", t, 2, "a list of [offset_m, yaw_deg] pairs") for t in ties]
        if self.hole is not None:
            self.hole = self._numbers("hole", self.hole, 4, "(cx, cy, w, h) m or null")
        for key in ("mass", "friction", "rigidity", "dent", "tilt"):
            self._number(key, getattr(self, key))
        ranges = (("size", min(self.size) > 0, "3 positive numbers"),
                  ("color", all(0.0 <= c <= 1.0 for c in self.color), "(r, g, b), each in 0..1"),
                  ("hole", self.hole is None or min(self.hole[2:]) > 0, "(cx, cy, w, h) with w, h > 0"),
                  ("mass", self.mass > 0, "> 0"), ("friction", self.friction >= 0, ">= 0"),
                  ("rigidity", 0.0 <= self.rigidity <= 1.0, "in 0..1 (1 rigid .. 0 very soft)"),
                  ("dent", self.dent >= 0, ">= 0 (a depth, m)"))
        for key, ok, what in ranges:
            if not ok:
                raise ValueError(f"BoxSpec {self.name!r}: {key} must be {what}, got {getattr(self, key)}")
        if self.hole is not None and self.dent > 0:
            raise ValueError(f"BoxSpec {self.name!r}: a box has either a hole or a dent, not both")
        self._check_hard()

    def _check_hard(self):
        """The hard tier's fields: each checked, one ValueError naming the field and what it must be."""
        if self.surface not in SURFACES:
            raise ValueError(f"BoxSpec {self.name!r}: surface must be one of {', '.join(SURFACES)}, "
                             f"got {self.surface!r}")
        for key, n, what in (("tapes", 4, "[offset_m, yaw_deg, width_m, thickness_m]"),
                             ("labels", 5, "[cx, cy, w, h, thickness_m]")):
            v = getattr(self, key)
            if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__iter__"):
                raise ValueError(f"BoxSpec {self.name!r}: {key} must be a list of {what}, got {v!r}")
            items = [self._numbers(key, t, n, f"a list of {what}") for t in v]
            for t in items:
                if not (t[-2] > 0 and 0 < t[-1] <= 0.002 and (key == "tapes" or t[2] > 0)):
                    raise ValueError(f"BoxSpec {self.name!r}: {key} entry {list(t)}: width/size > 0 and a thickness "
                                     f"in (0, 0.002] m")
            setattr(self, key, items)
        self._number("wrinkles", self.wrinkles)
        if not 0 <= self.wrinkles <= 0.005:
            raise ValueError(f"BoxSpec {self.name!r}: wrinkles must be a height range in 0..0.005 m, "
                             f"got {self.wrinkles}")
        if self.wrinkles > 0 and (self.hole is not None or self.dent > 0):
            raise ValueError(f"BoxSpec {self.name!r}: a wrinkled top has no hole or dent")
        if self.neighbor_gap is not None:
            self._number("neighbor_gap", self.neighbor_gap)
            if not 0 <= self.neighbor_gap <= 0.05 or self.tilt:
                raise ValueError(f"BoxSpec {self.name!r}: neighbor_gap must be in 0..0.05 m (or null), on an untilted "
                                 f"box, got {self.neighbor_gap}")
        if self.start_shift is not None:
            self.start_shift = self._numbers("start_shift", self.start_shift, 2, "(dx, dy) m or null")
            if max(abs(x) for x in self.start_shift) > 0.1:
                raise ValueError(f"BoxSpec {self.name!r}: start_shift must be within 0.1 m, got {self.start_shift}")
        if self.start_error is not None:
            self.start_error = self._numbers("start_error", self.start_error, 2, "(xy_m, deg) or null")
            if not (0 <= self.start_error[0] <= 0.05 and 0 <= self.start_error[1] <= 30):
                raise ValueError(f"BoxSpec {self.name!r}: start_error must be (xy in 0..0.05 m, angle in 0..30 deg), "
                                 f"got {self.start_error}")

    def _number(self, key: str, v, what: str = "a finite number", whole=None) -> float:
        """v as a float if it is a finite real number (not a bool, not a string), else a ValueError naming key."""
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValueError(f"BoxSpec {self.name!r}: {key} must be {what}, got {v if whole is None else whole!r}")
        return float(v)

    def _numbers(self, key: str, v, n: int, what: str) -> tuple:
        """v as a tuple of n finite floats, else a ValueError naming key and saying what it must be."""
        if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__len__") or len(v) != n:
            raise ValueError(f"BoxSpec {self.name!r}: {key} must be {what}, got {v!r}")
        return tuple(self._number(key, x, f"{what}, each finite", v) for x in v)


def _seen_set():
    B = BoxSpec
    return [
        B("brown_medium", (0.30, 0.22, 0.16), 0.8, (0.70, 0.52, 0.33), 0.6, 1.0),
        B("white_small", (0.18, 0.14, 0.10), 0.3, (0.92, 0.92, 0.90), 0.5, 0.9),
        B("zip_tie_cross", (0.26, 0.20, 0.14), 0.6, (0.62, 0.45, 0.30), 0.6, 1.0, [(0.0, 90.0)]),
        B("blue_flat", (0.32, 0.26, 0.10), 1.2, (0.25, 0.40, 0.70), 0.7, 1.0),
        B("dented_soft", (0.27, 0.27, 0.18), 0.5, (0.76, 0.60, 0.40), 0.6, 0.6, dent=0.012),
        B("zip_tie_offset", (0.30, 0.24, 0.16), 0.9, (0.55, 0.40, 0.28), 0.5, 1.0, [(0.012, 0.0), (0.0, 90.0)]),
        B("hole_top", (0.28, 0.22, 0.15), 0.5, (0.80, 0.66, 0.46), 0.6, 1.0, hole=(0.0, 0.0, 0.025, 0.02)),
        B("heavy_grey", (0.24, 0.20, 0.20), 1.6, (0.55, 0.55, 0.55), 0.8, 1.0),
        B("soft_light", (0.22, 0.18, 0.12), 0.2, (0.85, 0.75, 0.55), 0.4, 0.5),
        B("red_tall", (0.20, 0.20, 0.26), 1.0, (0.70, 0.20, 0.18), 0.6, 0.9),
    ]


def _unseen_set():
    B = BoxSpec
    return [
        B("green_large", (0.36, 0.28, 0.18), 1.1, (0.25, 0.55, 0.30), 0.6, 1.0),
        B("black_small", (0.16, 0.16, 0.12), 0.4, (0.12, 0.12, 0.12), 0.5, 0.9),
        B("tilted_15deg", (0.26, 0.20, 0.14), 0.6, (0.78, 0.62, 0.42), 0.9, 1.0, tilt=15.0),
        B("zip_tie_and_hole", (0.30, 0.24, 0.16), 0.7, (0.66, 0.50, 0.34), 0.6, 1.0, [(0.03, 0.0)],
          hole=(-0.01, -0.015, 0.03, 0.025)),
        B("yellow_angle_error", (0.24, 0.20, 0.14), 0.6, (0.90, 0.78, 0.20), 0.6, 1.0),
    ]


BOX_SETS = {"seen": _seen_set(), "unseen": _unseen_set()}


def parse_env_kw(text: str) -> dict:
    """The scripts' `--env-kw`: a JSON object of extra BoxPickEnv / backend kwargs ('' -> {}), else one ValueError."""
    if not text:
        return {}
    try:
        kw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--env-kw is not valid JSON ({e.msg} at char {e.pos}): {text!r}") from None
    if not isinstance(kw, dict):
        raise ValueError(f"--env-kw must be a JSON object, got {text!r}")
    return kw


def load_boxes(arg) -> list:
    """A set name ("seen" / "unseen"), a list of BoxSpec (or dicts), or a path to a JSON file holding a list of dicts
    with BoxSpec's keys. Bad input -> one ValueError/FileNotFoundError naming the file and the key."""
    if isinstance(arg, str) and arg in BOX_SETS:
        return [BoxSpec(**{f.name: getattr(b, f.name) for f in fields(BoxSpec)}) for b in BOX_SETS[arg]]
    if isinstance(arg, (list, tuple)):
        return [b if isinstance(b, BoxSpec) else _box_from_dict(b, "<list>") for b in arg]
    if isinstance(arg, (str, os.PathLike)):
        path = os.fspath(arg)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no such box file (and not a box set name: {sorted(BOX_SETS)})")
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: cannot read box JSON: {e}") from None
        if not isinstance(data, list) or not data:
            raise ValueError(f"{path}: expected a non-empty JSON list of box dicts")
        return [_box_from_dict(d, path, i) for i, d in enumerate(data)]
    raise ValueError(f"boxes: expected a set name {sorted(BOX_SETS)}, a list of BoxSpec or a JSON path, got {arg!r}")


def _box_from_dict(d, where, i=0) -> BoxSpec:
    known = {f.name for f in fields(BoxSpec)}
    if not isinstance(d, dict):
        raise ValueError(f"{where}: box {i} is not a dict")
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{where}: box {i}: unknown key {unknown[0]!r} (known: {sorted(known)})")
    for k in ("name", "size"):
        if k not in d:
            raise ValueError(f"{where}: box {i}: missing key {k!r}")
    try:
        return BoxSpec(**d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: box {i}: {e}") from None


# ---------------------------------------------------------------------------------------------------------------
# observation code shared by both backends
def depth_to_uint8(depth_m: np.ndarray, cap: float = DEPTH_CAP_M) -> np.ndarray:
    """Metric depth (m, 0 = invalid) -> uint8, near = bright, 0 = beyond the cap or invalid (voxel-serl §5)."""
    d = np.asarray(depth_m, np.float32)
    out = (cap - d) * (256.0 / cap)
    out = np.where((d > 0) & (d <= cap), np.clip(out, 0, 255), 0)
    return out.astype(np.uint8)


def deproject(depth_m: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H, W) metric z-depth -> (N, 3) float32 points in the camera frame (x right, y down, z forward); 0 = invalid."""
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float32)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1).astype(np.float32)


def voxelize(points_tool, lo=VOXEL_LO, size=VOXEL_SIZE, shape=VOXEL_SHAPE) -> np.ndarray:
    """Points (N, 3) or a list of such, in the TOOL frame (m) -> uint8 occupancy grid `shape` (0/1).
    Axis 0/1 = tool x/y, axis 2 = along the approach axis; index = floor((p - lo) / size) (voxel-serl §5)."""
    if isinstance(points_tool, (list, tuple)):
        pts = np.concatenate([np.asarray(p, np.float32).reshape(-1, 3) for p in points_tool], axis=0)
    else:
        pts = np.asarray(points_tool, np.float32).reshape(-1, 3)
    grid = np.zeros(shape, np.uint8)
    if len(pts) == 0:
        return grid
    q = (pts - np.asarray(lo, np.float32)) * np.float32(1.0 / size)
    ok = (q[:, 0] >= 0) & (q[:, 0] < shape[0]) & (q[:, 1] >= 0) & (q[:, 1] < shape[1]) \
        & (q[:, 2] >= 0) & (q[:, 2] < shape[2])
    idx = q[ok].astype(np.int32)  # non-negative here, so truncation == floor
    grid.reshape(-1)[(idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]] = 1
    return grid


def pressure_register(pressure_kpa: float) -> float:
    """EPick POS register semantics of the reference: abs_kPa/98 if abs_kPa < 99 else 0 (abs = 100 + relative)."""
    a = 100.0 + float(pressure_kpa)
    return a / 98.0 if a < 99.0 else 0.0


def grip_status(obj_status: int, pressure_kpa: float) -> float:
    """OBJ 0 -> -1, 1/2 -> +1, 3 -> 0; forced +1 when the pressure register > 0 (voxel-serl §2)."""
    s = (-1.0, 1.0, 1.0, 0.0)[int(obj_status)]
    return 1.0 if pressure_register(pressure_kpa) > 0 else s


# ---------------------------------------------------------------------------------------------------------------
# backend interface
class Backend:
    """What BoxPickEnv needs from a robot (sim or real). All poses in the robot base frame, SI units."""
    n_boxes: int

    def box_name(self, i: int) -> str: raise NotImplementedError
    def nominal_start(self, i: int, rng: np.random.Generator): raise NotImplementedError
    def reset(self, pos, quat) -> None: raise NotImplementedError
    def set_target(self, pos, quat) -> None: raise NotImplementedError
    def suction(self, cmd: float) -> None: raise NotImplementedError
    def advance(self, n_ticks: int) -> bool: raise NotImplementedError
    def state(self) -> RobotState: raise NotImplementedError
    def frames(self, need_rgb: bool, need_depth: bool, need_points: bool) -> dict: raise NotImplementedError
    def info(self) -> dict: raise NotImplementedError
    def close(self) -> None: pass


# BoxPickEnv's own keyword arguments; every other --env-kw key goes to the backend (test_all.py checks this against
# env.BoxPickEnv's signature). real_robot.py's CLI drops these when it builds a RealBackend without the env.
ENV_KWARGS = ("backend", "obs", "boxes", "render_mode", "seed", "rot_limit", "start_xy_error", "start_rot_error",
              "camera_noise", "perturb", "ft_tare_samples")
