"""interventions.py — human interventions during online training (HIL-SERL's idea): `train.py --intervene
keyboard|spacemouse|scripted` lets someone take over from the policy; the steps they drive execute their action and
go to the demo buffer (the 50/50 half), the rest to the online buffer.

Owns: `make_intervener` (the three kinds), `ScriptedIntervention` (the privileged expert as the person, for the sim
and the tests), `DeviceIntervention` (a devices.py input device: a key held / the SpaceMouse moved = intervening) and
`EpisodeStore` (one episode's transitions split into runs of policy and of intervened steps, each stored in its own
buffer as a segment of its own; replay.ReplayBuffer keeps every segment's last observation for bootstrapping).

When the scripted expert takes over ("the policy strays"), while the cup holds nothing (grip status <= 0.5):
  * the cup's distance from the expert's planned grasp point, across the top face's normal, has grown more than
    STRAY_DIST (1.5 cm) beyond what it was at the episode's start (the policy moves away from where to grasp), or
  * the cup axis is more than STRAY_TILT_DEG (20 deg) off the top face's normal, or
  * PATIENCE (30) steps have passed without a grip (the expert itself needs ~16).
Once it has taken over it drives to the end of the episode (one intervention per episode at most); the plan is the
expert's (behavior_tree.ScriptedExpert: its safe grasp point and the top's normal, from the sim's ground truth).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import MAX_STEPS
from behavior_tree import I_STATUS, STATUS_GRIPPED, ScriptedExpert

KINDS = ("keyboard", "spacemouse", "scripted")
STRAY_DIST = 0.015          # m: the lateral distance to the planned point may grow this much before the expert steps in
STRAY_TILT_DEG = 20.0       # deg: cup axis against the top face's normal
PATIENCE = 30               # steps without a grip
MAX_SEGMENT = MAX_STEPS + 1  # slots one segment can take (its observations)


class ScriptedIntervention:
    """The privileged scripted expert watching the policy; step(obs, policy_action) -> (action, intervened)."""

    def __init__(self, env, seed: int | None = None, stray_dist: float = STRAY_DIST,
                 stray_tilt_deg: float = STRAY_TILT_DEG, patience: int = PATIENCE):
        self.env = env
        self.expert = ScriptedExpert(env, seed=seed)
        self.stray_dist, self.stray_tilt, self.patience = stray_dist, np.deg2rad(stray_tilt_deg), patience
        self.reset()

    def reset(self, seed: int | None = None):
        """At each episode's start (after env.reset): the expert plans its grasp point for this box."""
        self.active, self.t, self.d0, self.reason = False, 0, None, None
        self.expert.reset(seed)

    def _lateral(self, pr) -> float:
        off = np.asarray(pr["tool_pos"]) - self.expert.point
        n = self.expert.normal
        return float(np.linalg.norm(off - np.dot(off, n) * n))

    def _tilt(self, pr) -> float:
        axis = R.from_quat(pr["tool_quat"]).apply([0, 0, 1.0])           # the cup's approach axis (+z of the tool)
        return float(np.arccos(np.clip(np.dot(axis, -self.expert.normal), -1.0, 1.0)))

    def strays(self, obs) -> str | None:
        """Why the policy is judged to stray now (a short reason), or None."""
        if float(np.asarray(obs["state"])[I_STATUS]) > STATUS_GRIPPED:
            return None
        pr = self.env.unwrapped.privileged()
        if self.d0 is None:
            if not self.expert._plan(pr):                                   # no safe point: nothing to compare with
                self.d0 = np.inf
            else:
                self.d0 = self._lateral(pr)
        if self.t >= self.patience:
            return f"no grip after {self.t} steps"
        if np.isfinite(self.d0):
            d = self._lateral(pr)
            if d > self.d0 + self.stray_dist:
                return f"{100 * d:.1f} cm from the planned point (started at {100 * self.d0:.1f})"
            tilt = self._tilt(pr)
            if tilt > self.stray_tilt:
                return f"cup axis {np.rad2deg(tilt):.0f} deg off the top's normal"
        return None

    def step(self, obs, policy_action: np.ndarray) -> tuple[np.ndarray, bool]:
        if not self.active:
            self.reason = self.strays(obs)
            if self.reason is not None:
                self.active = True
                self.expert.reset()                                         # plans afresh from where the cup is
        self.t += 1
        if self.active:
            return np.asarray(self.expert.act(obs), np.float32), True
        return policy_action, False


