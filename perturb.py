"""perturb.py — the perturbation suite and domain randomization: the spec language, each perturbation's range and
its per-episode draw, and the sensor model that applies the sensor ones to a reading. A leaf (numpy and scipy only):
env.py parses and draws (env kw `perturb=SPEC`), applies the sensor part where the observation is built, and hands
the dynamics/camera part to the backend (sim.SimBackend.set_perturbation).

Spec: `NAME[=VALUE],...`, e.g. `ft_bias=3,ft_noise=1,gains=0.5`; a name alone takes its suite value (PERTURBATIONS);
a scale kind also takes `LO:HI` (drawn log-uniformly per episode, e.g. `gains=0.5:5`); a named spec (NAMED, e.g.
`default`, the domain randomization that covers the suite's ranges) stands for its text; "" or "clean" is none.
Every draw comes from the env's perturbation generator, re-seeded from the episode seed, never from the generator
of the starts, so a perturbed episode has the same box placement and start error as the clean one.

The F/T is zeroed at every episode start, as the real backend does (`zeroFtSensor` in real_robot.py's reset): the
first reading of an episode, bias and one noise sample included, is the zero that every later reading is taken
from, so a constant sensor offset (ft_bias) is removed and what is left is that sample's noise and the drift after
it (ft_drift). `no_tare` models a backend that does not zero (or an offset that appears after the zero).

| name | kind | value | per episode / per step |
|---|---|---|---|
| ft_bias | sensor | N (torque: value/10 N m) | force bias uniform +-value per tool axis, torque +-value/10 |
| ft_drift | sensor | N at the end (10 s) | a bias growing linearly from the zero: rate +-value/10 s per axis |
| no_tare | sensor | flag (1) | the F/T is not zeroed at the episode start (the bias is seen whole) |
| ft_noise | sensor | N sigma (torque: value/10) | white noise on every F/T reading |
| ft_lag | sensor | s | a first-order low-pass of the F/T reading (beyond the controller's EMA) |
| pressure_bias | sensor | kPa | read-back offset uniform +-value |
| pressure_noise | sensor | kPa sigma | white noise on every pressure reading |
| camera_noise | camera | scale (or LO:HI) | sim.d405_noise scale |
| extrinsics | camera | mm and deg | each camera's fusion pose off: shift <= value mm per axis, turn <= value deg |
| stale | camera | steps (1) | the camera observations (rgb, depth, voxel) one control step old |
| gains | dynamics | factor (or LO:HI) | the sim controller's kp and kd times this |
| friction | dynamics | fraction | box friction times uniform(1 - value, 1 + value) |
| mass | dynamics | fraction | box mass times uniform(1 - value, 1 + value) |
| latency | dynamics | control ticks | each target / suction command reaches the controller this many ticks late |
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation as R

# name: (kind, suite value, (lo, hi) allowed values, what VALUE means)
PERTURBATIONS = {
    "ft_bias": ("sensor", 3.0, (0.0, 50.0), "N, force bias +-value per axis (torque +-value/10 N m)"),
    "ft_noise": ("sensor", 1.0, (0.0, 50.0), "N, white-noise sigma (torque value/10 N m)"),
    "ft_lag": ("sensor", 0.1, (0.0, 5.0), "s, low-pass time constant of the F/T reading"),
    "ft_drift": ("sensor", 1.5, (0.0, 50.0), "N of drift per axis at the episode's end (torque value/10 N m)"),
    "no_tare": ("sensor", 1.0, (0.0, 1.0), "1: the F/T is not zeroed at the episode start"),
    "pressure_bias": ("sensor", 1.0, (0.0, 50.0), "kPa, read-back offset +-value"),
    "pressure_noise": ("sensor", 1.0, (0.0, 50.0), "kPa, white-noise sigma"),
    "camera_noise": ("camera", 3.0, (0.0, 20.0), "D405 noise scale, or LO:HI"),
    "extrinsics": ("camera", 2.0, (0.0, 20.0), "mm and deg, fusion extrinsics error per camera"),
    "stale": ("camera", 1.0, (0.0, 1.0), "1: camera observations one control step old"),
    "gains": ("dynamics", 0.5, (0.05, 20.0), "factor on the sim's kp and kd, or LO:HI"),
    "friction": ("dynamics", 0.3, (0.0, 0.9), "box friction x uniform(1 -+ value)"),
    "mass": ("dynamics", 0.3, (0.0, 0.9), "box mass x uniform(1 -+ value)"),
    "latency": ("dynamics", 1.0, (0.0, 10.0), "100 Hz control ticks of action latency (integer)"),
}
SCALE_KINDS = ("camera_noise", "gains")          # these take LO:HI (log-uniform per episode)
INTEGER_KINDS = ("stale", "latency", "no_tare")
# named specs: `default` is the training randomization covering every suite range (gains and camera noise drawn)
NAMED = {
    "clean": "",
    "default": "ft_bias=3,ft_noise=1,ft_lag=0.1,ft_drift=1.5,pressure_bias=1,pressure_noise=1,camera_noise=1:3,"
               "extrinsics=2,gains=0.5:5,friction=0.3,mass=0.3,latency=1",
}
# the robustness suite (evaluate.py --suite robustness): one perturbation per cell, at its stated range
SUITE = ("clean", "ft_bias=3", "ft_noise=1", "ft_bias=3,ft_noise=1", "ft_lag=0.1", "ft_drift=1.5",
         "ft_bias=3,no_tare", "ft_bias=3,ft_noise=1,no_tare", "pressure_bias=1",
         "pressure_noise=1", "camera_noise=3", "extrinsics=2", "stale", "gains=0.5", "gains=5", "friction=0.3",
         "mass=0.3", "latency=1")
SEED_TAG = 19                                    # perturbation generator = default_rng([episode seed, SEED_TAG])
TORQUE_PER_N = 0.1                               # N m of torque bias / noise per N of force bias / noise
EPISODE_S = 10.0                                 # s, the episode (100 steps at 10 Hz): ft_drift's value is reached here


def parse(spec) -> dict:
    """A spec (text, a NAMED name, a dict or None) -> {name: float or (lo, hi)}; one ValueError naming the bad part."""
    if spec is None:
        return {}
    if isinstance(spec, dict):
        items = [(k, v) for k, v in spec.items()]
    elif isinstance(spec, str):
        text = NAMED.get(spec.strip(), spec.strip())
        items = []
        for part in (p.strip() for p in text.split(",")):
            if part:
                name, _, val = part.partition("=")
                items.append((name.strip(), val.strip() if "=" in part else None))
    else:
        raise ValueError(f"perturb: a spec is NAME[=VALUE],... text or a dict, got {spec!r}")
    out = {}
    for name, val in items:
        if name not in PERTURBATIONS:
            raise ValueError(f"perturb: unknown perturbation {name!r} (known: {', '.join(PERTURBATIONS)}; "
                             f"named specs: {', '.join(NAMED)})")
        out[name] = _value(name, val)
    return out


def _value(name: str, val):
    kind, suite, (lo, hi), what = PERTURBATIONS[name]
    if val is None or val == "":
        return suite
    bad = f"perturb: {name}={val!r}: must be {what}, in {lo:g}..{hi:g}"
    if isinstance(val, str) and ":" in val:
        if name not in SCALE_KINDS:
            raise ValueError(bad + " (LO:HI only for " + ", ".join(SCALE_KINDS) + ")")
        try:
            a, b = (float(x) for x in val.split(":"))
        except ValueError:
            raise ValueError(bad) from None
        if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi and (name != "gains" or a > 0)):
            raise ValueError(bad)
        return (a, b)
    try:
        v = float(val) if not isinstance(val, bool) else float("nan")
    except (TypeError, ValueError):
        raise ValueError(bad) from None
    if not (math.isfinite(v) and lo <= v <= hi) or (name in INTEGER_KINDS and v != int(v)):
        raise ValueError(bad + (" (an integer)" if name in INTEGER_KINDS else ""))
    return v


def to_text(parsed: dict) -> str:
    """The canonical text of a parsed spec ("" = clean)."""
    return ",".join(f"{k}={v[0]:g}:{v[1]:g}" if isinstance(v, tuple) else f"{k}={v:g}" for k, v in parsed.items())


@dataclass
class Draw:
    """One episode's perturbation values (the identity where a perturbation is off)."""
    force_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))    # N, tool frame
    torque_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))   # N m, tool frame
    ft_noise: float = 0.0          # N sigma (torque: x TORQUE_PER_N)
    ft_lag: float = 0.0            # s
    force_drift: np.ndarray = field(default_factory=lambda: np.zeros(3))   # N/s, tool frame, from the zero
    torque_drift: np.ndarray = field(default_factory=lambda: np.zeros(3))  # N m/s, tool frame
    no_tare: int = 0               # 1: the F/T is not zeroed at the episode start
    pressure_bias: float = 0.0     # kPa
    pressure_noise: float = 0.0    # kPa sigma
    camera_noise: float | None = None   # None: the env's own camera_noise
    extrinsics: list = field(default_factory=list)   # per camera (shift (3,) m, rotation matrix (3, 3)); [] = exact
    stale: int = 0                 # control steps
    gains: float = 1.0
    friction: float = 1.0
    mass: float = 1.0
    latency: int = 0               # control ticks

    def dynamics(self) -> dict:
        """What the backend applies: camera noise, extrinsics error, gains/friction/mass factors, latency."""
        return dict(camera_noise=self.camera_noise, extrinsics=self.extrinsics, gains=self.gains,
                    friction=self.friction, mass=self.mass, latency=self.latency)


