"""seal.py — the suction cup's seal model, pure numpy on the ray hits (no pybullet): the cup and EPick constants,
the ray pattern (`seal_ray_pattern`), where each ray landed (`ray_kinds`), Dex-Net 3.0's seal criteria
(`classify_seal`) and the hold limit of a sealed cup (`hold_ratio`). sim.SimBackend casts the rays and re-exports
these names (sim.classify_seal, ...). Imports only numpy and backend.BoxSpec; the models are described in docs/SIM.md.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from backend import BoxSpec

# suction cup / EPick (sim.md §2, §6)
CUP_RADIUS = 0.015            # m, lip radius of the 30 mm cup: F = dP*A = 60 kPa * 7.07e-4 m^2 = 42 N
CUP_AREA = math.pi * CUP_RADIUS ** 2
VACUUM_MAX_KPA = -60.0        # EPick max-vacuum setpoint (relative kPa)
VACUUM_MIN_KPA = -10.0        # EPick min-vacuum ("object detected") threshold
PRESSURE_TAU_S = 0.10         # first-order lag of the pressure read-back (sim.md §6: 0.1-0.3 s)
GRIP_TIMEOUT_S = 1.0          # EPick grip timeout: no object by then -> gOBJ 3, pump off (sim choice)
# steady pressure while pumping without a seal: open leaks (nothing / edge / hole) stay above -1 kPa, i.e. the
# register reads 0 and the status -1 ("sucking, nothing"); partial seals (tie, tilt, crease) read weak vacuum
LEAK_KPA = {"no_contact": -0.3, "edge": -0.6, "hole": -0.8, "tilt": -4.0, "zip_tie": -6.0, "leak": -8.0}

# seal model (Dex-Net 3.0 after sim.md §2 "A pybullet ray-cast seal test"), for a rigid box; a softer box (rigidity r)
# loosens them: the plane and obstruction tolerances x (1 + 2 (1 - r)), the gap x (1 + (1 - r)), the angle below
SEAL_RING_N, SEAL_DISC_N = 24, 24   # rays on the ring just inside the lip / on a sunflower disc inside it
SEAL_RAY_REACH = 0.03         # m, each seal ray runs from this far above the lip plane to this far below it
SEAL_TOL_PLANE = 0.0010       # m, max ring residual from its best-fit plane
SEAL_ANGLE_DEG = 12.0         # max angle between the surface normal and the cup axis ...
SEAL_ANGLE_SOFT_DEG = 8.0     # ... plus this much on a very soft box (rigidity 0), linearly in 1 - rigidity
SEAL_GAP = 0.004              # m, the vacuum pulls the surface in from this far below the lip
SEAL_TOL_HOLE = 0.005         # m, a disc ray deeper than the ring plane by this -> hole
SEAL_TOL_OBST = 0.0008        # m, a disc ray above the ring plane by this -> obstruction (zip-tie)
SEAL_DRIFT = 0.004            # m, the box slipped this far from where it was sealed -> the seal is lost
TIE_RAY_BAND = 0.005          # m, a hit this close to a strap's centre line and ...
TIE_RAY_ABOVE = 0.0004        # m, ... this far above the top face landed on the strap
SIDE_DEPTH = 0.05             # m, a hit this far below the top face landed on the box's side (off the top)
# hold limits of a sealed cup (Dex-Net 3.0's wrench resistance, sim.md §2), with f_N = vacuum force - pull
CUP_MU = 0.8                  # cup-on-cardboard friction for the shear part of the hold limit (sim.md §5: 0.5-1.0)
CUP_BEND = 4.0                # peel moment capacity, in units of r * f_N (sim choice: 1.5 kg holds ~5 cm off-centre)

# seal model: pure functions of the ray hits (no pybullet), after Dex-Net 3.0 (sim.md §2)
class RayHits(NamedTuple):
    """The hits of one part (ring or disc) of a seal test's rays, cast along the cup axis.
    depth: (n,) m below the lip plane where each ray hit the box (inf: it missed the box); points: (n, 3) world
    hit points; kind: (n,) where each landed (`ray_kinds`): "top", "off", "hole" or "tie"."""
    depth: np.ndarray
    points: np.ndarray
    kind: np.ndarray


def seal_ray_pattern() -> tuple[np.ndarray, np.ndarray]:
    """Ray origins (tool xy, m): a ring of SEAL_RING_N just inside the lip and a sunflower disc of SEAL_DISC_N
    inside it (sim.md §2 steps 2-3)."""
    th = np.arange(SEAL_RING_N) * 2 * np.pi / SEAL_RING_N
    ring_xy = (CUP_RADIUS - 0.001) * np.stack([np.cos(th), np.sin(th)], 1)
    k = np.arange(SEAL_DISC_N) + 0.5
    rr = 0.85 * (CUP_RADIUS - 0.001) * np.sqrt(k / SEAL_DISC_N)
    ga = k * np.pi * (3 - np.sqrt(5))
    return ring_xy, np.stack([rr * np.cos(ga), rr * np.sin(ga)], 1)


def ray_kinds(spec: BoxSpec, on_box, hit, ray_from, ray_to) -> np.ndarray:
    """Where each seal ray landed on box `spec`; hit / ray_from / ray_to: (n, 3) in the box frame (origin at its
    centre), on_box: (n,) the ray hit this box. "hole": a hit in the top's hole, or a miss whose line crosses the
    top plane inside it; "off": any other miss, or a hit beside the top face or SIDE_DEPTH down its side; "tie": a
    hit on a zip-tie strap; "top": the top face."""
    sx, sy, sz = spec.size
    n = len(on_box)
    dz = ray_to[:, 2] - ray_from[:, 2]
    crosses = np.abs(dz) > 1e-9                                # not parallel to the top plane
    s_top = np.where(crosses, (sz / 2 - ray_from[:, 2]) / np.where(crosses, dz, 1.0), 0.0)
    at_top = ray_from + s_top[:, None] * (ray_to - ray_from)   # where each ray crosses the top plane
    loc = np.where(on_box[:, None], hit, at_top)
    if spec.hole is not None:
        cx, cy, w, h = spec.hole
        in_hole = (np.abs(loc[:, 0] - cx) < w / 2) & (np.abs(loc[:, 1] - cy) < h / 2)
    else:
        in_hole = np.zeros(n, bool)
    off = on_box & ((np.abs(hit[:, 0]) > sx / 2 + 1e-4) | (np.abs(hit[:, 1]) > sy / 2 + 1e-4)
                    | (hit[:, 2] < sz / 2 - SIDE_DEPTH))
    tie = np.zeros(n, bool)
    for o, yw in spec.zip_ties:
        yr = math.radians(yw)
        tie |= np.abs(-math.sin(yr) * hit[:, 0] + math.cos(yr) * hit[:, 1] - o) < TIE_RAY_BAND
    tie &= on_box & (hit[:, 2] > sz / 2 + TIE_RAY_ABOVE)
    return np.where(~on_box, np.where(in_hole, "hole", "off"),
                    np.where(off, "off", np.where(in_hole, "hole", np.where(tie, "tie", "top"))))


def classify_seal(ring: RayHits, disc: RayHits, axis: np.ndarray, rigidity: float) -> tuple[bool, float, str]:
    """Dex-Net 3.0's seal criteria (sim.md §2) on one seal test's ray hits. axis: the cup's approach axis (world,
    unit); rigidity: the box's (1 rigid .. 0 very soft: the tolerances loosen). Returns (True, quality in (0, 1],
    "") or (False, 0.0, failure), the checks in this order:
    no_contact (no ring ray within reach of the vacuum, none over a hole); edge (a ring ray off the top face);
    hole / zip_tie (any ray in a hole / on a strap); tilt (the ring's plane turned beyond the seal angle);
    leak (the ring too far from flat); hole (a disc ray that missed, or below the ring plane); zip_tie (a disc ray
    above it); no_contact (the lip on average too far above the surface)."""
    soft = 1.0 - rigidity
    gap = SEAL_GAP * (1 + soft)
    if not np.any(ring.depth <= gap) and not np.any(ring.kind == "hole"):
        return False, 0.0, "no_contact"
    if np.any(ring.kind == "off"):
        return False, 0.0, "edge"
    if np.any(ring.kind == "hole") or np.any(disc.kind == "hole"):
        return False, 0.0, "hole"
    if np.any(ring.kind == "tie") or np.any(disc.kind == "tie"):
        return False, 0.0, "zip_tie"
    centre = ring.points.mean(0)
    _, _, vt = np.linalg.svd(ring.points - centre)
    normal = vt[2]                                             # of the ring's best-fit plane
    angle = math.degrees(math.acos(min(abs(float(normal @ axis)), 1.0)))
    max_angle = SEAL_ANGLE_DEG + SEAL_ANGLE_SOFT_DEG * soft
    if angle > max_angle:
        return False, 0.0, "tilt"
    residual = float(np.max(np.abs((ring.points - centre) @ normal)))
    plane_tol = SEAL_TOL_PLANE * (1 + 2 * soft)
    if residual > plane_tol:
        return False, 0.0, "leak"
    if np.any(~np.isfinite(disc.depth)):
        return False, 0.0, "hole"
    along = ((disc.points - centre) @ normal) / (normal @ axis)  # signed distance below the ring plane, on the axis
    if np.any(along > SEAL_TOL_HOLE):
        return False, 0.0, "hole"
    if np.any(along < -SEAL_TOL_OBST * (1 + 2 * soft)):
        return False, 0.0, "zip_tie"
    if float(np.mean(ring.depth)) > gap:
        return False, 0.0, "no_contact"
    # quality: 1 on a flat, square-on, rigid top; down to 0.85^3 at the angle and plane limits on a very soft box
    quality = (1 - 0.15 * (angle / max_angle) ** 2) * (1 - 0.15 * (residual / plane_tol) ** 2) \
        * (0.85 + 0.15 * rigidity)
    return True, float(quality), ""


def hold_ratio(force: np.ndarray, torque: np.ndarray, vacuum_n: float) -> float:
    """Load / capacity (> 1 tears the seal) of a sealed cup holding a free-hanging box, after Dex-Net 3.0's
    suction contact (sim.md §2) with f_N = vacuum_n - pull: shear <= mu f_N, bending |tau_xy| <= CUP_BEND r f_N
    (bellows lip + stiff backing), torsion <= mu r f_N. force / torque (3,): on the tool in the tool frame (torque
    about the TCP); the pull itself (+z: the box pulls the tool towards it) is capped at the vacuum force by the
    constraint and shows up as drift."""
    fn = vacuum_n - force[2]
    if fn <= 0:
        return np.inf
    return max(math.hypot(force[0], force[1]) / (CUP_MU * fn),
               math.hypot(torque[0], torque[1]) / (CUP_BEND * CUP_RADIUS * fn),
               abs(torque[2]) / (CUP_MU * CUP_RADIUS * fn))