class DeviceIntervention:
    """A person at a devices.py input device: while they give input (device.intervening after its act) their action
    replaces the policy's."""

    def __init__(self, device):
        self.device, self.reason = device, None

    def reset(self, seed: int | None = None):
        self.device.reset(seed)

    def step(self, obs, policy_action: np.ndarray) -> tuple[np.ndarray, bool]:
        a = self.device.act(obs)
        if getattr(self.device, "intervening", False):
            self.reason = "input"
            return np.asarray(a, np.float32), True
        return policy_action, False

    def close(self):
        if hasattr(self.device, "close"):
            self.device.close()


class _PolicyFrame:
    """An intervener on an env in the symmetry wrapper: the person acts in the env's frame, the stored (and
    stepped) action is the wrapper's, i.e. turned by the episode's k (agents.Symmetry.action_from_env)."""

    def __init__(self, inner, wrapper):
        self.inner, self.wrapper, self.reason = inner, wrapper, None

    def reset(self, seed: int | None = None):
        self.inner.reset(seed)

    def step(self, obs, policy_action: np.ndarray) -> tuple[np.ndarray, bool]:
        a, took = self.inner.step(obs, policy_action)
        self.reason = self.inner.reason
        return (self.wrapper.sym.action_from_env(a) if took else a), took

    def close(self):
        if hasattr(self.inner, "close"):
            self.inner.close()


def make_intervener(kind: str | None, env, seed: int | None = None):
    """--intervene KIND for `env`, the env the policy acts in (the symmetry wrapper or not; keyboard: its base env
    must have render_mode="human"); None / "" / "none": None."""
    if not kind or kind == "none":
        return None
    raw = env.unwrapped
    if kind == "scripted":
        inner = ScriptedIntervention(raw, seed=seed)
    else:
        import devices  # pyspacemouse / the pybullet GUI only when a person is asked for
        if kind not in ("keyboard", "spacemouse"):
            raise ValueError(f"--intervene: unknown kind {kind!r}; choose from {', '.join(KINDS)}")
        inner = DeviceIntervention((devices.KeyboardTeleop if kind == "keyboard" else devices.SpaceMouseTeleop)(raw))
    return _PolicyFrame(inner, env) if hasattr(env, "sym") else inner


def env_kwargs_for(kind: str | None, backend: str) -> dict:
    """What the env needs for a person to intervene in the sim: the GUI for the keyboard, 10 Hz at the wall clock."""
    if kind not in ("keyboard", "spacemouse") or backend != "pybullet":
        return {}
    return {"realtime": True, **({"render_mode": "human"} if kind == "keyboard" else {})}


class EpisodeStore:
    """Stores an episode's transitions as they come: policy steps into `online`, intervened steps into `demo` (the
    online buffer when there is none: --demo-sampling shared), each run of one kind a segment of its own; counts
    the episode's interventions (takeovers) and intervened steps."""

    def __init__(self, online, demo=None):
        self.online, self.demo = online, demo if demo is not None else online
        self.last, self.interventions, self.intervened_steps = None, 0, 0

    def add(self, obs, action, reward, next_obs, terminated: bool, truncated: bool, intervened: bool = False,
            source: int = -1, policy_version: int = -1):
        buf = self.demo if intervened else self.online
        if self.last is not None and buf is not self.last:
            self.last.end_episode()                                  # the other kind's segment ends here
        if intervened and (self.last is not buf or self.intervened_steps == 0):
            self.interventions += 1
        if buf is self.demo and buf is not self.online and buf._open is None and buf.size + MAX_SEGMENT > buf.capacity:
            buf.grow(max(2 * buf.capacity, buf.capacity + 1000))     # the demo buffer never drops a demo
        buf.add(obs, action, reward, next_obs, terminated, truncated, source, policy_version)
        self.intervened_steps += int(intervened)
        self.last = buf

    def end_episode(self) -> tuple[int, int]:
        """At an episode's end (also one cut short) -> (interventions, intervened steps) of it; the counts restart."""
        for b in {id(self.online): self.online, id(self.demo): self.demo}.values():
            b.end_episode()
        out = (self.interventions, self.intervened_steps)
        self.last, self.interventions, self.intervened_steps = None, 0, 0
        return out
