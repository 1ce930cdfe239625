"""pretrain.py — pretraining of the encoders that the paper freezes or fine-tunes: a VoxNet (or the depth CNN) trained
as a classifier, then its convolutions kept.

    python pretrain.py voxnet --source sim --out weights/voxnet_sim.pt   # sim grids, labelled by what is under the cup
    python pretrain.py voxnet --source modelnet --root ModelNet10/        # the paper's ModelNet10 (.off folders)
    python pretrain.py depth --out weights/depth_sim.pt                   # the depth CNN on sim depth images
    python pretrain.py shapes-voxnet|shapes-depth|shapes-rgb|shapes-pointnet  # procedural shapes (shapes.py): no seals
    python pretrain.py ssl-voxnet --out weights/voxnet_ssl.pt             # no labels: masked occupancy on sim grids
    python pretrain.py info                                               # parameter counts of every encoder

Owns: the classifier head and its training loop (`Classifier`, `train_classifier`, DrQ-shift augmentation), the data
(ModelNet .off meshes voxelized with open3d, or sim views from env.BoxPickEnv labelled by `under_cup_label` from the
simulator's ground truth, or shapes.py's procedural objects labelled by their class, which says nothing about seals),
the self-supervised objective (`MaskedOccupancy`: no labels at all, the VoxNet fills in blanked blocks of unlabeled
sim grids) and the CLI. The encoders themselves live in encoders.py; the shipped weights' commands and numbers are in
docs/RESULTS.md (sim labels: the shipped files were made when this CLI was `python encoders.py pretrain-voxnet |
pretrain-depth`, the command their meta records) and docs/PRETRAINING.md (shapes).
"""
from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import cli
import shapes
import sim
from backend import VOXEL_SHAPE
from cli import doc
from encoders import (
    DEPTH_SIM_WEIGHTS,
    ENCODER_KINDS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    LEAKY_SLOPE,
    PIXEL_MAX,
    SHAPES_WEIGHTS,
    SSL_WEIGHTS,
    VOXNET_SIM_WEIGHTS,
    VOXNET_WIDTHS,
    DepthEncoder,
    PointNetEncoder,
    ResNetTrunk,
    VoxNet,
    make_encoder,
    param_counts,
    random_shift_2d,
    random_shift_3d,
)
from env import BoxPickEnv, load_boxes
from fast import pick_device
from files import atomic_torch_save, atomic_write

# ---------------------------------------------------------------------------------------------- the classifier
# What differs between the two pretrainable encoders: the obs key, the batch's rank (N + one observation), the DrQ
# shift and its pad (the policy's own augmentation), and the shipped weights file.
PRETRAIN = {"voxnet": {"key": "voxel", "ndim": 4, "what": "(N, X, Y, Z) grids", "shift": random_shift_3d, "pad": 3,
                       "out": VOXNET_SIM_WEIGHTS},
            "depth": {"key": "depth", "ndim": 5, "what": "(N, cameras, H, W, 1) depth images",
                      "shift": random_shift_2d, "pad": 4, "out": DEPTH_SIM_WEIGHTS},
            "resnet10": {"key": "rgb", "ndim": 4, "what": "(N, H, W, 3) RGB images", "shift": random_shift_2d, "pad": 4,
                         "out": SHAPES_WEIGHTS["resnet10"]},
            "pointnet": {"key": "voxel", "ndim": 4, "what": "(N, X, Y, Z) grids", "shift": random_shift_3d, "pad": 3,
                         "out": SHAPES_WEIGHTS["pointnet"]}}
SHAPES_MODES = {"shapes-voxnet": "voxnet", "shapes-depth": "depth", "shapes-rgb": "resnet10",
                "shapes-pointnet": "pointnet"}   # pretrain.py mode -> the encoder it pretrains on shapes.py's objects


class TrainableResNet10(nn.Module):
    """SERL's ResNet10 trunk (encoders.ResNetTrunk, stages 1/1/1/1, GroupNorm 4), every layer trainable, fed as the
    frozen `resnet10` encoder feeds it (uint8 RGB / 255, ImageNet mean/std), then a global average pool:
    rgb (B, 128, 128, 3) uint8 -> (B, 512, 4, 4) -> (B, 512). save_pt writes the trunk in encoders.py's
    suction-serl-resnet10-v1 layout (torchvision keys) in float16: 9.8 MB instead of 19.6 MB; the encoder loads it
    into float32."""

    out_dim = 512

    def __init__(self):
        super().__init__()
        self.trunk = ResNetTrunk((1, 1, 1, 1), "group")
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, rgb):
        x = rgb.permute(0, 3, 1, 2).float().div(PIXEL_MAX)          # (B, 128, 128, 3) -> (B, 3, 128, 128) in [0, 1]
        return self.trunk((x - self.mean) / self.std).mean((2, 3))  # (B, 512, 4, 4) -> (B, 512)

    def save_pt(self, path: str, meta: dict | None = None) -> None:
        sd = {k: v.detach().cpu().half().contiguous() for k, v in self.trunk.state_dict().items()}
        atomic_torch_save({"format": "suction-serl-resnet10-v1", "state_dict": sd,
                           "meta": json.loads(json.dumps(meta or {}))}, path)


