"""shapes.py — the procedural shape data set, the project's ModelNet stand-in: labelled objects that say nothing
about seals, seen as the env sees a box.

Owns: the shape classes (`SHAPE_CLASSES`: box, cylinder, sphere, wedge, torus, compound = a union of 2-3 of the
others), their random size, pose and colour (`random_scene`, deterministic from a seed), a numpy sphere-tracing
ray-caster over the shapes' signed distance functions plus a floor plane (`cast`), and the three observations made
from it exactly as env.BoxPickEnv makes them: the two wrist cameras' metric depth with the D405 noise model
(sim.d405_noise) -> backend.depth_to_uint8 (128x128, capped at 20 cm), camera 1's RGB (128x128x3), and the voxel
grid: both cameras rendered at sim.VOXEL_RENDER_PX, deprojected into the tool frame and binned by backend.voxelize
(50x50x40 voxels of 2 mm). The camera model (intrinsics, each camera's pose in the tool frame, the per-pixel rays)
is sim.SimBackend's own (`camera_model`), read once from the URDF.

Why a ray-caster and not pybullet's TinyRenderer: a torus, a wedge and a union need no meshes, every pixel is exact
(no z-buffer quantisation), and there is no robot to place; measured speed in docs/PRETRAINING.md.
Does NOT own: the classifiers and their training (pretrain.py), the encoders (encoders.py).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

import sim
from backend import IMG, VOXEL_SHAPE, depth_to_uint8, load_boxes, voxelize

SHAPE_CLASSES = ("box", "cylinder", "sphere", "wedge", "torus", "compound")
PRIMITIVES = SHAPE_CLASSES[:-1]
SIZE_RANGE = (0.018, 0.040)   # m, bounding radius of an object (the grid is 10 x 10 x 8 cm)
CENTRE_XY = 0.012             # m, object centre within +-this of the cup axis (tool x/y)
TOP_Z = (0.005, 0.035)        # m, nearest point of the object along the approach axis, in front of the lip
FLOOR_TILT = np.radians(10.0)  # the floor's normal within this of the approach axis
FLOOR_RGB = (0.42, 0.42, 0.40)  # the sim's floor tile colour
HIT_EPS = 2e-4                # m, sphere tracing stops this close to a surface
MAX_MARCH = 64                # sphere-tracing iterations


@dataclass(frozen=True)
class Primitive:
    """One solid in the tool frame. kind in PRIMITIVES; dims (m): box / wedge: half extents (hx, hy, hz) (a wedge is
    the box cut by its x-z diagonal plane); cylinder: (radius, half height) about its z; sphere: (radius,); torus:
    (ring radius, tube radius) about its z. pos (3,) m and rot (3, 3) object -> tool frame."""
    kind: str
    dims: tuple
    pos: tuple
    rot: tuple

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) tool-frame points -> (N,) signed distance (a lower bound for the wedge), m."""
        q = (p - np.asarray(self.pos, np.float32)) @ np.asarray(self.rot, np.float32)   # into the object frame
        d = self.dims
        if self.kind in ("box", "wedge"):
            h = np.asarray(d, np.float32)
            e = np.abs(q) - h
            out = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
            if self.kind == "wedge":                  # keep the half below the plane x/hx + z/hz = 0
                plane = (q[:, 0] * h[2] + q[:, 2] * h[0]) / np.hypot(h[0], h[2])
                out = np.maximum(out, plane)
            return out
        if self.kind == "sphere":
            return np.linalg.norm(q, axis=1) - d[0]
        rho = np.hypot(q[:, 0], q[:, 1])
        if self.kind == "cylinder":
            e = np.stack([rho - d[0], np.abs(q[:, 2]) - d[1]], 1)
            return np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
        if self.kind == "torus":
            return np.hypot(rho - d[0], q[:, 2]) - d[1]
        raise ValueError(f"Primitive: kind must be one of {', '.join(PRIMITIVES)}, got {self.kind!r}")


@dataclass(frozen=True)
class Scene:
    """An object (a union of primitives, one colour) on a floor plane n . p = floor_d (tool frame, n towards the
    lip's side is -n), and its class."""
    label: str
    prims: tuple
    color: tuple
    floor_n: tuple
    floor_d: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.min(np.stack([pr.sdf(p) for pr in self.prims]), axis=0)


def _primitive(kind: str, radius: float, rng: np.random.Generator, pos=(0.0, 0.0, 0.0)) -> Primitive:
    """A primitive of `kind` whose bounding sphere has about `radius`, random proportions and orientation."""
    rot = Rotation.random(random_state=rng).as_matrix()
    a = rng.uniform(0.35, 1.0, 3)
    if kind in ("box", "wedge"):
        dims = tuple(radius * a / np.linalg.norm(a) * 1.6)
    elif kind == "cylinder":
        r, h = radius * rng.uniform(0.35, 0.95), radius * rng.uniform(0.3, 0.95)
        dims = (r, h)
    elif kind == "sphere":
        dims = (radius * rng.uniform(0.6, 1.0),)
    else:                                             # torus: ring + tube <= radius
        tube = radius * rng.uniform(0.15, 0.4)
        dims = (radius - tube, tube)
    return Primitive(kind, tuple(float(x) for x in dims), tuple(float(x) for x in pos),
                     tuple(map(tuple, rot.astype(float))))


