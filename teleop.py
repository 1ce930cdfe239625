"""teleop.py — record demonstrations: keyboard (pybullet GUI), SpaceMouse (real arm or sim), or the scripted expert.

    python teleop.py --device scripted --episodes 20 --obs voxel --boxes seen --seed 0 --out demos/voxel_20.npz
    python teleop.py --device keyboard --episodes 5 --obs voxel --out demos/kb.npz
    python teleop.py --device spacemouse --backend real --env-kw '{"robot_ip": "192.168.1.10"}' --out demos/real.npz

Episode i starts from env.reset(seed=seed + i, options={"box_index": i % n_boxes}) (the evaluation's rule).
Keeps the successful episodes (all with --keep-failures), writes the "suction-serl-demos-v1" .npz atomically
(episodes.save_demos) and prints how many it kept. Ctrl-C stops and keeps the episodes finished so far (the
episode in progress is dropped). --obs lists observation keys besides "state", which is always recorded.

Keyboard (click the pybullet window first; start-frame axes, +z = down towards the box):
    arrow up / down      +x / -x            arrow left / right   +y / -y
    page down / page up  down (+z) / up     1 2 / 3 4 / 5 6      -rx +rx / -ry +ry / -rz +rz
    space                suction on          return               release
    shift (held)         half speed          delete               abort this episode (not kept)
SpaceMouse (reference voxel-serl.md §13): axes [-y, x, z, -roll, -pitch, -yaw], dead-zone 0.15 rescaled to
[-1, 1], inversion [-1, -1, 1, -1, -1, 1], turned about base z by atan2(y, x) of the TCP position, base frame ->
start frame; left button = suction on, right = release, each held for 3 steps; input counts as an intervention
for 0.5 s after the last non-zero reading (zero action otherwise).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation as R

import cli
import env as env_mod
import episodes
from backend import ACTION_DIM
from behavior_tree import ScriptedExpert
from cli import doc

DEADZONE = 0.15                                   # SpaceMouse dead-zone (reference §13)
SPACEMOUSE_AXIS_SIGN = np.array([-1, -1, 1, -1, -1, 1], dtype=np.float64)   # inversion (reference §13)
BUTTON_HOLD_STEPS = 3                             # a button press acts for 3 steps (reference §13)
INTERVENTION_HOLD_S = 0.5                         # an intervention stays active 0.5 s after the last input


@dataclass
class Args:
    """Command line of teleop.py (every default here)."""
    device: Literal["keyboard", "spacemouse", "scripted"] = doc("scripted", "who drives the arm", "demos")
    episodes: int = doc(20, "episodes to run (or successes to reach with --until-successes)", "demos")
    obs: str = doc("voxel", "comma-separated obs keys besides state: voxel, depth, rgb, state", "env")
    boxes: str = doc("seen", "seen | unseen | FILE.json", "env")
    seed: int = doc(0, "episode i uses env seed seed + i", "demos")
    out: str = doc("demos/demos.npz", "output .npz", "demos")
    keep_failures: bool = doc(False, "also keep failed episodes", "demos")
    until_successes: bool = doc(False, "run until --episodes successful episodes (at most 3x as many tries)", "demos")
    backend: Literal["pybullet", "real"] = doc("pybullet", "pybullet | real", "env")
    env_kw: str = doc("{}", "extra BoxPickEnv keyword arguments as JSON (real robot: IPs, serials)", "env")


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, "teleop.py", __doc__.split("\n\n")[0], "\n".join(__doc__.splitlines()[1:]),
                     ("demos", "env"))


def die(msg: str, code: int = 2):
    cli.die("teleop.py", msg, code)


# ------------------------------------------------------------------------------------------- keyboard
class KeyboardTeleop:
    """Reads pybullet GUI key events (env render_mode="human") and maps them to a start-frame action. It does not
    pace itself: build the env with realtime=True (main() does) for 10 Hz at the wall clock."""
    obs_keys = ()

    def __init__(self, env):
        self.p = env.unwrapped.backend.p
        p = self.p
        self.axes = {p.B3G_UP_ARROW: (0, 1), p.B3G_DOWN_ARROW: (0, -1), p.B3G_LEFT_ARROW: (1, 1),
                     p.B3G_RIGHT_ARROW: (1, -1), p.B3G_PAGE_DOWN: (2, 1), p.B3G_PAGE_UP: (2, -1),
                     ord("1"): (3, -1), ord("2"): (3, 1), ord("3"): (4, -1), ord("4"): (4, 1),
                     ord("5"): (5, -1), ord("6"): (5, 1)}
        self.abort = False

    def reset(self, seed=None):
        self.abort = False

    def act(self, obs) -> np.ndarray:
        p = self.p
        ev = p.getKeyboardEvents()
        down = {k for k, s in ev.items() if s & (p.KEY_IS_DOWN | p.KEY_WAS_TRIGGERED)}
        a = np.zeros(ACTION_DIM, dtype=np.float32)
        for k, (i, s) in self.axes.items():
            if k in down:
                a[i] += s
        if p.B3G_SHIFT in down:
            a[:6] *= 0.5
        if p.B3G_SPACE in down:
            a[6] = 1.0
        if p.B3G_RETURN in down:
            a[6] = -1.0
        if p.B3G_DELETE in down:
            self.abort = True
        return a                                     # 10 Hz for the human: main() builds the sim with realtime=True


# ----------------------------------------------------------------------------------------- spacemouse
def deadzone(v: np.ndarray, dz: float = DEADZONE) -> np.ndarray:
    """|v| <= dz -> 0, else rescaled so (dz, 1] maps onto (0, 1] (sign kept)."""
    v = np.clip(np.asarray(v, dtype=np.float64), -1, 1)
    return np.where(np.abs(v) > dz, np.sign(v) * (np.abs(v) - dz) / (1 - dz), 0.0)


def spacemouse_to_base(raw6: np.ndarray, tcp_xy: np.ndarray) -> np.ndarray:
    """Reference §13: raw (x, y, z, roll, pitch, yaw) -> [-y, x, z, -roll, -pitch, -yaw] -> dead-zone ->
    inversion -> translation and rotation turned about base z by atan2(y, x) of the TCP. Returns (6,) base frame."""
    x, y, z, roll, pitch, yaw = np.asarray(raw6, dtype=np.float64)
    v = deadzone(np.array([-y, x, z, -roll, -pitch, -yaw])) * SPACEMOUSE_AXIS_SIGN
    rz = R.from_euler("z", math.atan2(tcp_xy[1], tcp_xy[0])).as_matrix()
    return np.concatenate([rz @ v[:3], rz @ v[3:]])


class SpaceMouseTeleop:
    """pyspacemouse (imported lazily) read in a thread; act() returns the start-frame action. Paced by the env: the
    robot's control clock, or in the sim realtime=True (main() sets it)."""
    obs_keys = ()

    def __init__(self, env):
        try:
            import pyspacemouse
        except ImportError:
            die("--device spacemouse needs pyspacemouse (pip install -r requirements-real.txt)")
        if not pyspacemouse.open():
            die("no SpaceMouse found (pyspacemouse.open() failed; check the USB connection and udev rules)")
        self.env, self.sm = env, pyspacemouse
        self.latest = None
        self.lock = threading.Lock()
        self.running = True
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()
        self.reset()

    def _read(self):
        while self.running:
            s = self.sm.read()
            with self.lock:
                self.latest = s
            time.sleep(0.001)

    def reset(self, seed=None):
        self.button_steps, self.button_value, self.last_input_t = 0, 0.0, -1e9

    def _poses(self):
        """(tcp_pos, start_quat) in the base frame, from the backend's state and the env's start pose."""
        u = self.env.unwrapped
        st = u.backend.state()
        rs = getattr(u, "start_rot", None)                            # scipy Rotation of the start frame
        return np.asarray(st.pos), (rs.as_quat() if rs is not None else np.array([0, 0, 0, 1.0]))

    @property
    def intervening(self) -> bool:
        return time.monotonic() - self.last_input_t < INTERVENTION_HOLD_S

    def act(self, obs) -> np.ndarray:
        with self.lock:
            s = self.latest
        a = np.zeros(ACTION_DIM, dtype=np.float32)
        if s is not None:
            tcp, start_q = self._poses()
            base = spacemouse_to_base([s.x, s.y, s.z, s.roll, s.pitch, s.yaw], tcp[:2])
            rs = R.from_quat(start_q).as_matrix().T                       # base -> start frame
            a[:3], a[3:6] = rs @ base[:3], rs @ base[3:]
            buttons = list(getattr(s, "buttons", []))
            if buttons and buttons[0]:
                self.button_steps, self.button_value = BUTTON_HOLD_STEPS, 1.0
            elif len(buttons) > 1 and buttons[1]:
                self.button_steps, self.button_value = BUTTON_HOLD_STEPS, -1.0
            if np.any(a[:6] != 0) or self.button_steps > 0:
                self.last_input_t = time.monotonic()
        if self.button_steps > 0:
            a[6] = self.button_value
            self.button_steps -= 1
        if not self.intervening:
            a[:] = 0.0
        return np.clip(a, -1, 1)                     # paced by the env: the robot's clock, or the sim's realtime=True

    def close(self):
        self.running = False