class Classifier(nn.Module):
    """Pretraining model: an encoder (all layers trainable) + a linear class head on its output. encoder "voxnet":
    the 64/64/32 VoxNet (or `widths`) on voxel grids; "depth": the depth CNN on the two wrist depth images;
    "resnet10": SERL's ResNet10 on RGB (TrainableResNet10); "pointnet": the PointNet on voxel grids."""

    def __init__(self, n_classes: int, encoder: str = "voxnet", widths=VOXNET_WIDTHS["voxnet-pretrained"],
                 shape=VOXEL_SHAPE, amp: bool | None = None):
        super().__init__()  # shape: one observation's, (X, Y, Z) voxels or (cameras, H, W, 1) depth
        if encoder == "voxnet":
            self.encoder = VoxNet(widths, frozen=False, grid=shape, amp=amp, kind="voxnet-pretrained")
        elif encoder == "depth":
            self.encoder = DepthEncoder(num_cameras=shape[0], image_size=shape[1], amp=amp)
        elif encoder == "resnet10":
            self.encoder = TrainableResNet10()
        elif encoder == "pointnet":
            self.encoder = PointNetEncoder(grid=shape, amp=amp)
        else:
            raise ValueError(f"Classifier: encoder must be one of {', '.join(PRETRAIN)}, got {encoder!r}")
        self.classifier = nn.Linear(self.encoder.out_dim, n_classes)

    def forward(self, x):                         # (B, ...) uint8 -> (B, n_classes) logits
        return self.classifier(self.encoder(x))


