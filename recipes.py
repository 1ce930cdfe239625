"""recipes.py — the named recipes of train.py (`--recipe NAME`): each is a one-line description, the docs section its
numbers come from, and the TrainConfig values it sets (flags given explicitly win over them).

TrainConfig's own defaults are the paper's protocol (the `paper` recipe sets nothing); every other recipe is a
CPU-sized protocol measured in docs/RESULTS.md. `implied_recipe` keeps the commands of the versions before this table
giving the runs they always gave. Imports nothing of the project.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

# the shape-pretrained weights (encoders.SHAPES_WEIGHTS; `pretrain.py shapes-*`, docs/PRETRAINING.md)
WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")


@dataclass(frozen=True)
class Recipe:
    """A named set of TrainConfig values: what it is, the docs section it comes from, the values it sets, and the
    values it sets for one agent only (`--agent` given with the recipe)."""
    description: str
    source: str
    overrides: dict
    by_agent: dict = field(default_factory=dict)


# The CPU protocol (the previous default): batch 32, UTD 2, half a learner step per env step, BC warm start and
# TD3+BC term (not in the paper), 1000 env steps. The other CPU recipes start from it.
CPU_PROTOCOL = dict(utd=2, batch_size=32, updates_per_step=0.5, training_starts=300, bc_warmstart=500,
                    bc_feature_dropout=0.5, bc_weight=4.0, bc_min_std=0.1, steps=1000, eval_every=250,
                    checkpoint_every=250)
# SAC on state (env steps cost ~2 ms, the learner sets the pace): batch 128, UTD 4, one learner step per env step
SAC_STATE = dict(CPU_PROTOCOL, agent="sac", obs="state", steps=5000, batch_size=128, utd=4, updates_per_step=1.0,
                 eval_every=500)
# Frozen pretrained encoder, no augmentation: the replay buffers cache the frozen part's output, so a learner step
# costs about what SAC on state costs, and SAC_STATE's learner fits
FROZEN = dict(SAC_STATE, agent="drq", freeze_encoder=True, augment=False, steps=10_000)
# BC on the scripted demos (steps = gradient steps): std floor 0.1, state = gripper, force, pos (with the full state
# the net keys on the demos' action history, its own past outputs); the reference's recipe is bc-paper
# The frozen recipe on encoders pretrained WITHOUT privileged labels: shape classification of procedural objects
# (shapes.py). ResNet10's trunk and the pretrained PointNet's MLP are always frozen (no --freeze-encoder for them).
SHAPES = {"depth": dict(obs="depth", encoder="depth-pretrained"),
          "voxel": dict(obs="voxel", encoder="voxnet-pretrained"),
          "rgb": dict(obs="rgb", encoder="resnet10", freeze_encoder=False),
          "pointnet": dict(obs="voxel", encoder="pointnet", freeze_encoder=False)}
SHAPES_FILE = {"depth": "depth", "voxel": "voxnet", "rgb": "resnet10", "pointnet": "pointnet"}
BC = dict(CPU_PROTOCOL, agent="bc", obs="state", steps=2000, batch_size=2048, state_mask="gripper_force_pos",
          bc_min_std=0.1, eval_every=500, eval_episodes=10, checkpoint_every=500)
PAPER_BC = dict(steps=5000, batch_size=2048, state_mask="all", bc_min_std=1e-5,
                eval_every=1000, eval_episodes=10, checkpoint_every=1000)

RECIPES = {
    "cpu": Recipe("frozen sim-pretrained depth CNN (RLPD, trunk cache), 3000 env steps: the default",
                  "docs/RESULTS.md, Depth against voxels, both frozen",
                  dict(FROZEN, obs="depth", encoder="depth-pretrained", steps=3000, eval_every=500)),
    "drq-voxel": Recipe("DrQ on voxels from scratch, the CPU protocol (batch 32, UTD 2), 1000 env steps",
                        "docs/RESULTS.md, The drq-voxel recipe and the shipped DrQ-voxel policy", CPU_PROTOCOL),
    "paper": Recipe("the paper's protocol: UTD 8, batch 128 (SAC: 2048), 20k env steps, no warm start",
                    "README, The paper's policies as commands", {},
                    by_agent={"sac": dict(batch_size=2048), "bc": PAPER_BC}),
    "sac-state": Recipe("SAC on the 27-D state, batch 128, UTD 4, 5000 env steps",
                        "docs/RESULTS.md, Baselines (2) BC and (3) SAC", SAC_STATE),
    "frozen-voxel": Recipe("frozen pretrained VoxNet (RLPD, trunk cache), 10k env steps",
                           "docs/RESULTS.md, RL that improves on the demos",
                           dict(FROZEN, obs="voxel", encoder="voxnet-pretrained")),
    "frozen-depth": Recipe("frozen sim-pretrained depth CNN (RLPD, trunk cache), 10k env steps",
                           "docs/RESULTS.md, Depth against voxels, both frozen",
                           dict(FROZEN, obs="depth", encoder="depth-pretrained")),
    **{f"frozen-{rep}-shapes": Recipe(
        f"frozen shape-pretrained {SHAPES[rep]['encoder']} on {SHAPES[rep]['obs']} (no seal labels; RLPD, trunk "
        f"cache), 10k env steps",
        "docs/PRETRAINING.md, The representation comparison",
        dict(FROZEN, **SHAPES[rep], pretrained=os.path.join(WEIGHTS_DIR, f"{SHAPES_FILE[rep]}_shapes.pt")))
       for rep in SHAPES},
    "frozen-voxel-ssl": Recipe("frozen self-supervised VoxNet (masked occupancy, no labels; RLPD, trunk cache), 10k "
                               "env steps", "docs/PRETRAINING.md, The representation comparison",
                               dict(FROZEN, **SHAPES["voxel"], pretrained=os.path.join(WEIGHTS_DIR, "voxnet_ssl.pt"))),
    "bc": Recipe("BC on the demos: 2000 gradient steps, batch 2048, gripper/force/pos state, std floor 0.1",
                 "docs/RESULTS.md, Baselines (2) BC and (3) SAC", BC),
    "bc-paper": Recipe("the reference's BC: full state, std floor 1e-5, 5000 gradient steps, batch 2048",
                       "docs/RESULTS.md, Baselines (2) BC and (3) SAC", dict(PAPER_BC, agent="bc", obs="state")),
}


def implied_recipe(given: dict) -> str:
    """The recipe when --recipe is not given (the rules of the presets before the recipes table, so that those
    commands give the same run): --agent bc -> bc; --agent sac --obs state -> sac-state; --freeze-encoder with
    --obs voxel (or no --obs) / depth -> frozen-voxel / frozen-depth; any other --agent, --obs or --encoder ->
    drq-voxel (the CPU protocol for any observation); none of these -> cpu. A recipe implied by these flags sets
    the protocol only: --agent and --obs stay as given or TrainConfig's defaults (--agent bc alone: BC on voxels,
    as before; --recipe bc: on the state)."""
    agent, obs = given.get("agent"), given.get("obs")
    if agent == "bc":
        return "bc"
    if agent == "sac" and obs == "state":
        return "sac-state"
    if given.get("freeze_encoder") and obs in (None, "voxel", "depth"):
        return "frozen-depth" if obs == "depth" else "frozen-voxel"
    if {"agent", "obs", "encoder"} & set(given):
        return "drq-voxel"
    return "cpu"


def recipe_values(name: str, agent: str | None = None) -> dict:
    """The TrainConfig values recipe `name` sets (with its by_agent values for `agent`)."""
    r = RECIPES[name]
    return {**r.overrides, **r.by_agent.get(agent or r.overrides.get("agent", "drq"), {})}


def recipes_help() -> str:
    w = max(map(len, RECIPES)) + 1
    return "recipes (--recipe NAME; flags given explicitly win):\n" + "\n".join(
        f"  {n:{w}s}{r.description}\n  {'':{w}s}({r.source})" for n, r in RECIPES.items())
