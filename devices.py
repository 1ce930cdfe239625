"""devices.py — the human input devices: the pybullet-GUI keyboard and the SpaceMouse, each a policy (reset/act)
that maps its input to a start-frame action, and says whether a person is giving input (`intervening`).

teleop.py records demos with them; interventions.py lets them take over from the policy during training
(`train.py --intervene keyboard|spacemouse`).
SpaceMouse (reference voxel-serl.md §13): axes [-y, x, z, -roll, -pitch, -yaw], dead-zone 0.15 rescaled to
[-1, 1], inversion [-1, -1, 1, -1, -1, 1], turned about base z by atan2(y, x) of the TCP position, base frame ->
start frame; left button = suction on, right = release, each held for 3 steps; input counts as an intervention
for 0.5 s after the last non-zero reading (zero action otherwise).
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation as R

import cli
from backend import ACTION_DIM

DEADZONE = 0.15                                   # SpaceMouse dead-zone (reference §13)
SPACEMOUSE_AXIS_SIGN = np.array([-1, -1, 1, -1, -1, 1], dtype=np.float64)   # inversion (reference §13)
BUTTON_HOLD_STEPS = 3                             # a button press acts for 3 steps (reference §13)
INTERVENTION_HOLD_S = 0.5                         # an intervention stays active 0.5 s after the last input


def _prog() -> str:
    """The running script's name for a one-line error (teleop.py, train.py)."""
    return os.path.basename(sys.argv[0]) or "devices.py"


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
        self.abort, self.intervening = False, False

    def reset(self, seed=None):
        self.abort, self.intervening = False, False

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
        self.intervening = bool(np.any(a != 0))      # a key held: the person drives (interventions.py)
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
            cli.die(_prog(), "--device spacemouse needs pyspacemouse (pip install -r requirements-real.txt)")
        if not pyspacemouse.open():
            cli.die(_prog(), "no SpaceMouse found (pyspacemouse.open() failed; check the USB connection and udev "
                             "rules)")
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