def random_rot90_z(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A copy of grids x (B, X, Y, Z), X == Y, each turned by a random k*90 deg about z (a loop over k, not samples)."""
    ks = torch.randint(0, 4, (len(x),), generator=generator)
    x = x.clone()
    for k in (1, 2, 3):
        x[ks == k] = torch.rot90(x[ks == k], k, dims=(1, 2))
    return x


def train_classifier(x: np.ndarray, labels: np.ndarray, classes: list[str], *, encoder: str = "voxnet",
                     widths=VOXNET_WIDTHS["voxnet-pretrained"], epochs: int = 10, batch: int = 32,
                     lr: float = 1e-3, val_frac: float = 0.2, seed: int = 0, shift_pad: int | None = None,
                     rot90: bool = False, balanced: bool = True, device: str | None = None,
                     amp: bool | None = None, progress: bool = True) -> tuple[nn.Module, dict]:
    """Train a Classifier on uint8 observations with integer labels (N,); returns (encoder, history).
    encoder "voxnet" / "pointnet": grids (N, X, Y, Z); "depth": depth images (N, cameras, H, W, 1); "resnet10": RGB
    (N, H, W, 3).

    Augmentation: the DrQ shift of the policy's own training, random_shift_3d (pad shift_pad, default 3) for grids,
    random_shift_2d (default pad 4, a shift per image) for depth; and, with rot90 (voxel grids with square X/Y only),
    a random k*90 deg turn about the grid's z axis per sample (used for the sim: what lies under the cup does not
    change with the turn; a turned depth image is no view the wrist cameras can have, so depth gets none).
    balanced: cross-entropy weighted by inverse class frequency (the sim's classes are far from balanced).
    A fixed, seeded split keeps val_frac of the samples out for history["val_acc"] (and, at the end, the confusion
    matrix history["val_confusion"] and the mean per-class recall history["val_balanced_acc"])."""
    if len(x) != len(labels) or len(x) == 0:
        raise ValueError(f"train_classifier: {len(x)} observations but {len(labels)} labels")
    dev = pick_device(device)
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    n = len(x)
    perm = torch.randperm(n, generator=g)
    n_val = int(round(n * val_frac)) if n > 1 else 0
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    x_all = torch.as_tensor(np.asarray(x, dtype=np.uint8))
    y_all = torch.as_tensor(np.asarray(labels, dtype=np.int64))
    if encoder not in PRETRAIN:
        raise ValueError(f"train_classifier: encoder must be one of {', '.join(PRETRAIN)}, got {encoder!r}")
    spec = PRETRAIN[encoder]
    if x_all.dim() != spec["ndim"] or encoder == "depth" and x_all.shape[-1] != 1 \
            or encoder == "resnet10" and x_all.shape[-1] != 3:
        raise ValueError(f"train_classifier: {encoder} takes {spec['what']}, got {tuple(x_all.shape)}")
    if rot90 and (encoder != "voxnet" or x_all.shape[1] != x_all.shape[2]):
        raise ValueError(f"train_classifier: rot90 needs voxel grids with a square X/Y, got {encoder} "
                         f"{tuple(x_all.shape[1:])}")
    shift_pad = spec["pad"] if shift_pad is None else shift_pad
    shift = spec["shift"]
    model = Classifier(len(classes), encoder, widths, tuple(x_all.shape[1:]), amp=amp).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    counts = torch.bincount(y_all[tr_idx], minlength=len(classes)).float()
    weight = (counts.sum() / (len(classes) * counts.clamp(min=1))).clamp(max=10.0).to(dev) if balanced else None
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs * math.ceil(len(tr_idx) / batch)))
    hist = {"loss": [], "train_acc": [], "val_acc": [], "classes": list(classes), "n_train": len(tr_idx),
            "n_val": n_val}
    bar = tqdm(range(epochs), desc=f"pretrain-{encoder}", disable=not progress)
    for _ in bar:
        model.train()
        order = tr_idx[torch.randperm(len(tr_idx), generator=g)]
        tot, correct, seen = 0.0, 0, 0
        for i in range(0, len(order), batch):
            idx = order[i:i + batch]
            xb, yb = x_all[idx], y_all[idx]
            if rot90:
                xb = random_rot90_z(xb, g)
            xb = shift(xb, shift_pad, generator=g) if shift_pad > 0 else xb
            xb, yb = xb.to(dev), yb.to(dev)
            logits = model(xb)
            loss = F.cross_entropy(logits.float(), yb, weight=weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()                                # cosine decay of lr over all steps
            tot += loss.item() * len(idx)
            correct += int((logits.argmax(1) == yb).sum())
            seen += len(idx)
        hist["loss"].append(tot / max(seen, 1))
        hist["train_acc"].append(correct / max(seen, 1))
        hist["val_acc"].append(evaluate_classifier(model, x_all[val_idx], y_all[val_idx], batch, dev)
                               if n_val else float("nan"))
        bar.set_postfix(loss=f"{hist['loss'][-1]:.3f}", val_acc=f"{hist['val_acc'][-1]:.3f}")
    if n_val:
        cm = confusion_matrix(model, x_all[val_idx], y_all[val_idx], len(classes), batch, dev)
        recall = [cm[i, i] / cm[i].sum() for i in range(len(classes)) if cm[i].sum()]
        hist["val_confusion"], hist["val_balanced_acc"] = cm.tolist(), float(np.mean(recall))
    model.encoder.cpu()
    return model.encoder, hist


@torch.no_grad()
def evaluate_classifier(model: nn.Module, x: torch.Tensor, y: torch.Tensor, batch: int = 64, device=None) -> float:
    """Accuracy of `model` on uint8 grids x (N, ...) and labels y (N,)."""
    model.eval()
    dev = pick_device(device)
    correct = sum(int((model(x[i:i + batch].to(dev)).argmax(1) == y[i:i + batch].to(dev)).sum())
                  for i in range(0, len(x), batch))
    return correct / max(len(x), 1)


@torch.no_grad()
def confusion_matrix(model: nn.Module, x: torch.Tensor, y: torch.Tensor, n_classes: int, batch: int = 64,
                     device=None) -> np.ndarray:
    """(n_classes, n_classes) counts, rows = true class, columns = predicted."""
    model.eval()
    dev = pick_device(device)
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    for i in range(0, len(x), batch):
        pred = model(x[i:i + batch].to(dev)).argmax(1).cpu().numpy()
        np.add.at(cm, (y[i:i + batch].numpy(), pred), 1)
    return cm


def voxelize_mesh(path: str, grid=VOXEL_SHAPE, margin: int = 3) -> np.ndarray:
    """A mesh file (.off, any format open3d reads) -> uint8 occupancy grid: centred, scaled so its largest extent
    fills the grid less `margin` voxels per side (aspect kept), voxelized with open3d. (X, Y, Z) uint8 0/1."""
    import open3d as o3d  # lazy: only pretraining needs it
    mesh = o3d.io.read_triangle_mesh(path)
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise ValueError(f"{path}: no triangles read (not a mesh open3d can read?)")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    g = np.asarray(grid, dtype=np.float64)
    scale = float(np.min((g - 2 * margin) / np.maximum(hi - lo, 1e-9)))     # voxels per mesh unit
    mesh.vertices = o3d.utility.Vector3dVector((v - (lo + hi) / 2) * scale + g / 2)
    vg = o3d.geometry.VoxelGrid.create_from_triangle_mesh_within_bounds(mesh, 1.0, np.zeros(3), g)
    idx = np.array([vx.grid_index for vx in vg.get_voxels()], dtype=np.int64).reshape(-1, 3)
    idx = idx[np.all((idx >= 0) & (idx < np.asarray(grid)), axis=1)]       # the bounds do not crop (env-scout §3)
    out = np.zeros(grid, dtype=np.uint8)
    out[tuple(idx.T)] = 1
    return out


def load_modelnet_folder(root: str, split: str = "train", grid=VOXEL_SHAPE, max_per_class: int | None = None,
                         progress: bool = True) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A ModelNet-layout folder (root/<class>/<split>/*.off) -> grids (N, X, Y, Z) uint8, labels (N,), class names."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"ModelNet folder not found: {root}")
    classes = sorted(c for c in os.listdir(root) if os.path.isdir(os.path.join(root, c, split)))
    if not classes:
        raise ValueError(f"{root}: no <class>/{split}/ folders (ModelNet layout expected)")
    files = []
    for ci, c in enumerate(classes):
        fs = sorted(glob.glob(os.path.join(root, c, split, "*.off")))[:max_per_class]
        files += [(f, ci) for f in fs]
    if not files:
        raise ValueError(f"{root}: no .off files under <class>/{split}/")
    grids = np.stack([voxelize_mesh(f, grid) for f, _ in tqdm(files, desc=f"voxelize {split}", disable=not progress)])
    return grids, np.array([c for _, c in files], dtype=np.int64), classes


# --- (b) pretraining data from the sim: what lies under the cup
UNDER_CUP_CLASSES = ("flat", "edge", "zip_tie", "hole", "dent", "tilt", "off")


def under_cup_label(priv: dict, tie_w: float = sim.TIE_W, seal_angle_deg: float = sim.SEAL_ANGLE_DEG) -> str:
    """What lies under the cup, from the sim's privileged state (env.unwrapped.privileged()).

    The cup axis from the lip centre is intersected with the box's top face (box_pos = the box centre, top at +size_z/2
    in the box frame) and the cup disc (radius cup_radius) there is classified, first match wins:
    off (the axis misses the top) | edge (the disc crosses the top's border) | hole (the disc meets the hole) |
    zip_tie (the disc meets a strap) | dent (the disc meets the lowered cross of a dented top: env.py lowers the centre
    and edge-middle tiles of a 3x3 tiling) | tilt (cup axis more than the seal angle off the top's normal) | flat.
    The categories are env.py's seal-failure names (seal_check), judged from geometry instead of a grip attempt."""
    from scipy.spatial.transform import Rotation
    box = priv["box"]
    r = float(priv["cup_radius"])
    rb = Rotation.from_quat(priv["box_quat"])
    sx, sy, sz = box.size
    origin = rb.inv().apply(np.asarray(priv["tool_pos"]) - np.asarray(priv["box_pos"]))   # lip centre, box frame
    axis = rb.inv().apply(Rotation.from_quat(priv["tool_quat"]).apply([0.0, 0.0, 1.0]))  # approach axis, box frame
    if axis[2] > -1e-6:                                          # not pointing down at the top face
        return "off"
    t = (sz / 2 - origin[2]) / axis[2]
    u, v = (origin + t * axis)[:2]                               # hit point on the top face, box frame
    if abs(u) > sx / 2 or abs(v) > sy / 2:
        return "off"
    if abs(u) > sx / 2 - r or abs(v) > sy / 2 - r:
        return "edge"
    if box.hole is not None:
        cx, cy, w, h = box.hole
        du, dv = max(abs(u - cx) - w / 2, 0.0), max(abs(v - cy) - h / 2, 0.0)
        if du * du + dv * dv < r * r:                            # disc meets the hole rectangle
            return "hole"
    for off, yaw in box.zip_ties:
        y = math.radians(yaw)
        if abs(-math.sin(y) * u + math.cos(y) * v - off) < r + tie_w / 2:   # distance to the strap's centre line
            return "zip_tie"
    if box.dent > 0 and (abs(u) < sx / 6 + r or abs(v) < sy / 6 + r):
        return "dent"
    tilt_deg = math.degrees(math.acos(min(1.0, -float(axis[2]))))            # cup axis vs the top's normal
    if tilt_deg > seal_angle_deg + sim.SEAL_ANGLE_SOFT_DEG * (1 - box.rigidity):
        return "tilt"
    return "flat"


def generate_sim_views(samples: int, seed: int = 0, boxes: str = "seen", margin: float = 0.02,
                       focus_frac: float = 0.5, focus_xy: float = 0.035, offset_z: tuple = (-0.015, 0.02),
                       offset_rot: float = 0.2, key: str = "voxel",
                       progress: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """Observations `key` from the sim (voxel grids, or the two wrist depth images with key="depth"), labelled with
    what lies under the cup (under_cup_label).

    Sample i resets box i % n_boxes with a start_offset [dx, dy, dz, rx, ry, rz] (start frame, m / rotation vector rad):
    dx, dy uniform over the box top plus `margin` (so edges and off-box views are common) or, for a `focus_frac`
    share, within +-focus_xy of the top's centre (where holes, straps and dents sit); dz uniform in offset_z;
    rx, ry uniform in +-offset_rot (some views exceed the 12 deg seal angle: "tilt"), rz uniform in +-pi.
    One env.reset per sample (no physics stepping). Returns observations (N, 50, 50, 40) (voxel) or (N, 2, 128, 128, 1)
    (depth) uint8, labels (N,) int64 into UNDER_CUP_CLASSES and {"box": names, "offsets": (N, 6), "env_sha1"}."""
    if key not in ("voxel", "depth"):
        raise ValueError(f"generate_sim_views: key must be voxel or depth, got {key!r}")
    e = BoxPickEnv(obs=(key,), boxes=boxes, seed=seed)
    rng = np.random.default_rng(seed)
    specs = load_boxes(boxes)
    grids = np.zeros((samples, *e.observation_space[key].shape), dtype=np.uint8)
    labels = np.zeros(samples, dtype=np.int64)
    names, offsets = [], np.zeros((samples, 6), dtype=np.float32)
    try:
        for i in tqdm(range(samples), desc=f"sim {key}", disable=not progress):
            bi = i % len(specs)
            sx, sy, _ = specs[bi].size
            half = np.array([sx / 2 + margin, sy / 2 + margin]) if rng.random() >= focus_frac else np.full(2, focus_xy)
            off = np.concatenate([rng.uniform(-half, half), rng.uniform(*offset_z, 1),
                                  rng.uniform(-offset_rot, offset_rot, 2), rng.uniform(-np.pi, np.pi, 1)])
            obs, _ = e.reset(seed=seed + i, options={"box_index": bi, "start_offset": off.tolist()})
            priv = e.unwrapped.privileged()
            grids[i] = obs[key]
            labels[i] = UNDER_CUP_CLASSES.index(under_cup_label(priv))
            names.append(priv["box"].name)
            offsets[i] = off
    finally:
        e.close()
    with open(sim.__file__, "rb") as f:  # the physics and seal model that made the labels
        env_sha1 = hashlib.sha1(f.read()).hexdigest()
    return grids, labels, {"box": names, "offsets": offsets, "env_sha1": env_sha1}


# ---------------------------------------------------------------------------------------------- self-supervised
# Masked occupancy (after masked autoencoders, on voxels): blank a random share of the grid's 1 cm blocks, predict the
# whole grid's occupancy at 4 mm from the VoxNet's conv features. Needs no label, privileged or not.
SSL_BLOCK = 5          # voxels per side of a blanked block (1 cm at 2 mm): (50, 50, 40) is (10, 10, 8) blocks
SSL_POOL = 2           # the target: occupancy max-pooled 2x2x2, (25, 25, 20) cells of 4 mm


class MaskedOccupancy(nn.Module):
    """The VoxNet (all layers trainable) on a grid with blanked blocks; a small decoder on its conv3 feature map
    (F3, 5, 5, 4): ConvTranspose3d x5 up to (25, 25, 20), a 3x3x3 conv to one logit per 4 mm cell."""

    def __init__(self, widths=VOXNET_WIDTHS["voxnet-pretrained"], grid=VOXEL_SHAPE):
        super().__init__()
        if any(g % (SSL_BLOCK * SSL_POOL) for g in grid):
            raise ValueError(f"MaskedOccupancy: every grid side must be a multiple of {SSL_BLOCK * SSL_POOL}, got "
                             f"{tuple(grid)}")
        self.encoder = VoxNet(widths, frozen=False, grid=grid, kind="voxnet-pretrained")
        self.cells = tuple(g // (SSL_BLOCK * SSL_POOL) for g in grid)          # conv3's map: (5, 5, 4)
        self.up = nn.ConvTranspose3d(widths[2], 16, SSL_BLOCK, SSL_BLOCK)        # -> (25, 25, 20)
        self.out = nn.Conv3d(16, 1, 3, padding=1)

    def forward(self, voxel: torch.Tensor) -> torch.Tensor:     # (B, X, Y, Z) uint8 -> (B, X/2, Y/2, Z/2) logits
        e = self.encoder
        f = e._conv3_to_flatten(e._conv1_to_pool(voxel))          # (B, 100*F3), channels-last order
        f = f.view(len(voxel), *self.cells, -1).movedim(-1, 1)    # (B, F3, 5, 5, 4)
        return self.out(F.leaky_relu(self.up(f), LEAKY_SLOPE)).squeeze(1)


def block_mask(n: int, grid, ratio: float, generator: torch.Generator) -> torch.Tensor:
    """(n, X, Y, Z) bool: each SSL_BLOCK^3 block blanked with probability `ratio`, independently per sample."""
    blocks = torch.rand((n, *(g // SSL_BLOCK for g in grid)), generator=generator) < ratio
    for d in (1, 2, 3):
        blocks = blocks.repeat_interleave(SSL_BLOCK, dim=d)
    return blocks


def occupancy_target(voxel: torch.Tensor) -> torch.Tensor:
    """(B, X, Y, Z) uint8 -> (B, X/2, Y/2, Z/2) float: a 4 mm cell is occupied if any of its voxels is."""
    return F.max_pool3d(voxel.unsqueeze(1).float(), SSL_POOL).squeeze(1)


def iou(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Intersection over union of two boolean occupancy tensors (1.0 when both are empty)."""
    union = int((pred | target).sum())
    return int((pred & target).sum()) / union if union else 1.0


def train_masked_occupancy(x: np.ndarray, *, widths=VOXNET_WIDTHS["voxnet-pretrained"], epochs: int = 8,
                           batch: int = 32, lr: float = 1e-3, mask_ratio: float = 0.3, val_frac: float = 0.2,
                           seed: int = 0, shift_pad: int = 3, device: str | None = None,
                           progress: bool = True) -> tuple[nn.Module, dict]:
    """Fit MaskedOccupancy on unlabeled grids x (N, X, Y, Z) uint8; returns (encoder, history).

    Each batch gets the policy's DrQ shift (random_shift_3d, pad 3) and a random k*90 deg turn about z, then its
    blocks are blanked (block_mask); the loss is the BCE of every 4 mm cell of the unblanked grid, occupied cells
    weighted by the training set's empty/occupied ratio (a grid is mostly empty). history["val_iou_blanked"]: the
    held-out IoU on the blanked blocks' cells, where the input shows nothing (a copy of the input scores 0 there);
    history["val_iou"]: on every cell."""
    x_all = torch.as_tensor(np.asarray(x, dtype=np.uint8))
    if x_all.dim() != 4 or len(x_all) < 2:
        raise ValueError(f"train_masked_occupancy: takes (N >= 2, X, Y, Z) grids, got {tuple(x_all.shape)}")
    if not 0 < mask_ratio < 1:
        raise ValueError(f"train_masked_occupancy: mask_ratio must be in (0, 1), got {mask_ratio}")
    if x_all.shape[1] != x_all.shape[2]:
        raise ValueError(f"train_masked_occupancy: the k*90 deg turn needs a square X/Y, got {tuple(x_all.shape[1:])}")
    dev = pick_device(device)
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    perm = torch.randperm(len(x_all), generator=g)
    n_val = max(1, int(round(len(x_all) * val_frac)))
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    grid = tuple(x_all.shape[1:])
    model = MaskedOccupancy(widths, grid).to(dev)
    occ = float(occupancy_target(x_all[tr_idx]).mean())
    pos_weight = torch.tensor(min(100.0, (1 - occ) / max(occ, 1e-6)), device=dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs * math.ceil(len(tr_idx) / batch)))
    vg = torch.Generator().manual_seed(seed + 1)                  # the same held-out masks every epoch
    val_x, val_mask = x_all[val_idx], block_mask(n_val, grid, mask_ratio, vg)
    hist = {"loss": [], "val_iou": [], "val_iou_blanked": [], "occupied_share": occ, "n_train": len(tr_idx),
            "n_val": n_val}
    bar = tqdm(range(epochs), desc="pretrain-ssl-voxnet", disable=not progress)
    for _ in bar:
        model.train()
        order = tr_idx[torch.randperm(len(tr_idx), generator=g)]
        tot = 0.0
        for i in range(0, len(order), batch):
            xb = random_rot90_z(x_all[order[i:i + batch]], g)
            xb = random_shift_3d(xb, shift_pad, generator=g) if shift_pad > 0 else xb
            masked = xb * ~block_mask(len(xb), grid, mask_ratio, g)
            logits = model(masked.to(dev)).float()
            loss = F.binary_cross_entropy_with_logits(logits, occupancy_target(xb).to(dev), pos_weight=pos_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(xb)
        hist["loss"].append(tot / len(tr_idx))
        full, blanked = evaluate_masked_occupancy(model, val_x, val_mask, batch, dev)
        hist["val_iou"].append(full)
        hist["val_iou_blanked"].append(blanked)
        bar.set_postfix(loss=f"{hist['loss'][-1]:.3f}", iou_blanked=f"{blanked:.3f}")
    model.encoder.cpu()
    return model.encoder, hist


@torch.no_grad()
def evaluate_masked_occupancy(model: MaskedOccupancy, x: torch.Tensor, mask: torch.Tensor, batch: int = 32,
                              device=None) -> tuple[float, float]:
    """(IoU over every cell, IoU over the blanked blocks' cells) of the predicted occupancy (logit > 0)."""
    model.eval()
    dev = pick_device(device)
    preds = torch.cat([model((x[i:i + batch] * ~mask[i:i + batch]).to(dev)).cpu() > 0 for i in range(0, len(x), batch)])
    target = occupancy_target(x) > 0
    blanked = occupancy_target(1 - mask.to(torch.uint8)) == 0     # cells wholly inside a blanked block
    return iou(preds, target), iou(preds & blanked, target & blanked)


def read_sim_cache(path: str, name: str, labelled: bool = True) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """A `--data` cache written by write_sim_cache -> (observations, labels, extra); ValueError naming what is wrong
    (`name`: the command that reads it). labelled=False (ssl-voxnet) needs only the `grids` array: labels -> None."""
    try:
        z = np.load(path)
        x = z["grids"]
        labels, classes = (z["labels"], list(z["classes"])) if labelled else (None, None)
    except Exception as err:  # a damaged or foreign cache: one line, naming it
        raise ValueError(f"{name}: {path} is not a readable observation cache ({type(err).__name__}: {err}); "
                         f"delete it to regenerate") from None
    if labelled and classes != list(UNDER_CUP_CLASSES):
        raise ValueError(f"{path}: classes {classes} differ from {list(UNDER_CUP_CLASSES)}")
    return x, labels, ({"env_sha1": str(z["env_sha1"])} if "env_sha1" in z.files else {})


def write_sim_cache(path: str, x: np.ndarray, labels: np.ndarray, extra: dict) -> None:
    """generate_sim_views' output as a `--data` cache (atomic): `pretrain.py voxnet` and `ssl-voxnet` read each
    other's through read_sim_cache (ssl-voxnet ignores the labels)."""
    atomic_write(path, lambda f: np.savez_compressed(
        f, grids=x, labels=labels, classes=np.array(UNDER_CUP_CLASSES), box=np.array(extra["box"]),
        offsets=extra["offsets"], env_sha1=np.array(extra["env_sha1"])))


# ---------------------------------------------------------------------------------------------- CLI
@dataclass
class FitConfig:
    """How either pretraining fits its classifier (PretrainConfig and ShapesConfig add what they train on)."""
    batch: int = doc(32, "batch size")
    lr: float = doc(1e-3, "Adam learning rate (cosine-decayed to 0 over the run)")
    val_frac: float = doc(0.2, "held-out fraction for the accuracy")
    seed: int = doc(0, "seed (data generation and training)")
    threads: int = doc(0, "torch threads (0 = torch's default)")

    def check_fit(self, out: str) -> None:
        """The fit's flags and the --out / --data folders (a subclass's `check` adds its own): one ValueError."""
        for name in ("epochs", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"--lr must be a finite number > 0, got {self.lr}")
        if not 0 < self.val_frac < 1:
            raise ValueError(f"--val-frac must be in (0, 1), got {self.val_frac}")
        if self.threads < 0:
            raise ValueError(f"--threads must be >= 0, got {self.threads}")
        for what, path in (("--out", out), ("--data", getattr(self, "data", ""))):
            folder = os.path.dirname(os.path.abspath(path)) if path else ""
            if path and not os.path.isdir(folder):
                raise ValueError(f"{what} {path}: folder {folder} does not exist")


@dataclass
class PretrainConfig(FitConfig):
    """python pretrain.py voxnet | depth: pretrain the 64/64/32 VoxNet (voxel grids) or the depth CNN
    (the two wrist depth images) as a classifier and write its weights."""
    source: str = doc("sim", "sim (observations from env.py, labels: what lies under the cup) | modelnet (voxnet "
                             "only: a ModelNet-layout folder of .off meshes)")
    out: str = doc("", "weights file to write (default: weights/voxnet_sim.pt, suction-serl-voxnet-v1, or "
                       "weights/depth_sim.pt, suction-serl-depth-v1)")
    root: str = doc("", "modelnet: the folder <root>/<class>/train/*.off")
    max_per_class: int = doc(0, "modelnet: at most this many meshes per class (0 = all)")
    samples: int = doc(3000, "sim: number of observations to generate")
    data: str = doc("", "sim: .npz cache of generated observations (read if it exists, else written)")
    boxes: str = doc("seen", "sim: box set (env.load_boxes argument)")
    epochs: int = doc(15, "training epochs")


def pretrain(cfg: PretrainConfig, encoder: str = "voxnet") -> dict:
    """Run one pretraining as configured (encoder voxnet or depth); writes cfg.out and returns the training history."""
    if encoder not in PRETRAIN:
        raise ValueError(f"pretrain: encoder must be one of {', '.join(PRETRAIN)}, got {encoder!r}")
    name, spec = f"pretrain.py {encoder}", PRETRAIN[encoder]
    key, out = spec["key"], cfg.out or spec["out"]
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    if cfg.source == "modelnet" and encoder == "voxnet":
        if not cfg.root:
            raise ValueError(f"{name}: --source modelnet needs --root <ModelNet folder>")
        x, labels, classes = load_modelnet_folder(cfg.root, "train", max_per_class=cfg.max_per_class or None)
        extra = {}
    elif cfg.source == "sim":
        classes = list(UNDER_CUP_CLASSES)
        if cfg.data and os.path.isfile(cfg.data):
            x, labels, extra = read_sim_cache(cfg.data, name)
            if x.ndim != spec["ndim"]:
                raise ValueError(f"{cfg.data}: holds observations of shape {x.shape[1:]}, not {key} for {name}")
        else:
            x, labels, extra = generate_sim_views(cfg.samples, cfg.seed, cfg.boxes, key=key)
            if cfg.data:
                write_sim_cache(cfg.data, x, labels, extra)
    else:
        raise ValueError(f"{name}: --source must be sim{' or modelnet' if encoder == 'voxnet' else ''}, "
                         f"got {cfg.source!r}")
    t_data = time.time() - t0
    counts = {c: int((labels == i).sum()) for i, c in enumerate(classes)}
    print(f"{name}: {len(x)} observations ({key}) in {t_data:.0f} s, classes {counts}", flush=True)
    enc, hist = train_classifier(x, labels, classes, encoder=encoder, epochs=cfg.epochs, batch=cfg.batch, lr=cfg.lr,
                                 val_frac=cfg.val_frac, seed=cfg.seed,
                                 rot90=cfg.source == "sim" and encoder == "voxnet")
    majority = max(counts.values()) / max(len(labels), 1)
    cm = np.array(hist.get("val_confusion", np.zeros((len(classes),) * 2)))
    per_class = {c: (float(cm[i, i] / cm[i].sum()) if cm[i].sum() else None) for i, c in enumerate(classes)}
    print(f"{name}: held-out accuracy per class {per_class}", flush=True)
    meta = {"config": asdict(cfg), "command": f"python {name} " + " ".join(sys.argv[2:]),
            "classes": classes, "class_counts": counts, "val_acc": hist["val_acc"][-1], "majority_baseline": majority,
            "loss": hist["loss"], "val_acc_history": hist["val_acc"], "val_per_class": per_class,
            "val_balanced_acc": hist.get("val_balanced_acc"),
            "val_confusion": cm.tolist(), "data_seconds": round(t_data),
            "train_seconds": round(time.time() - t0 - t_data), "torch": torch.__version__,
            "env_sha1": extra.get("env_sha1")}
    enc.save_pt(out, meta)
    print(f"{name}: wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB), held-out accuracy "
          f"{hist['val_acc'][-1]:.3f} (majority class {majority:.3f}), mean per-class recall "
          f"{hist.get('val_balanced_acc', float('nan')):.3f} (chance {1 / len(classes):.3f})", flush=True)
    return hist


@dataclass
class ShapesConfig(FitConfig):
    """python pretrain.py shapes-voxnet | shapes-depth | shapes-rgb | shapes-pointnet: pretrain the 64/64/32 VoxNet,
    the depth CNN, SERL's ResNet10 (RGB) or the PointNet as a classifier of shapes.py's procedural objects (box,
    cylinder, sphere, wedge, torus, compound; no seal information), seen as the env sees a box; write its weights."""
    samples: int = doc(1800, "objects to generate (classes balanced: sample i is class i mod 6)")
    out: str = doc("", "weights file to write (default: weights/<voxnet|depth|resnet10|pointnet>_shapes.pt)")
    data: str = doc("", ".npz cache of the generated observations (read if it exists, else written)")
    camera_noise: float = doc(1.0, "D405 depth-noise scale of the renders (sim.d405_noise; 0 = exact)")
    epochs: int = doc(8, "training epochs")

    def out_path(self, encoder: str) -> str:
        """--out, or the shipped weights/<encoder>_shapes.pt (never the sim-label files of PRETRAIN[...]["out"])."""
        return self.out or SHAPES_WEIGHTS[encoder]

    def check(self, encoder: str) -> None:
        """Every input before anything runs: a bad one is one ValueError naming it."""
        if self.samples < 12:
            raise ValueError(f"--samples must be >= 12 (two of each class), got {self.samples}")
        if not (self.camera_noise >= 0 and math.isfinite(self.camera_noise)):
            raise ValueError(f"--camera-noise must be a finite scale >= 0, got {self.camera_noise}")
        self.check_fit(self.out_path(encoder))


def load_shapes_cache(path: str, key: str, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """A `--data` cache written by pretrain_shapes -> (observations, labels); ValueError naming what is wrong."""
    try:
        z = np.load(path)
        x, y, classes, k = z["x"], z["labels"], list(z["classes"]), str(z["key"])
    except Exception as err:  # a damaged or foreign cache: one line, naming it
        raise ValueError(f"{path} is not a readable shapes cache ({type(err).__name__}: {err}); delete it to "
                         f"regenerate") from None
    if k != key or classes != list(shapes.SHAPE_CLASSES) or len(x) != samples:
        raise ValueError(f"{path} holds {len(x)} {k} observations of classes {classes}, not {samples} {key} of "
                         f"{list(shapes.SHAPE_CLASSES)}; delete it or pass another --data")
    return x, y


def pretrain_shapes(cfg: ShapesConfig, encoder: str) -> dict:
    """Shape-classification pretraining of `encoder` (voxnet | depth | resnet10 | pointnet) on shapes.make_dataset;
    writes cfg.out (or the shipped weights/<encoder>_shapes.pt) with its training record in the meta."""
    if encoder not in PRETRAIN:
        raise ValueError(f"pretrain_shapes: encoder must be one of {', '.join(PRETRAIN)}, got {encoder!r}")
    cfg.check(encoder)
    mode = next(m for m, e in SHAPES_MODES.items() if e == encoder)
    name, key = f"pretrain.py {mode}", PRETRAIN[encoder]["key"]
    out = cfg.out_path(encoder)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    classes = list(shapes.SHAPE_CLASSES)
    t0 = time.time()
    cached = bool(cfg.data) and os.path.isfile(cfg.data)
    if cached:
        x, labels = load_shapes_cache(cfg.data, key, cfg.samples)
    else:
        x, labels = shapes.make_dataset(cfg.samples, key, cfg.seed, camera_noise=cfg.camera_noise)
        if cfg.data:
            atomic_write(cfg.data, lambda f: np.savez_compressed(f, x=x, labels=labels, classes=np.array(classes),
                                                                 key=np.array(key)))
    t_data = time.time() - t0
    how = f"read from {cfg.data}" if cached else f"rendered at {len(x) / max(t_data, 1e-9):.1f} samples/s"
    print(f"{name}: {len(x)} {key} observations of {classes} in {t_data:.0f} s ({how})", flush=True)
    widths = VOXNET_WIDTHS["voxnet-pretrained"]
    enc, hist = train_classifier(x, labels, classes, encoder=encoder, widths=widths, epochs=cfg.epochs,
                                 batch=cfg.batch, lr=cfg.lr, val_frac=cfg.val_frac, seed=cfg.seed)
    cm = np.array(hist["val_confusion"])
    per_class = {c: (float(cm[i, i] / cm[i].sum()) if cm[i].sum() else None) for i, c in enumerate(classes)}
    meta = {"config": asdict(cfg), "command": f"python {name} " + " ".join(sys.argv[2:]), "classes": classes,
            "val_acc": hist["val_acc"][-1], "chance": 1 / len(classes), "loss": hist["loss"],
            "val_acc_history": hist["val_acc"], "val_per_class": per_class, "val_confusion": cm.tolist(),
            "n_train": hist["n_train"], "n_val": hist["n_val"], "data_seconds": round(t_data),
            "train_seconds": round(time.time() - t0 - t_data), "torch": torch.__version__}
    enc.save_pt(out, meta)
    print(f"{name}: held-out accuracy per class {per_class}", flush=True)
    print(f"{name}: wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB), held-out accuracy {hist['val_acc'][-1]:.3f} "
          f"on {hist['n_val']} objects (chance {1 / len(classes):.3f}), training {meta['train_seconds']} s",
          flush=True)
    return hist


@dataclass
class SSLConfig(FitConfig):
    """python pretrain.py ssl-voxnet: pretrain the 64/64/32 VoxNet without any label: on unlabeled sim grids (the
    env's own voxel observations around the seen boxes), fill in blanked 1 cm blocks (MaskedOccupancy); write it."""
    samples: int = doc(2000, "sim grids to generate (one env.reset each; generate_sim_views' labels are dropped)")
    out: str = doc("", "weights file to write (default: weights/voxnet_ssl.pt)")
    data: str = doc("", ".npz cache of the grids (read if it exists, else written; `pretrain.py voxnet --source sim "
                        "--data` caches read too)")
    boxes: str = doc("seen", "box set of the grids (env.load_boxes argument)")
    mask_ratio: float = doc(0.3, "share of the 1 cm blocks blanked in each input grid")
    epochs: int = doc(8, "training epochs")

    def check(self) -> None:
        """Every input before anything runs: a bad one is one ValueError naming it."""
        if self.samples < 10:
            raise ValueError(f"--samples must be >= 10, got {self.samples}")
        if not 0 < self.mask_ratio < 1:
            raise ValueError(f"--mask-ratio must be in (0, 1), got {self.mask_ratio}")
        self.check_fit(self.out or SSL_WEIGHTS)


def pretrain_ssl(cfg: SSLConfig) -> dict:
    """Self-supervised VoxNet pretraining as configured: grids from cfg.data or generate_sim_views, then
    train_masked_occupancy; writes cfg.out (default weights/voxnet_ssl.pt) with its record in the meta."""
    cfg.check()
    name, out = "pretrain.py ssl-voxnet", cfg.out or SSL_WEIGHTS
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    if cfg.data and os.path.isfile(cfg.data):
        x = read_sim_cache(cfg.data, name, labelled=False)[0]
        if x.ndim != 4 or tuple(x.shape[1:]) != tuple(VOXEL_SHAPE):
            raise ValueError(f"{cfg.data}: holds observations of shape {x.shape[1:]}, not {VOXEL_SHAPE} grids")
    else:
        x, labels, extra = generate_sim_views(cfg.samples, cfg.seed, cfg.boxes, key="voxel")
        if cfg.data:
            write_sim_cache(cfg.data, x, labels, extra)
    t_data = time.time() - t0
    print(f"{name}: {len(x)} unlabeled grids in {t_data:.0f} s", flush=True)
    enc, hist = train_masked_occupancy(x, epochs=cfg.epochs, batch=cfg.batch, lr=cfg.lr, mask_ratio=cfg.mask_ratio,
                                       val_frac=cfg.val_frac, seed=cfg.seed)
    meta = {"config": asdict(cfg), "command": f"python {name} " + " ".join(sys.argv[2:]),
            "objective": "masked occupancy (no labels)", "loss": hist["loss"], "val_iou": hist["val_iou"],
            "val_iou_blanked": hist["val_iou_blanked"], "occupied_share": hist["occupied_share"],
            "n_train": hist["n_train"], "n_val": hist["n_val"], "data_seconds": round(t_data),
            "train_seconds": round(time.time() - t0 - t_data), "torch": torch.__version__}
    enc.save_pt(out, meta)
    print(f"{name}: wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB), held-out IoU {hist['val_iou'][-1]:.3f}, on "
          f"the blanked blocks {hist['val_iou_blanked'][-1]:.3f} (a copy of the input: 0), training "
          f"{meta['train_seconds']} s", flush=True)
    return hist


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    top = cli.OneLineParser(prog="pretrain.py", description=__doc__.splitlines()[0],
                            usage=f"pretrain.py {{voxnet,depth,{','.join(SHAPES_MODES)},ssl-voxnet,info}} [FLAGS]")
    top.add_argument("command", choices=["voxnet", "depth", *SHAPES_MODES, "ssl-voxnet", "info"],
                     help="voxnet, depth: pretrain that encoder on sim (seal) labels or ModelNet (see `pretrain.py "
                          "voxnet --help`); shapes-*: on procedural shape classes (`pretrain.py shapes-voxnet "
                          "--help`); ssl-voxnet: without labels, masked occupancy on sim grids; info: print each "
                          "encoder's parameter counts")
    args, _ = top.parse_known_args(argv[:1])
    if args.command == "info":
        for kind in ENCODER_KINDS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                enc = make_encoder(kind, allow_random=True)
            tr, fr = param_counts(enc)
            print(f"{kind:18s} obs {enc.obs_key:6s} out {enc.out_dim:4d}  trainable {tr:>10,}  frozen {fr:>11,}")
        return
    prog = f"pretrain.py {args.command}"
    if args.command in SHAPES_MODES:
        cfg = cli.parse(ShapesConfig, argv[1:], prog=prog, description=ShapesConfig.__doc__)
    elif args.command == "ssl-voxnet":
        cfg = cli.parse(SSLConfig, argv[1:], prog=prog, description=SSLConfig.__doc__)
    else:
        cfg = cli.parse(PretrainConfig, argv[1:], prog=prog, description=PretrainConfig.__doc__)
    try:
        if args.command in SHAPES_MODES:
            pretrain_shapes(cfg, SHAPES_MODES[args.command])
        elif args.command == "ssl-voxnet":
            pretrain_ssl(cfg)
        else:
            pretrain(cfg, args.command)
    except (ValueError, FileNotFoundError) as e:  # bad input (flag value, cache file, ModelNet folder): one line
        raise SystemExit(f"pretrain.py: {e}") from None


if __name__ == "__main__":
    main()