def random_scene(rng: np.random.Generator, label: str | None = None) -> Scene:
    """A random object of class `label` (random when None) with random size, pose and colour, on a floor that it
    touches (or sinks into a little), its nearest point TOP_Z in front of the lip, near the cup axis."""
    label = SHAPE_CLASSES[rng.integers(len(SHAPE_CLASSES))] if label is None else label
    if label not in SHAPE_CLASSES:
        raise ValueError(f"random_scene: label must be one of {', '.join(SHAPE_CLASSES)}, got {label!r}")
    radius = rng.uniform(*SIZE_RANGE)
    if label == "compound":                           # 2-3 primitives of random kinds, overlapping
        n = int(rng.integers(2, 4))
        parts = [_primitive(PRIMITIVES[rng.integers(len(PRIMITIVES))], radius * rng.uniform(0.45, 0.7), rng,
                            rng.uniform(-0.5, 0.5, 3) * radius) for _ in range(n)]
    else:
        parts = [_primitive(label, radius, rng)]
    # move the union so that its nearest point along tool z is at a random TOP_Z, centre near the axis
    probe = np.concatenate([_surface_probe(p) for p in parts])
    shift = np.array([*rng.uniform(-CENTRE_XY, CENTRE_XY, 2), rng.uniform(*TOP_Z) - probe[:, 2].min()])
    parts = [Primitive(p.kind, p.dims, tuple(float(x) for x in np.asarray(p.pos) + shift), p.rot) for p in parts]
    probe = probe + shift
    tilt = Rotation.from_rotvec(np.r_[rng.uniform(-1, 1, 2), 0.0] * FLOOR_TILT / np.sqrt(2)).apply([0.0, 0.0, 1.0])
    floor_d = float((probe @ tilt).max() - rng.uniform(0.0, 0.2) * radius)
    color = tuple(float(c) for c in rng.uniform(0.15, 0.95, 3))
    return Scene(label, tuple(parts), color, tuple(float(x) for x in tilt), floor_d)


def _surface_probe(p: Primitive, n: int = 400) -> np.ndarray:
    """Points on (near) the primitive's surface, tool frame: a deterministic Fibonacci sphere of its bounding radius
    pulled onto the surface by a few SDF-gradient steps (for placing it, not for drawing)."""
    i = np.arange(n) + 0.5
    phi, th = np.arccos(1 - 2 * i / n), np.pi * (1 + 5 ** 0.5) * i
    r = float(np.linalg.norm(p.dims)) + 0.005
    x = (np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1) * r
         + np.asarray(p.pos)).astype(np.float32)
    for _ in range(12):
        x = x - p.sdf(x)[:, None] * _grad(p.sdf, x)
    return x


