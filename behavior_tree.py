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

# ------------------------------------------------------------------------------------ behaviour tree
DOWN = np.array([0, 0, 1, 0, 0, 0, 0], dtype=np.float32)   # full-speed descent, 2 cm/step (reference §10)
UP = np.array([0, 0, -1, 0, 0, 0, 0], dtype=np.float32)
SUCK = np.array([0, 0, 1, 0, 0, 0, 1], dtype=np.float32)   # keep pushing down while sucking
CONTACT_FORCE_N = -3.0      # state[11] (force z, N, x1) below this = contact; contact pushes the tool back (< 0)
STATUS_GRIPPED = 0.5        # state[8] (grip status) above this = object attached
STATUS_EMPTY = -0.5         # state[8] below this = sucking with nothing attached
N_UP, N_SIDE, N_SUCK = 4, 6, 3   # failed grip: 4x up then 6x a random unit xy step; contact: 3x suck
I_STATUS, I_FORCE_Z = 8, 11  # indices in the 27-D state (env.STATE_LAYOUT: gripper 7:9, force 9:12)


@dataclass
class BTMemory:
    """What the tree remembers between steps: queued actions (returned first) and the latched 'gripped'."""
    queue: list = field(default_factory=list)
    gripped: bool = False


def bt_action(state: np.ndarray, memory: BTMemory, rng: np.random.Generator) -> np.ndarray:
    """One tick of the paper's behaviour tree (reference §10), on the 27-D state. Mutates `memory`.
    1. a queued action is returned first; 2. grip status > 0.5 -> up, for good; 3. force z < -3 N (contact):
    status < -0.5 (sucking, nothing attached) -> queue 4x up then 6x a random unit xy direction, else queue
    3x suck; 4. otherwise down."""
    state = np.asarray(state, dtype=np.float32).reshape(-1)
    if memory.queue:
        return memory.queue.pop(0).copy()
    if memory.gripped or state[I_STATUS] > STATUS_GRIPPED:
        memory.gripped = True
        return UP.copy()
    if state[I_FORCE_Z] < CONTACT_FORCE_N:
        if state[I_STATUS] < STATUS_EMPTY:
            d = rng.random(2) - 0.5                     # as the reference: uniform in a square, normalised
            d = d / max(np.linalg.norm(d), 1e-9)
            side = np.array([d[0], d[1], 0, 0, 0, 0, 0], dtype=np.float32)
            memory.queue = [UP.copy() for _ in range(N_UP)] + [side.copy() for _ in range(N_SIDE)]
        else:
            memory.queue = [SUCK.copy() for _ in range(N_SUCK)]
        return memory.queue.pop(0).copy()
    return DOWN.copy()


class BehaviorTree:
    """The BT as a policy: reset(seed) re-seeds the retry directions and clears the memory; act(obs) reads
    obs["state"]."""
    obs_keys = ("state",)

    def __init__(self, seed: int | None = None):
        self.seed = seed
        self.reset(seed)

    def reset(self, seed: int | None = None):
        self.rng = np.random.default_rng(self.seed if seed is None else seed)
        self.memory = BTMemory()

    def act(self, obs: dict) -> np.ndarray:
        if "state" not in obs:
            raise ValueError(f"BehaviorTree needs obs['state'] (27-D), got keys {sorted(obs)}")
        return bt_action(obs["state"], self.memory, self.rng)
