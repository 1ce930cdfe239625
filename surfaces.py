"""surfaces.py — where the D405's passive stereo fails on the hard tier's boxes (BoxSpec.surface, tapes): depth holes
on textureless, dark and glossy tops and on packing tape, wrong (specular) depths on glossy ones, and flying pixels
at the top's edges; plus the wrinkled top's tile heights. Pure numpy: sim.SimBackend classifies each pixel (on the
top, on tape) from the render and calls `surface_failures` before sim.d405_noise. Described in docs/SIM.md.
"""
from __future__ import annotations

import zlib

import numpy as np

# fraction of the top's pixels lost in holes, per surface (passive stereo finds no texture to match: blob-shaped)
SURFACE_HOLES = {"matte": 0.0, "textureless": 0.25, "dark": 0.40, "glossy": 0.30}
TAPE_HOLES = 0.5              # fraction of the pixels on glossy packing tape lost in holes
GLOSSY_WRONG = 0.04           # fraction of a glossy top's pixels with a wrong depth (a specular match) ...
GLOSSY_WRONG_M = 0.02         # ... off by up to this much (m, uniform +-)
HOLE_CELL_PX = 10             # blob size of the holes at 128 px (scaled with the render size)
FLYING_P = 0.6                # probability that a pixel at the top's edge (a jump > 1 cm) is a mixed, flying pixel
EDGE_JUMP_M = 0.01
WRINKLE_TILES = (5, 3)        # a wrinkled top: nx x ny flat tiles, heights in [-wrinkles, 0], the centre one at 0


def wrinkle_heights(name: str, wrinkles: float) -> np.ndarray:
    """(nx, ny) tile heights (m, <= 0) of a wrinkled top: fixed per box (seeded by its name), the centre tile 0."""
    nx, ny = WRINKLE_TILES
    h = -np.random.default_rng(zlib.crc32(name.encode())).uniform(0.0, wrinkles, (nx, ny))
    h[nx // 2, ny // 2] = 0.0
    return h


def _blobs(shape, frac: float, cell: int, rng: np.random.Generator) -> np.ndarray:
    """A boolean mask covering about `frac` of the image in blobs ~cell px wide (a coarse random field, upsampled)."""
    h, w = shape
    ch, cw = -(-h // cell) + 1, -(-w // cell) + 1
    coarse = rng.random((ch, cw), dtype=np.float32)
    ys, xs = np.arange(h) / cell, np.arange(w) / cell
    y0, x0 = ys.astype(int), xs.astype(int)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    c = coarse
    field = (c[y0][:, x0] * (1 - fy) * (1 - fx) + c[y0 + 1][:, x0] * fy * (1 - fx)
             + c[y0][:, x0 + 1] * (1 - fy) * fx + c[y0 + 1][:, x0 + 1] * fy * fx)
    return field < np.quantile(field, frac) if frac > 0 else np.zeros(shape, bool)


def surface_failures(z: np.ndarray, on_top: np.ndarray, on_tape: np.ndarray, surface: str,
                     rng: np.random.Generator) -> np.ndarray:
    """Metric depth z (H, W; 0 = invalid) of one render with the hard surface's failures: holes on the top (by
    surface) and on tape, wrong depths on a glossy top, and flying pixels (a mix of the two depths) where the top's
    edge meets what lies behind it. on_top / on_tape: (H, W) which pixels show the current box's top / tape."""
    z = z.copy()
    cell = max(2, round(HOLE_CELL_PX * z.shape[0] / 128))
    if surface != "matte":
        # flying pixels first (they come from the stereo matcher mixing the two sides of an edge)
        for ax in (0, 1):
            a = np.moveaxis(z, ax, 0)
            t = np.moveaxis(on_top, ax, 0)
            jump = (np.abs(a[1:] - a[:-1]) > EDGE_JUMP_M) & (a[1:] > 0) & (a[:-1] > 0) & (t[1:] | t[:-1])
            fly = jump & (rng.random(jump.shape, dtype=np.float32) < FLYING_P)
            mix = rng.uniform(0.2, 0.8, jump.shape).astype(np.float32)
            a[1:] = np.where(fly, a[1:] + mix * (a[:-1] - a[1:]), a[1:])
        holes = on_top & _blobs(z.shape, SURFACE_HOLES[surface], cell, rng)
        if surface == "glossy":
            wrong = on_top & (rng.random(z.shape, dtype=np.float32) < GLOSSY_WRONG)
            z = np.where(wrong, z + rng.uniform(-GLOSSY_WRONG_M, GLOSSY_WRONG_M, z.shape).astype(np.float32), z)
        z[holes] = 0.0
    if on_tape.any():
        z[on_tape & _blobs(z.shape, TAPE_HOLES, max(2, cell // 2), rng)] = 0.0
    return z