def _grad(f, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """Unit gradient of a scalar field f at points x (N, 3), central differences."""
    g = np.stack([f(x + e) - f(x - e) for e in np.eye(3, dtype=np.float32) * h], 1)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


# ---------------------------------------------------------------------------------------------- rendering
@functools.lru_cache(maxsize=1)
def camera_model() -> tuple:
    """The wrist cameras as the sim has them, per camera: position (3,), rotation (3, 3) in the tool frame (from the
    URDF) and {res: unit-z-depth rays (res*res, 3) in the tool frame} for the 128 px images and the
    sim.VOXEL_RENDER_PX point-cloud renders: sim.SimBackend's own cam_in_tool and _cam_setup, read from one backend
    that is closed again. depth * ray + position is the sim's deprojection."""
    b = sim.SimBackend(load_boxes("seen")[:1])
    try:
        rays = {res: b._cam_setup(res)[1] for res in (IMG, sim.VOXEL_RENDER_PX)}
        return tuple((np.asarray(p, np.float32), np.asarray(r, np.float32), {res: rays[res][k] for res in rays})
                     for k, (p, r) in enumerate(b.cam_in_tool))
    finally:
        b.close()


def camera_rays(res: int) -> tuple:
    """Per camera, the unit-z-depth rays (res*res, 3) in the tool frame at res px (128 or sim.VOXEL_RENDER_PX)."""
    return tuple(c[2][res] for c in camera_model())


def cast(scene: Scene, origin: np.ndarray, rays: np.ndarray, far: float = sim.CAM_FAR) -> tuple:
    """Sphere-trace rays (N, 3) (any length; the returned depth is in units of each ray's length, i.e. z-depth for
    the unit-z-depth camera rays) from origin (3,) against the object and the floor. Returns (depth (N,) float32,
    0 = nothing within `far`; what (N,) int8: 0 nothing, 1 object, 2 floor; unit normals (N, 3))."""
    o = np.asarray(origin, np.float32)
    scale = np.linalg.norm(rays, axis=1).astype(np.float32)
    d = rays / scale[:, None]
    n_f = np.asarray(scene.floor_n, np.float32)
    denom = d @ n_f
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(denom > 1e-6, (scene.floor_d - o @ n_f) / denom, np.inf).astype(np.float32)
    t_obj = np.full(len(d), np.inf, np.float32)
    t = np.zeros(len(d), np.float32)
    live = np.arange(len(d))
    for _ in range(MAX_MARCH):                        # sphere tracing, on the rays still marching
        dist = scene.sdf(o + t[live, None] * d[live])
        hit = dist < HIT_EPS
        t_obj[live[hit]] = t[live[hit]]
        t[live] += dist
        keep = ~hit & (t[live] < np.minimum(t_floor[live], far * scale[live]))
        live = live[keep]
        if not len(live):
            break
    t_hit = np.minimum(t_obj, t_floor)
    what = np.where(t_obj <= t_floor, 1, 2).astype(np.int8)
    depth = t_hit / scale
    ok = np.isfinite(t_hit) & (depth <= far)
    what[~ok] = 0
    normal = np.zeros_like(d)
    obj = what == 1
    if obj.any():
        normal[obj] = _grad(scene.sdf, o + t_obj[obj, None] * d[obj])
    normal[what == 2] = n_f
    return np.where(ok, depth, 0.0).astype(np.float32), what, normal


def render(scene: Scene, keys=("voxel", "depth", "rgb"), rng: np.random.Generator | None = None,
           camera_noise: float = 1.0) -> dict:
    """The env's observations of `scene` (only `keys`): depth (2, 128, 128, 1) uint8 (both cameras, D405 noise at
    camera_noise, then depth_to_uint8's 20 cm cap), rgb (128, 128, 3) uint8 (camera 1; Lambert shading, light from
    the camera), voxel (50, 50, 40) uint8 (both cameras at sim.VOXEL_RENDER_PX, noisy, deprojected, voxelize)."""
    rng = np.random.default_rng(0) if rng is None else rng
    cams, out = camera_model(), {}
    if "depth" in keys or "rgb" in keys:
        zs = []
        for k in ((0, 1) if "depth" in keys else (0,)):
            rays = camera_rays(IMG)[k]
            z, what, normal = cast(scene, cams[k][0], rays)
            if k == 0 and "rgb" in keys:
                out["rgb"] = _shade(scene, rays, what, normal).reshape(IMG, IMG, 3)
            zs.append(sim.d405_noise(z.reshape(IMG, IMG), rng, camera_noise))
        if "depth" in keys:
            out["depth"] = depth_to_uint8(np.stack(zs))[..., None]
    if "voxel" in keys:
        res, pts = sim.VOXEL_RENDER_PX, []
        for k in (0, 1):
            rays = camera_rays(res)[k]
            z = sim.d405_noise(cast(scene, cams[k][0], rays)[0].reshape(res, res), rng, camera_noise).reshape(-1)
            idx = np.flatnonzero(z)
            pts.append(z[idx, None] * rays[idx] + cams[k][0])
        out["voxel"] = voxelize(pts)
    return out


def _shade(scene: Scene, rays: np.ndarray, what: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(N,) hits -> (N, 3) uint8: albedo * (0.3 ambient + 0.7 |n . light|), light along the ray; black = nothing."""
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    lam = 0.3 + 0.7 * np.abs(np.sum(normal * d, axis=1))
    albedo = np.where((what == 1)[:, None], np.asarray(scene.color, np.float32), np.asarray(FLOOR_RGB, np.float32))
    rgb = np.where((what > 0)[:, None], albedo * lam[:, None], 0.0)
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def make_dataset(samples: int, key: str, seed: int = 0, classes=SHAPE_CLASSES, camera_noise: float = 1.0,
                 progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """`samples` observations `key` (voxel | depth | rgb) of random scenes, class i % len(classes) for sample i (so
    the classes are balanced), sample i drawn from np.random.default_rng([seed, i]): the same seed gives the same
    data, and sample i does not depend on how many there are. Returns (N, *obs shape) uint8, labels (N,) int64."""
    if key not in ("voxel", "depth", "rgb"):
        raise ValueError(f"make_dataset: key must be voxel, depth or rgb, got {key!r}")
    if samples < 1:
        raise ValueError(f"make_dataset: samples must be >= 1, got {samples}")
    shape = {"voxel": VOXEL_SHAPE, "depth": (2, IMG, IMG, 1), "rgb": (IMG, IMG, 3)}[key]
    x = np.zeros((samples, *shape), np.uint8)
    y = np.arange(samples, dtype=np.int64) % len(classes)
    for i in tqdm(range(samples), desc=f"shapes {key}", disable=not progress):
        rng = np.random.default_rng([seed, i])
        x[i] = render(random_scene(rng, classes[y[i]]), (key,), rng, camera_noise)[key]
    return x, y

