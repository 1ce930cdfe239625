"""teleop.py — record demonstrations: keyboard (pybullet GUI), SpaceMouse (real arm or sim), or the scripted expert.

    python teleop.py --device scripted --episodes 20 --obs voxel --boxes seen --seed 0 --out demos/voxel_20.npz
    python teleop.py --device keyboard --episodes 5 --obs voxel --out demos/kb.npz
    python teleop.py --device spacemouse --backend real --env-kw '{"robot_ip": "192.168.1.10"}' --out demos/real.npz

The devices (keyboard, SpaceMouse) live in devices.py.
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

from dataclasses import dataclass
from typing import Literal

import cli
import env as env_mod
import episodes
from behavior_tree import ScriptedExpert
from cli import doc
from devices import KeyboardTeleop, SpaceMouseTeleop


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