# --------------------------------------------------------------------------------------------- main
def main(argv=None):
    args = parse_args(argv)
    if args.episodes < 1:
        die(f"--episodes {args.episodes}: must be >= 1")
    keys = ["state"] + [k for k in args.obs.split(",") if k and k != "state"]
    bad = [k for k in keys if k not in ("state", "voxel", "depth", "rgb")]
    if bad:
        die(f"--obs: unknown observation key(s) {bad}; choose from state, voxel, depth, rgb")
    if args.device == "scripted" and args.backend != "pybullet":
        die("--device scripted needs the pybullet backend (it reads the sim's box geometry)")
    try:
        env_kw = env_mod.parse_env_kw(args.env_kw)
    except ValueError as e:
        die(str(e))
    try:
        env_mod.load_boxes(args.boxes)
    except (ValueError, FileNotFoundError, KeyError) as e:
        die(f"--boxes '{args.boxes}': {e}")
    if args.device != "scripted" and args.backend == "pybullet":
        env_kw.setdefault("realtime", True)  # a human needs the sim at 10 Hz wall clock, as on the robot (a metronome)
    e = env_mod.make_env(args.backend, keys, args.boxes, args.seed, env_kw,
                         render_mode="human" if args.device == "keyboard" else None)
    if args.device == "scripted":
        device = ScriptedExpert(e, seed=args.seed)
    elif args.device == "keyboard":
        device = KeyboardTeleop(e)
        print(__doc__.split("Keyboard")[1].split("SpaceMouse")[0], flush=True)
    else:
        device = SpaceMouseTeleop(e)
    n_boxes = episodes.n_boxes(e)
    kept, n_ok, tries = [], 0, 0
    max_tries = 3 * args.episodes if args.until_successes else args.episodes
    try:
        while tries < max_tries and (not args.until_successes or n_ok < args.episodes):
            i = tries
            ep = episodes.rollout(device, e, seed=args.seed + i, options={"box_index": i % n_boxes}, keep_obs=True)
            tries += 1
            if getattr(device, "abort", False):
                print(f"episode {i}: aborted, not kept", flush=True)
                continue
            n_ok += ep["success"]
            if ep["success"] or args.keep_failures:
                kept.append(ep)
            print(f"episode {i} ({ep['box']}): {'success' if ep['success'] else 'failure'}, "
                  f"{ep['steps']} steps, return {ep['return']:.1f}", flush=True)
    except KeyboardInterrupt:
        print("\ninterrupted: keeping the episodes finished so far", flush=True)
    finally:
        if hasattr(device, "close"):
            device.close()
    if not kept:
        e.close()
        die(f"no episodes kept ({n_ok} successful of {tries}); nothing written to {args.out}", code=1)
    meta = dict(boxes=args.boxes, seed=args.seed, device=args.device, episodes_run=tries,
                env=dict(backend=args.backend, obs=keys, boxes=args.boxes, **{k: str(v) for k, v in env_kw.items()}))
    episodes.save_demos(args.out, kept, meta)
    e.close()
    print(f"kept {len(kept)} of {tries} episodes ({n_ok} successful) -> {args.out}")


if __name__ == "__main__":
    main()