def draw(parsed: dict, rng: np.random.Generator) -> Draw:
    """The per-episode draw of a parsed spec from `rng` (names drawn in PERTURBATIONS order: the same spec and seed
    give the same draw)."""
    d = Draw()
    for name in PERTURBATIONS:
        if name not in parsed:
            continue
        v = parsed[name]
        if name == "ft_bias":
            d.force_bias = rng.uniform(-v, v, 3)
            d.torque_bias = rng.uniform(-v, v, 3) * TORQUE_PER_N
        elif name == "ft_drift":
            d.force_drift = rng.uniform(-v, v, 3) / EPISODE_S
            d.torque_drift = rng.uniform(-v, v, 3) * TORQUE_PER_N / EPISODE_S
        elif name == "pressure_bias":
            d.pressure_bias = float(rng.uniform(-v, v))
        elif name in ("camera_noise", "gains"):
            x = float(np.exp(rng.uniform(math.log(max(v[0], 1e-9)), math.log(max(v[1], 1e-9))))) \
                if isinstance(v, tuple) else float(v)
            x = 0.0 if isinstance(v, tuple) and v[1] == 0 else x
            setattr(d, name, x)
        elif name == "extrinsics":
            d.extrinsics = [(rng.uniform(-v, v, 3) * 1e-3, R.from_rotvec(_turn(rng, math.radians(v))).as_matrix())
                            for _ in range(2)]
        elif name in ("friction", "mass"):
            setattr(d, name, float(rng.uniform(1 - v, 1 + v)))
        elif name in INTEGER_KINDS:
            setattr(d, name, int(v))
        else:                     # ft_noise, ft_lag, pressure_noise: fixed values
            setattr(d, name, float(v))
    return d


def _turn(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """A rotation vector of a uniformly random axis and an angle uniform in [0, max_angle]."""
    axis = rng.standard_normal(3)
    return axis / (np.linalg.norm(axis) + 1e-12) * rng.uniform(0.0, max_angle)


def check_tare_samples(n) -> int:
    """The env kw ft_tare_samples as an int (how many F/T readings the zero averages); else one ValueError."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"ft_tare_samples must be an integer >= 1, got {n!r}")
    return int(n)


class SensorModel:
    """Applies one episode's sensor draw to the readings, one call per env step (the first is the episode start):
    F/T bias, drift and white noise (tool frame) less the zero taken at the start (unless no_tare), then the lag;
    pressure offset and noise. A new model per episode (the lag starts at the first reading). tare_samples: the zero
    is the mean of the first reading and tare_samples - 1 more at rest (1: the first reading alone, which leaves its
    noise sample, sigma ft_noise, as an offset for the whole episode; N: sigma / sqrt(N))."""

    def __init__(self, d: Draw, rng: np.random.Generator, dt: float, tare_samples: int = 1):
        self.d, self.rng, self.dt, self.tare_samples = d, rng, dt, check_tare_samples(tare_samples)
        self.alpha = 1.0 - math.exp(-dt / d.ft_lag) if d.ft_lag > 0 else 1.0
        self.lp = None
        self.zero = None          # (force, torque) offset in the tool frame, taken at the first reading
        self.t = 0.0              # s since the zero

    def ft(self, force, torque, quat) -> tuple[np.ndarray, np.ndarray]:
        """(force, torque) as read (base frame): the true wrench plus the tool-frame offset (bias, drift, noise) less
        the episode start's zero, low-passed."""
        d = self.d
        rt = R.from_quat(quat)
        fb = d.force_bias + d.force_drift * self.t
        tb = d.torque_bias + d.torque_drift * self.t
        self.t += self.dt
        if d.ft_noise > 0:
            fb = fb + self.rng.standard_normal(3) * d.ft_noise
            tb = tb + self.rng.standard_normal(3) * d.ft_noise * TORQUE_PER_N
        if not d.no_tare:
            if self.zero is None:     # zeroFtSensor at the start: the true wrench is already zeroed by the backend
                self.zero = (fb.copy(), tb.copy())
                if d.ft_noise > 0 and self.tare_samples > 1:     # the mean of the first and k more readings at rest
                    k = self.tare_samples - 1
                    more_f = self.rng.standard_normal((k, 3)).sum(0) * d.ft_noise
                    more_t = self.rng.standard_normal((k, 3)).sum(0) * d.ft_noise * TORQUE_PER_N
                    self.zero = ((fb + k * d.force_bias + more_f) / self.tare_samples,
                                 (tb + k * d.torque_bias + more_t) / self.tare_samples)
            fb, tb = fb - self.zero[0], tb - self.zero[1]
        w = np.concatenate([np.asarray(force, float) + rt.apply(fb), np.asarray(torque, float) + rt.apply(tb)])
        self.lp = w if self.lp is None else self.lp + self.alpha * (w - self.lp)
        return self.lp[:3].copy(), self.lp[3:].copy()

    def pressure(self, kpa: float) -> float:
        d = self.d
        noise = float(self.rng.standard_normal()) * d.pressure_noise if d.pressure_noise > 0 else 0.0
        return float(kpa) + d.pressure_bias + noise
