"""encoders.py — the observation encoders of suction-serl, their DrQ augmentations and their weight files.

Owns: the frozen ImageNet ResNet18 / SERL ResNet10 with a trainable spatial-softmax head (RGB), the small depth CNN
(one instance for both cameras; from scratch, or sim-pretrained with its convs frozen), VoxNet (from scratch 32/16/8,
or pretrained 64/64/32 with conv1/conv2 frozen), a PointNet over occupied voxels (the paper's future work), the DrQ
random shifts (2-D, 3-D, feature cells) and `make_encoder`. Layers and numbers: the paper Sec. IV-C/IV-D and
reference/voxel-serl.md §6-§7. Does NOT own: pretraining (pretrain.py), who trains the encoder (agents.py: the critic
loss), the speed tricks (fast.py: each called as what it computes, e.g. VoxNet's conv1 is a `fast.Conv3dStride2`).

Every encoder from `make_encoder(kind)` has `.out_dim`, `.obs_key` (the observation key it reads) and
`forward(x_uint8) -> (B, out_dim)` in the weights' dtype: float32 (bf16 autocast inside, cast back), or float64 where
a loaded policy evaluates in fp64 (agents.LoadedPolicy: the same numbers on every CPU). Frozen parts have
requires_grad=False, run under no_grad and stay in eval mode. Where a frozen prefix exists (`trunk_frozen`),
forward(x) == forward_from_trunk(encode_trunk(x)) exactly: the replay buffers cache encode_trunk's output per
observation (replay.attach_trunk_cache).

Weight files:
- ResNet18: torchvision's ImageNet state_dict (`resnet18-f37072fd.pth`: conv1.weight, bn1.*, layer1.0.conv1.weight,
  ..., layer2.0.downsample.{0,1}.*; fc.* ignored), from torch hub's cache.
- ResNet10: `{"format": "suction-serl-resnet10-v1", "state_dict": {...}}` (or the bare state_dict) in the same key
  layout, GroupNorm affine parameters under the bn* / downsample.1 names.
- Depth CNN: `{"format": "suction-serl-depth-v1", "num_cameras": 2, "image_size": 128, "state_dict", "meta"}`.
- VoxNet: the reference's `c-11.npz` (keys `voxnet/conv{1,2,3}/conv3d/{kernel,bias}:0`, TF layout DHWIO, and the BN
  `beta:0`/`gamma:0` of conv1/conv2 that become LayerNorm 0/1 bias/scale), or
  `{"format": "suction-serl-voxnet-v1", "widths": [64, 64, 32], "grid": [50, 50, 40], "state_dict", "meta"}`.
Shipped, the defaults of voxnet-pretrained and depth-pretrained (each file's meta holds its training record, under the
command's name then, `python encoders.py pretrain-voxnet | pretrain-depth`; the numbers are in docs/RESULTS.md):
  python pretrain.py voxnet --source sim --samples 8000 --epochs 6 --seed 0 --threads 2 \
      --out weights/voxnet_sim.pt --data /tmp/enc/sim8000.npz
  python pretrain.py depth --source sim --samples 8000 --epochs 6 --seed 0 --threads 2 \
      --out weights/depth_sim.pt --data /tmp/enc/depth8000.npz
"""
from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import warnings

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import fast
from backend import VOXEL_SHAPE
from fast import autocast_context, bf16_supported
from files import atomic_torch_save

ENCODER_KINDS = ("resnet18", "resnet10", "depth", "depth-pretrained", "voxnet", "voxnet-pretrained", "pointnet")
OBS_KEY = {"resnet18": "rgb", "resnet10": "rgb", "depth": "depth", "depth-pretrained": "depth", "voxnet": "voxel",
           "voxnet-pretrained": "voxel", "pointnet": "voxel"}
IMAGENET_MEAN = (0.485, 0.456, 0.406)   # torchvision ImageNet normalisation (reference §6, SERL resnet_v1)
IMAGENET_STD = (0.229, 0.224, 0.225)
PIXEL_MAX = 255.0                       # uint8 image -> [0, 1] (reference §6: RGB and depth are divided by 255)
BOTTLENECK = 128                        # encoder output width (reference §6, --encoder_bottleneck_dim 128)
LEAKY_SLOPE = 0.1                       # VoxNet leaky-ReLU slope (reference §6)
VOXNET_WIDTHS = {"voxnet": (32, 16, 8), "voxnet-pretrained": (64, 64, 32)}  # F1/F2/F3 (reference §6 table)
RESNET18_FILE = "resnet18-f37072fd.pth"  # torchvision ImageNet-1K v1 weights
RESNET18_URL = "https://download.pytorch.org/models/" + RESNET18_FILE
RESNET10_FILE = "resnet10.pt"
WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")
VOXNET_SIM_WEIGHTS = os.path.join(WEIGHTS_DIR, "voxnet_sim.pt")  # shipped, made by `pretrain.py voxnet --source sim`
DEPTH_SIM_WEIGHTS = os.path.join(WEIGHTS_DIR, "depth_sim.pt")    # shipped, made by `pretrain.py depth --source sim`
# shipped, made by `pretrain.py shapes-voxnet | shapes-depth | shapes-rgb | shapes-pointnet` (procedural shapes, no
# seal labels; docs/PRETRAINING.md); passed as pretrained=PATH (the recipes frozen-*-shapes do)
SHAPES_WEIGHTS = {"voxnet": os.path.join(WEIGHTS_DIR, "voxnet_shapes.pt"),
                  "depth": os.path.join(WEIGHTS_DIR, "depth_shapes.pt"),
                  "resnet10": os.path.join(WEIGHTS_DIR, "resnet10_shapes.pt"),
                  "pointnet": os.path.join(WEIGHTS_DIR, "pointnet_shapes.pt")}
# `pretrain.py ssl-voxnet`: the VoxNet pretrained with no label at all (masked occupancy on sim grids)
SSL_WEIGHTS = os.path.join(WEIGHTS_DIR, "voxnet_ssl.pt")


def set_amp(module: nn.Module, amp: bool | None) -> None:
    """Set bf16 autocast on every encoder inside `module`: True / False, or None (wherever bf16 runs natively)."""
    for m in module.modules():
        if isinstance(m, _Encoder):
            m.amp = amp


def from_autocast(out: torch.Tensor) -> torch.Tensor:
    """An encoder's output: bf16 (from an autocast region) back to float32; float32 / float64 as they are."""
    return out.float() if out.dtype == torch.bfloat16 else out


def conv_out(n: int, kernel: int, stride: int = 1) -> int:
    """Output length of a VALID (unpadded) conv or pool along one axis of length n."""
    return (n - kernel) // stride + 1


def _check_shape(kind: str, x: torch.Tensor, tail: tuple, what: str) -> None:
    if x.dim() != len(tail) + 1 or tuple(x.shape[1:]) != tuple(tail):
        raise ValueError(f"{kind}: expected {what} of shape (B, {', '.join(map(str, tail))}), got {tuple(x.shape)}")


class _Encoder(nn.Module):
    """Base: `.out_dim`, `.obs_key`, frozen submodules kept in eval mode, bf16 autocast around forward, and the split
    into a frozen trunk and the rest for the feature cache (`encode_trunk`, `forward_from_trunk`).

    A subclass defines `_forward(x)` (the encoder, top to bottom) and, where `frozen`, `_trunk(x)` (its frozen prefix)
    and `_head(t)` (what follows it), with _forward(x) == _head(_trunk(x)) bit for bit."""

    out_dim: int
    obs_key: str

    def __init__(self, kind: str, amp: bool | None):
        super().__init__()
        self.kind = kind
        self.obs_key = OBS_KEY[kind]
        self.amp = amp                  # bf16 autocast: True / False as asked, None = wherever bf16 runs natively
        self.frozen = False             # True: a frozen prefix exists (the ResNet trunk, the pretrained convs)
        self._frozen: list[str] = []    # names of the frozen child modules
        self.memory_format = torch.contiguous_format

    def use_channels_last(self, on: bool, dims: int) -> "_Encoder":
        """Keep conv weights and activations channels-last (2-D) / channels_last_3d (3-D) when on."""
        self.memory_format = fast.channels_last_format(dims, on)
        self.to(memory_format=self.memory_format)
        return self

    def freeze(self, *names: str) -> None:
        """Freeze child modules by name ("convs", "pool.0"): no grads, eval mode whatever .train() says."""
        for n in names:
            self.get_submodule(n).requires_grad_(False).eval()
            self._frozen.append(n)

    def train(self, mode: bool = True):
        super().train(mode)
        for n in self._frozen:
            self.get_submodule(n).eval()  # frozen parts stay in eval mode (BN running stats, no dropout)
        return self

    def amp_enabled(self, device: torch.device) -> bool:
        """bf16 autocast for a forward on `device`: as asked by `amp`, or (amp None) wherever bf16 runs natively."""
        return (True if self.amp is None else self.amp) and bf16_supported(device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with autocast_context(x.device, self.amp_enabled(x.device)):
            out = self._forward(x)
        return from_autocast(out)

    @property
    def trunk_frozen(self) -> bool:
        """True: `_trunk` is a frozen prefix, so a stored observation's trunk output never changes and a learner
        without augmentation can compute it once (replay.attach_trunk_cache); `_head` is everything after it."""
        return self.frozen

    @torch.no_grad()
    def encode_trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Observation batch -> the frozen trunk's output (B, ...) in the dtype the head receives (bf16 under
        autocast)."""
        if not self.trunk_frozen:
            raise ValueError(f"{self.kind}: encode_trunk needs a frozen trunk (a ResNet, voxnet-pretrained or "
                             f"depth-pretrained)")
        with autocast_context(x.device, self.amp_enabled(x.device)):
            return self._trunk(x)

    def forward_from_trunk(self, t: torch.Tensor) -> torch.Tensor:
        """encode_trunk's output (any float dtype holding the same values) -> (B, out_dim) float32, with grad."""
        with autocast_context(t.device, self.amp_enabled(t.device)):
            out = self._head(t)
        return from_autocast(out)


class _PretrainedEncoder(_Encoder):
    """An encoder with our own weights file: {"format": WEIGHTS_FORMAT, <_header() fields>, "state_dict", "meta"}."""

    WEIGHTS_FORMAT: str

    def _header(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def trunk_state_dict(self) -> dict:
        """Everything but the Dense bottleneck `head.*` (which a policy starts fresh)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("head.")}

    def load_pt(self, path: str, load_head: bool = False) -> dict:
        """Load our own .pt whose header fields must match this encoder: every layer but the Dense bottleneck always,
        `head.*` only with load_head (default off: like the reference, the policy's bottleneck starts fresh).
        Returns the file's meta."""
        fmt = self.WEIGHTS_FORMAT
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{self.kind}: pretrained weights file not found: {path}")
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(obj, dict) or obj.get("format") != fmt:
            found = obj.get("format") if isinstance(obj, dict) else None
            raise ValueError(f"{path}: not a {fmt} file (format={found!r})")
        wrong = [f"{k} {obj.get(k)} (the encoder's: {v})" for k, v in self._header().items() if obj.get(k) != v]
        if wrong:
            raise ValueError(f"{path}: made for another encoder: {', '.join(wrong)}")
        sd = obj["state_dict"]
        want = self.state_dict() if load_head else self.trunk_state_dict()
        missing = [k for k in want if k not in sd]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        self.load_state_dict({k: sd[k] for k in want}, strict=False)
        return obj.get("meta", {})

    def save_pt(self, path: str, meta: dict | None = None) -> None:
        """Write the whole state_dict in our .pt format, atomically."""
        obj = {"format": self.WEIGHTS_FORMAT, **self._header(),
               "state_dict": {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()},
               "meta": json.loads(json.dumps(meta or {}))}
        atomic_torch_save(obj, path)


class Bottleneck(nn.Sequential):
    """Dense(out) -> LayerNorm -> tanh, the encoders' common last block (reference §6)."""

    def __init__(self, in_dim: int, out_dim: int = BOTTLENECK):
        super().__init__(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.Tanh())


class SpatialSoftmax(nn.Module):
    """Per-channel softmax over H*W (temperature 1), expected (x, y) in a [-1, 1] grid: (B, C, H, W) -> (B, 2C)."""

    def __init__(self, height: int, width: int):
        super().__init__()
        pos_y, pos_x = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("pos_x", pos_x.reshape(-1), persistent=False)  # (H*W,)
        self.register_buffer("pos_y", pos_y.reshape(-1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        att = torch.softmax(x.flatten(2).to(self.pos_x.dtype), dim=-1)  # (B, C, H*W) in fp32 (fp64 in fp64)
        return torch.cat([att @ self.pos_x, att @ self.pos_y], -1)  # (B, 2C): [x(C), y(C)]


class SpatialLearnedEmbeddings(nn.Module):
    """SERL's learned per-channel spatial readout: out[b, c, f] = sum_hw x[b, c, h, w] K[h, w, c, f] -> (B, C*F)."""

    def __init__(self, height: int, width: int, channels: int, features: int = 8):
        super().__init__()
        self.kernel = nn.Parameter(torch.randn(height, width, channels, features)
                                   / math.sqrt(height * width * channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bchw,hwcf->bcf", x, self.kernel.to(x.dtype)).flatten(1)


# ---------------------------------------------------------------------------------------------- ResNets (RGB)
class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs and the identity, or a strided 1x1 conv), torchvision parameter names."""

    def __init__(self, cin: int, cout: int, stride: int, norm):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = norm(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), norm(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + idt)


def _group_norm_4(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(4, channels)  # SERL ResNet10: GroupNorm with 4 groups


class ResNetTrunk(nn.Module):
    """ResNet v1 up to the last stage, no pooling/fc: (B, 3, 128, 128) -> (B, 512, 4, 4). torchvision key layout.

    stages=(2, 2, 2, 2) + BatchNorm = ResNet18; stages=(1, 1, 1, 1) + GroupNorm(4) = SERL's ResNet10."""

    def __init__(self, stages=(2, 2, 2, 2), norm: str = "batch"):
        super().__init__()
        if norm not in ("batch", "group"):
            raise ValueError(f"ResNetTrunk: norm must be 'batch' or 'group', got {norm!r}")
        if len(stages) != 4:
            raise ValueError(f"ResNetTrunk: 4 stages (blocks per stage), got {stages!r}")
        mk = nn.BatchNorm2d if norm == "batch" else _group_norm_4
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = mk(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._stage(64, 64, stages[0], 1, mk)
        self.layer2 = self._stage(64, 128, stages[1], 2, mk)
        self.layer3 = self._stage(128, 256, stages[2], 2, mk)
        self.layer4 = self._stage(256, 512, stages[3], 2, mk)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _stage(cin: int, cout: int, blocks: int, stride: int, norm) -> nn.Sequential:
        """`blocks` basic blocks; the first one changes the width and the stride."""
        return nn.Sequential(*[BasicBlock(cin if j == 0 else cout, cout, stride if j == 0 else 1, norm)
                               for j in range(blocks)])

    def forward(self, x):                                     # (B, 3, 128, 128)
        x = F.relu(self.bn1(self.conv1(x)))                   # 7x7 conv, stride 2 -> (B, 64, 64, 64)
        x = self.maxpool(x)                                   # 3x3 max-pool, stride 2 -> (B, 64, 32, 32)
        x = self.layer1(x)                                    # (B, 64, 32, 32)
        x = self.layer2(x)                                    # (B, 128, 16, 16)
        x = self.layer3(x)                                    # (B, 256, 8, 8)
        return self.layer4(x)                                 # (B, 512, 4, 4)


def load_torchvision_resnet(trunk: ResNetTrunk, state_dict: dict, source: str = "state_dict") -> None:
    """Copy a torchvision-layout ResNet state_dict into `trunk` (fc.* ignored); ValueError naming missing/bad keys."""
    sd = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}
    own = trunk.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        raise ValueError(f"{source}: not a matching torchvision ResNet state_dict: missing {missing[:4]}"
                         f"{'...' if len(missing) > 4 else ''}, unexpected {unexpected[:4]}"
                         f"{'...' if len(unexpected) > 4 else ''}")
    bad = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise ValueError(f"{source}: shape mismatch for {bad[0]}: {tuple(sd[bad[0]].shape)} vs "
                         f"{tuple(own[bad[0]].shape)}")
    trunk.load_state_dict(sd)


_WARNED: set = set()


def _warn_once(key: str, msg: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(msg, stacklevel=3)


def _find_resnet_weights(kind: str, pretrained: str | None) -> str | None:
    """The weights path to use for a ResNet kind: `pretrained` if given (must exist), else a default location."""
    if pretrained is not None:
        if not os.path.isfile(pretrained):
            raise FileNotFoundError(f"{kind}: pretrained weights file not found: {pretrained}")
        return pretrained
    if kind == "resnet18":
        ckpt = os.path.join(torch.hub.get_dir(), "checkpoints")
        cands = [os.path.join(ckpt, RESNET18_FILE)] + sorted(glob.glob(os.path.join(ckpt, "resnet18-*.pth")))
    else:
        cands = [os.path.join(WEIGHTS_DIR, RESNET10_FILE), os.path.expanduser(os.path.join("~/.serl", RESNET10_FILE))]
    return next((c for c in cands if os.path.isfile(c)), None)


class ResNetEncoder(_Encoder):
    """Frozen ImageNet ResNet trunk (running-stat BN / GroupNorm) + trainable pooling head (reference §6).

    rgb (B, 128, 128, 3) uint8 -> /255, ImageNet mean/std -> trunk (B, 512, 4, 4) [frozen, no_grad] ->
      spatial_softmax: 1x1 conv 512->128 keypoints (no bias) -> SpatialSoftmax (B, 256)
      spatial_learned_embeddings: SLE over the 512 trunk channels, 8 features (B, 4096) -> Dropout 0.1
    -> Dense 128 -> LayerNorm -> tanh (B, 128).

    BatchNorm uses the stored running statistics. The reference's ResNet18 normalised with batch statistics even at
    inference (reference §6 quirk); we do not copy that: it makes the frozen features of one image depend on the
    other images in the batch (and a B=1 actor step sees different features than a B=128 learner batch), and it
    discards the ImageNet statistics the weights were trained with."""

    def __init__(self, kind: str = "resnet18", pooling: str = "spatial_softmax", num_kp: int = 128,
                 sle_features: int = 8, dropout: float = 0.1, amp: bool | None = None, image_size: int = 128,
                 channels_last: bool = True):
        super().__init__(kind, amp)
        if pooling not in ("spatial_softmax", "spatial_learned_embeddings"):
            raise ValueError(f"{kind}: pooling must be 'spatial_softmax' or 'spatial_learned_embeddings', "
                             f"got {pooling!r}")
        self.pooling = pooling
        self.image_size = image_size
        self.trunk = ResNetTrunk((2, 2, 2, 2), "batch") if kind == "resnet18" else ResNetTrunk((1, 1, 1, 1), "group")
        self.freeze("trunk")
        self.frozen = True                                     # the trunk always: its features can be cached
        hw = image_size // 32                                  # 128 -> 4
        if pooling == "spatial_softmax":
            self.keypoints = nn.Conv2d(512, num_kp, 1, bias=False)
            nn.init.kaiming_normal_(self.keypoints.weight)
            self.pool = SpatialSoftmax(hw, hw)
            pooled = 2 * num_kp
        else:
            self.keypoints = nn.Identity()
            self.pool = nn.Sequential(SpatialLearnedEmbeddings(hw, hw, 512, sle_features), nn.Dropout(dropout))
            pooled = 512 * sle_features
        self.head = Bottleneck(pooled)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.out_dim = BOTTLENECK
        self.use_channels_last(channels_last, 2)

    def load_weights(self, path: str) -> None:
        """A torchvision-layout state_dict file (bare, or under "state_dict") into the trunk."""
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected a state_dict (dict of tensors), got {type(obj).__name__}")
        load_torchvision_resnet(self.trunk, obj, source=path)

    def _forward(self, rgb):
        return self._head(self._trunk(rgb))

    def _trunk(self, rgb):
        """(B, 128, 128, 3) uint8 (grey (B, 128, 128, 1) is repeated, reference §6) -> (B, 512, 4, 4), no grad."""
        if rgb.dim() == 4 and rgb.shape[-1] == 1:
            rgb = rgb.expand(*rgb.shape[:-1], 3)
        s = self.image_size
        _check_shape(self.kind, rgb, (s, s, 3), "rgb")
        x = rgb.permute(0, 3, 1, 2).to(self.mean.dtype).div(PIXEL_MAX)  # (B, 3, 128, 128) in [0, 1]
        x = ((x - self.mean) / self.std).contiguous(memory_format=self.memory_format)  # ImageNet normalisation
        with torch.no_grad():                                 # frozen trunk: stop-gradient
            return self.trunk(x)                              # (B, 512, 4, 4)

    def _head(self, f):
        f = f.contiguous(memory_format=self.memory_format)
        return self.head(self.pool(self.keypoints(f)))        # (B, 256 | 4096) -> (B, 128)


# ---------------------------------------------------------------------------------------------- depth (Conv2D)
class DepthEncoder(_PretrainedEncoder):
    """Reference "small" depth CNN (§6), ONE instance shared by all cameras, outputs concatenated.

    depth (B, N=2, 128, 128, 1) uint8 -> (B*N, 1, 128, 128) / 255 -> 4 VALID convs k3 with ReLU, widths (64, 64, 32,
    32), strides (2, 2, 1, 1): 128 -> 63 -> 31 -> 29 -> 27 -> 1x1 conv to 32 (no bias) -> SLE 8 features (B*N, 256)
    -> Dropout 0.1 -> Dense 128 -> LayerNorm -> tanh -> (B, N*128), camera 0 first.

    frozen=True ("depth-pretrained", NOT in the paper: the depth counterpart of voxnet-pretrained with all convs
    frozen): the five convs and the SLE readout come from a sim-pretrained file (`pretrain.py depth`) and stay frozen,
    only the Dropout + Dense bottleneck trains; the frozen part is the cacheable trunk, (B, N, 256) per observation."""

    WEIGHTS_FORMAT = "suction-serl-depth-v1"

    def __init__(self, num_cameras: int = 2, image_size: int = 128, dropout: float = 0.1, amp: bool | None = None,
                 channels_last: bool = True, frozen: bool = False):
        super().__init__("depth-pretrained" if frozen else "depth", amp)
        self.num_cameras, self.image_size, self.frozen = num_cameras, image_size, frozen
        s = conv_out(conv_out(conv_out(conv_out(image_size, 3, 2), 3, 2), 3), 3)  # 128 -> 63 -> 31 -> 29 -> 27
        self.convs = nn.Sequential(                              # shapes for 128 px images, B*N images
            fast.Conv2dStride2(1, 64, 3, input_divisor=PIXEL_MAX),  # depth / 255: (1, 128, 128) -> (64, 63, 63)
            nn.ReLU(inplace=True),                               # in place: one big tensor less
            nn.Conv2d(64, 64, 3, 2), nn.ReLU(inplace=True),      # -> (64, 31, 31)
            nn.Conv2d(64, 32, 3, 1), nn.ReLU(inplace=True),      # -> (32, 29, 29)
            nn.Conv2d(32, 32, 3, 1), nn.ReLU(inplace=True),      # -> (32, 27, 27)
            nn.Conv2d(32, 32, 1, bias=False))                    # 1x1 -> (32, 27, 27)
        self.pool = nn.Sequential(SpatialLearnedEmbeddings(s, s, 32, 8), nn.Dropout(dropout))  # (256,), Dropout 0.1
        self.head = Bottleneck(32 * 8)
        self.out_dim = num_cameras * BOTTLENECK
        self.use_channels_last(channels_last, 2)
        if frozen:
            self.freeze("convs", "pool.0")        # the convs and the SLE readout; pool.1 (Dropout) and the head train

    def _forward(self, depth):
        return self._head(self._trunk(depth))

    def _trunk(self, depth):
        """(B, N, 128, 128, 1) uint8 -> convs + SLE readout (B, N, 256); under no_grad when frozen."""
        n, s = self.num_cameras, self.image_size
        _check_shape(self.kind, depth, (n, s, s, 1), "depth")
        b = depth.shape[0]
        x = depth.reshape(b * n, s, s, 1).permute(0, 3, 1, 2)   # one CNN for all cameras: (B*N, 1, 128, 128) uint8
        with torch.no_grad() if self.frozen else contextlib.nullcontext():
            x = self.convs(x)                                    # (B*N, 32, 27, 27)
            return self.pool[0](x).reshape(b, n, -1)             # SLE: (B, N, 256)

    def _head(self, t):
        b = t.shape[0]
        f = self.head(self.pool[1](t.reshape(b * self.num_cameras, -1)))  # Dropout, Dense -> (B*N, 128)
        return f.reshape(b, self.num_cameras * BOTTLENECK)       # (B, N*128), camera 0 first

    def _header(self) -> dict:
        return {"num_cameras": self.num_cameras, "image_size": self.image_size}


# ---------------------------------------------------------------------------------------------- VoxNet (Conv3D)
class VoxNet(_PretrainedEncoder):
    """VoxNet as in reference §6: VALID convs, xavier-normal init, zero bias, leaky-ReLU 0.1, LayerNorm over channels.
    Widths F1/F2/F3: (32, 16, 8) from scratch, (64, 64, 32) pretrained. The layer list is `_forward`'s.

    frozen=True (voxnet-pretrained): conv1, ln0 and conv2 come from a pretrained file and stay frozen (the paper's
    stop_gradient after the max-pool); the rest trains. freeze_trunk=True (NOT in the paper) freezes conv3 and the
    LayerNorms too, so that only the Dense bottleneck trains."""

    WEIGHTS_FORMAT = "suction-serl-voxnet-v1"

    def __init__(self, widths=(32, 16, 8), frozen: bool = False, grid=VOXEL_SHAPE, amp: bool | None = None,
                 channels_last: bool = True, kind: str | None = None, freeze_trunk: bool = False):
        super().__init__(kind or ("voxnet-pretrained" if frozen else "voxnet"), amp)
        if freeze_trunk and not frozen:
            raise ValueError("voxnet: freeze_trunk freezes a pretrained trunk; a scratch VoxNet must train its convs")
        f1, f2, f3 = widths
        self.widths, self.grid, self.frozen = tuple(widths), tuple(grid), frozen
        self.all_convs_frozen = freeze_trunk
        self.conv1 = fast.Conv3dStride2(1, f1, 5)                # 1. Conv3D F1, k5, stride 2
        self.ln0 = fast.ChannelLayerNorm(f1)                     # 2. LayerNorm (+ leaky-ReLU)
        self.conv2 = nn.Conv3d(f1, f2, 3, 1)                     # 3. Conv3D F2, k3, stride 1
        self.ln1 = fast.ChannelLayerNorm(f2)                     # 6. LayerNorm (+ leaky-ReLU)
        self.conv3 = nn.Conv3d(f2, f3, 2, 2)                     # 7. Conv3D F3, k2, stride 2
        self.ln2 = fast.ChannelLayerNorm(f3)                     # 8. LayerNorm (+ leaky-ReLU)
        cells = [conv_out(conv_out(conv_out(g, 5, 2), 3) // 2, 2, 2) for g in grid]  # (50, 50, 40) -> (5, 5, 4)
        self.flat_dim = f3 * cells[0] * cells[1] * cells[2]      # 9. flatten: 800 (scratch), 3200 (pretrained)
        self.head = Bottleneck(self.flat_dim)                    # 10. Dense 128 -> LayerNorm -> tanh
        for m in (self.conv1, self.conv2, self.conv3):
            nn.init.xavier_normal_(m.weight)
            nn.init.zeros_(m.bias)
        self.use_channels_last(channels_last, 3)
        if frozen:
            self.freeze("conv1", "ln0", "conv2", *(("ln1", "conv3", "ln2") if freeze_trunk else ()))
        self.out_dim = BOTTLENECK

    def _forward(self, voxel):                                   # reference §6 table, rows 1-10
        x = self._conv1_to_pool(voxel)                           # rows 1-5: (B, 50, 50, 40) -> (B, F2, 10, 10, 8)
        x = self._conv3_to_flatten(x)                            # rows 6-9: -> (B, 100*F3)
        return self.head(x)                                      # row 10: -> (B, 128)

    def _conv1_to_pool(self, voxel: torch.Tensor) -> torch.Tensor:
        """Rows 1-5: conv1, LayerNorm, leaky-ReLU, conv2, max-pool; frozen (no grad) when pretrained."""
        _check_shape(self.kind, voxel, self.grid, "voxel")
        with torch.no_grad() if self.frozen else contextlib.nullcontext():  # 5. stop_gradient (pretrained only)
            x = voxel.unsqueeze(1)                               # (B, 1, 50, 50, 40) uint8 0/1
            x = self.conv1(x)                                    # 1. -> (B, F1, 23, 23, 18)
            x = F.leaky_relu(self.ln0(x), LEAKY_SLOPE)           # 2.
            x = self.conv2(x)                                    # 3. -> (B, F2, 21, 21, 16)
            return F.max_pool3d(x, 2)                            # 4. MaxPool 2x2x2, stride 2 -> (B, F2, 10, 10, 8)

    def _conv3_to_flatten(self, x: torch.Tensor) -> torch.Tensor:
        """Rows 6-9: LayerNorm, leaky-ReLU, conv3, LayerNorm, leaky-ReLU, flatten (frozen too with freeze_trunk)."""
        x = F.leaky_relu(self.ln1(x), LEAKY_SLOPE)               # 6.
        x = self.conv3(x)                                        # 7. -> (B, F3, 5, 5, 4)
        x = F.leaky_relu(self.ln2(x), LEAKY_SLOPE)               # 8.
        return x.movedim(1, -1).flatten(1)                       # 9. channels-last order (Flax) -> (B, 100*F3)

    # The cacheable split (pretrained only): with freeze_trunk everything before the Dense head; else the paper's
    # stop_gradient point, the max-pool output (B, F2, 10, 10, 8), cached in bf16 under bf16 autocast (exact).
    def _trunk(self, voxel):
        if self.all_convs_frozen:
            return self._conv3_to_flatten(self._conv1_to_pool(voxel))
        return fast.to_cache_dtype(self._conv1_to_pool(voxel))

    def _head(self, t):
        if self.all_convs_frozen:
            return self.head(t)
        return self.head(self._conv3_to_flatten(fast.from_cache(t, self.memory_format)))

    def load_npz(self, path: str) -> None:
        """Load the reference's c-11.npz (TF VoxNet, DHWIO kernels): conv1-3 (the first F out channels), the BN
        beta/gamma of conv1/conv2 -> ln0/ln1 bias/weight. The BN running statistics and everything else are ignored."""
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{self.kind}: pretrained weights file not found: {path}")
        z = np.load(path)
        with torch.no_grad():
            for i, conv in enumerate((self.conv1, self.conv2, self.conv3), 1):
                for name, dst in (("kernel", conv.weight), ("bias", conv.bias)):
                    key = f"voxnet/conv{i}/conv3d/{name}:0"
                    if key not in z:
                        raise ValueError(f"{path}: missing key {key!r} (have {sorted(z.files)[:6]}...)")
                    a = torch.from_numpy(np.asarray(z[key], dtype=np.float32))
                    if name == "kernel":
                        a = a.permute(4, 3, 0, 1, 2)                  # TF (D, H, W, I, O) -> torch (O, I, D, H, W)
                    if a.shape[0] < dst.shape[0] or tuple(a.shape[1:]) != tuple(dst.shape[1:]):
                        raise ValueError(f"{path}: {key} has shape {tuple(a.shape)} (torch layout), need at least "
                                         f"{tuple(dst.shape)}")
                    dst.copy_(a[: dst.shape[0]])
            for i, ln in ((1, self.ln0), (2, self.ln1)):
                for suffix, dst in (("beta:0", ln.bias), ("gamma:0", ln.weight)):
                    keys = [k for k in z.files if k.startswith(f"voxnet/conv{i}/") and k.endswith(suffix)]
                    if len(keys) != 1:
                        raise ValueError(f"{path}: expected one 'voxnet/conv{i}/...{suffix}' key, found {keys}")
                    dst.copy_(torch.from_numpy(np.asarray(z[keys[0]], dtype=np.float32))[: dst.shape[0]])

    def _header(self) -> dict:
        return {"widths": list(self.widths), "grid": list(self.grid)}


# ---------------------------------------------------------------------------------------------- PointNet
class PointNetEncoder(_PretrainedEncoder):
    """PointNet over the occupied voxels (the paper's future work): each occupied voxel is a point at its centre.

    voxel (B, 50, 50, 40) uint8 -> up to `max_points` occupied voxels per grid, chosen deterministically (the first
    max_points occupied ones in a fixed, seeded order of the voxel positions, i.e. a uniform sample that is the same
    for the same grid) -> coordinates centred and divided by half the largest grid side (isotropic, in [-1, 1])
    (B, P, 3) -> shared per-point MLP 3->64->128->256 (ReLU; no per-point norm, for speed) ->
    max-pool over the valid points (B, 256; an empty grid gives zeros) -> Dense 128 -> LayerNorm -> tanh.

    frozen=True (`make_encoder("pointnet", pretrained=PATH)`, e.g. weights/pointnet_shapes.pt from `pretrain.py
    shapes-pointnet`): the MLP comes from the file and stays frozen; MLP + max-pool is the cacheable trunk (B, 256),
    only the Dense bottleneck trains. Without a file it trains from scratch, as before."""

    WEIGHTS_FORMAT = "suction-serl-pointnet-v1"

    def __init__(self, max_points: int = 512, hidden=(64, 128, 256), grid=VOXEL_SHAPE, amp: bool | None = None,
                 frozen: bool = False):
        super().__init__("pointnet", amp)
        self.grid, self.max_points, self.hidden, self.frozen = tuple(grid), max_points, tuple(hidden), frozen
        n = int(np.prod(grid))
        self.register_buffer("order", torch.randperm(n, generator=torch.Generator().manual_seed(0)), persistent=False)
        idx = torch.stack(torch.meshgrid(*[torch.arange(s) for s in grid], indexing="ij"), -1).reshape(n, 3).float()
        centre = (torch.tensor(grid, dtype=torch.float32) - 1) / 2
        self.register_buffer("coords", (idx - centre) / (max(grid) / 2), persistent=False)  # (X*Y*Z, 3)
        layers, cin = [], 3
        for h in hidden:
            layers += [nn.Linear(cin, h), nn.ReLU()]
            cin = h
        self.mlp = nn.Sequential(*layers)
        self.head = Bottleneck(cin)
        self.out_dim = BOTTLENECK
        if frozen:
            self.freeze("mlp")

    def points(self, x: torch.Tensor):
        """(B, 50, 50, 40) uint8 -> coords (B, P, 3), valid mask (B, P), P = max_points (invalid rows are zeros)."""
        _check_shape("pointnet", x, self.grid, "voxel")
        b, p = x.shape[0], self.max_points
        occ = x.flatten(1)[:, self.order]                                # (B, N) uint8 in the fixed seeded order
        rows, cols = occ.nonzero(as_tuple=True)                          # row-major: by sample, then order
        counts = torch.bincount(rows, minlength=b)                       # occupied voxels per sample
        rank = torch.arange(len(rows), device=x.device) - (counts.cumsum(0) - counts)[rows]  # index within sample
        keep = rank < p
        rows, cols, rank = rows[keep], cols[keep], rank[keep]
        pts = torch.zeros(b, p, 3, dtype=self.coords.dtype, device=x.device)
        valid = torch.zeros(b, p, dtype=torch.bool, device=x.device)
        pts[rows, rank] = self.coords[self.order[cols]]
        valid[rows, rank] = True
        return pts, valid

    def _forward(self, x):
        return self._head(self._trunk(x))

    def _trunk(self, x):
        """(B, 50, 50, 40) uint8 -> max-pooled point features (B, 256); under no_grad when frozen."""
        with torch.no_grad() if self.frozen else contextlib.nullcontext():
            pts, valid = self.points(x)                                 # (B, P, 3), (B, P)
            f = self.mlp(pts)                                           # (B, P, 256)
            f = f.masked_fill(~valid.unsqueeze(-1), float("-inf")).amax(1)  # (B, 256)
            return torch.where(valid.any(1, keepdim=True), f, torch.zeros_like(f))  # empty grid -> zeros

    def _head(self, f):
        return self.head(f)                                             # (B, 256) -> (B, 128)

    def _header(self) -> dict:
        return {"max_points": self.max_points, "hidden": list(self.hidden), "grid": list(self.grid)}


# ---------------------------------------------------------------------------------------------- augmentation
def _draw_shift(n: int, dims: int, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """Per-sample content displacement in [-pad, pad] (the reference's crop offset s in [0, 2*pad], d = pad - s)."""
    s = torch.randint(0, 2 * pad + 1, (n, dims), generator=generator)
    return pad - s


def _shift_axis_replicate(x: torch.Tensor, d: torch.Tensor, axis: int) -> torch.Tensor:
    """out[b, ..., i, ...] = x[b, ..., clamp(i - d[b]), ...] along `axis` (edge-replicated): one gather."""
    n = x.shape[axis]
    src = (torch.arange(n, device=x.device).unsqueeze(0) - d.unsqueeze(1)).clamp(0, n - 1)  # (B, n)
    shape = [x.shape[0]] + [1] * (x.dim() - 1)
    shape[axis] = n
    return torch.gather(x, axis, src.view(shape).expand(x.shape))           # broadcast index view, not materialised


def random_shift_2d(x: torch.Tensor, pad: int = 4, generator: torch.Generator | None = None,
                    return_shift: bool = False):
    """DrQ random shift of images: replicate-pad by `pad`, crop back at a random integer offset, per image.

    x: (B, H, W, C) or (B, N, H, W, C) (N cameras, each gets its own shift). Returns the same shape/dtype; with
    return_shift also the content displacement (B, 2) or (B, N, 2) as (dy, dx) in pixels, each in [-pad, pad]:
    out[..., i, j, :] = x[..., clamp(i - dy), clamp(j - dx), :]. Batched: two gathers, no loop over the batch."""
    if x.dim() not in (4, 5):
        raise ValueError(f"random_shift_2d: expected (B, H, W, C) or (B, N, H, W, C), got {tuple(x.shape)}")
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])                                     # (B*N, H, W, C)
    d = _draw_shift(flat.shape[0], 2, pad, generator).to(x.device)
    out = _shift_axis_replicate(_shift_axis_replicate(flat, d[:, 0], 1), d[:, 1], 2).reshape(x.shape)
    return (out, d.reshape(*lead, 2)) if return_shift else out


def random_shift_3d(x: torch.Tensor, pad: int = 3, generator: torch.Generator | None = None,
                    return_shift: bool = False):
    """DrQ random shift extended to voxel grids (paper Sec. IV-D): zero-pad by `pad`, crop back at a random integer
    3-D offset, per sample. x: (B, X, Y, Z). With return_shift also the content displacement (B, 3) in voxels, each in
    [-pad, pad]: out[b, i, j, k] = x[b, i - dx, j - dy, k - dz] (0 outside).
    Batched: the padded grid's unfold views hold every crop; one advanced index picks each sample's."""
    if x.dim() != 4:
        raise ValueError(f"random_shift_3d: expected (B, X, Y, Z), got {tuple(x.shape)}")
    b, nx, ny, nz = x.shape
    d = _draw_shift(b, 3, pad, generator).to(x.device)
    s = pad - d                                                             # crop start in the padded grid, [0, 2*pad]
    p = F.pad(x, (pad,) * 6)                                                # (B, X+2p, Y+2p, Z+2p), zeros
    windows = p.unfold(1, nx, 1).unfold(2, ny, 1).unfold(3, nz, 1)          # (B, 2p+1, 2p+1, 2p+1, X, Y, Z) view
    out = windows[torch.arange(b, device=x.device), s[:, 0], s[:, 1], s[:, 2]]  # (B, X, Y, Z)
    return (out, d) if return_shift else out


def random_shift_cells(x: torch.Tensor, pad: int = 1, generator: torch.Generator | None = None,
                       return_shift: bool = False):
    """Random shift of a 3-D feature grid (B, C, X, Y, Z), edge-replicated, per sample: the stand-in for
    random_shift_3d where the input shift cannot be used because the features are cached (VoxNet's max-pool output:
    one cell = 4 voxels = 8 mm, so pad 1 ~ the input's pad 3). Replicate, not zeros: no input gives an all-zero
    feature vector (empty space gives a constant non-zero one), while an edge cell's neighbour is a plausible
    continuation of the scene (box surface or air). With return_shift also the displacement
    (B, 3) in cells: out[b, :, i, j, k] = x[b, :, clamp(i - dx), clamp(j - dy), clamp(k - dz)]. One gather over the
    flattened cells."""
    if x.dim() != 5:
        raise ValueError(f"random_shift_cells: expected (B, C, X, Y, Z), got {tuple(x.shape)}")
    b, c, nx, ny, nz = x.shape
    d = _draw_shift(b, 3, pad, generator).to(x.device)
    src = [(torch.arange(n, device=x.device).unsqueeze(0) - d[:, a:a + 1]).clamp(0, n - 1)  # (B, n) source index
           for a, n in enumerate((nx, ny, nz))]
    flat = (src[0][:, :, None, None] * ny + src[1][:, None, :, None]) * nz + src[2][:, None, None, :]  # (B, X, Y, Z)
    out = torch.gather(x.reshape(b, c, -1), 2, flat.reshape(b, 1, -1).expand(b, c, -1)).view(x.shape)
    return (out, d) if return_shift else out


RESTORED = "<restored from a checkpoint>"  # pretrained= for nets whose weights a checkpoint then loads


def make_encoder(kind: str, *, pretrained: str | None = None, allow_random: bool = False, **kw) -> nn.Module:
    """Build an encoder by name: one of ENCODER_KINDS.

    pretrained: weights path (ResNet18: torchvision .pth; ResNet10: our .pt; voxnet-pretrained: c-11-layout .npz or
    our .pt; depth-pretrained: our .pt). Without it: ResNet18 looks in torch hub's cache, ResNet10 in
    weights/resnet10.pt and ~/.serl/, voxnet-pretrained uses the shipped weights/voxnet_sim.pt, depth-pretrained
    weights/depth_sim.pt. If nothing is found: FileNotFoundError, unless allow_random=True (a warning, then random
    weights). pretrained=RESTORED: the architecture only, its frozen layers as with weights (PointNet: as from
    scratch), no file read and no warning, for a checkpoint to load over (agents.load_policy). kw go to the encoder
    class (pooling=, amp=, channels_last=, widths=, freeze_trunk=, ...)."""
    if kind not in ENCODER_KINDS:
        raise ValueError(f"unknown encoder kind {kind!r}; choose from {', '.join(ENCODER_KINDS)}")
    restored = pretrained == RESTORED
    if restored:
        pretrained = None
    if pretrained is not None and kind in ("depth", "voxnet"):
        raise ValueError(f"{kind}: takes no pretrained weights (trained from scratch); got pretrained={pretrained!r}"
                         f"{' - did you mean voxnet-pretrained?' if kind == 'voxnet' else ''}")
    if kind in ("resnet18", "resnet10"):
        enc = ResNetEncoder(kind, **kw)
        return enc if restored else _load_resnet(enc, pretrained, allow_random)
    if kind == "depth":
        return DepthEncoder(**kw)
    if kind == "depth-pretrained":
        enc = DepthEncoder(frozen=True, **kw)
        return enc if restored else _load_pretrained(enc, pretrained, DEPTH_SIM_WEIGHTS, allow_random,
                                                     "depth --source sim", "convs")
    if kind == "pointnet":                    # from scratch, or with a pretrained file its MLP frozen
        if pretrained is None:
            return PointNetEncoder(**kw)
        return _load_pretrained(PointNetEncoder(frozen=True, **kw), pretrained, pretrained, False, "shapes-pointnet",
                                "mlp")
    kw = {"widths": VOXNET_WIDTHS[kind], **kw}
    if kind == "voxnet":
        return VoxNet(frozen=False, **kw)
    enc = VoxNet(frozen=True, **kw)
    return enc if restored else _load_pretrained(enc, pretrained, VOXNET_SIM_WEIGHTS, allow_random,
                                                 "voxnet --source sim", "conv1/conv2")


def _load_resnet(enc: ResNetEncoder, pretrained: str | None, allow_random: bool) -> ResNetEncoder:
    """ImageNet weights for a ResNet: the given file, else the default place; missing -> FileNotFoundError saying
    where to put them, unless allow_random (a warning, random frozen weights)."""
    kind = enc.kind
    path = _find_resnet_weights(kind, pretrained)
    if path is not None:
        enc.load_weights(path)
    elif allow_random:
        _warn_once(kind, f"{kind}: no pretrained weights found, using RANDOM frozen weights (allow_random=True)")
    elif kind == "resnet18":
        raise FileNotFoundError(f"resnet18: ImageNet weights not found; download {RESNET18_URL} into "
                                f"{os.path.join(torch.hub.get_dir(), 'checkpoints')}/ (or pass pretrained=PATH, or "
                                f"allow_random=True)")
    else:
        raise FileNotFoundError(f"resnet10: weights not found; put a suction-serl-resnet10-v1 .pt (torchvision "
                                f"key layout, GroupNorm) at {os.path.join(WEIGHTS_DIR, RESNET10_FILE)} (or pass "
                                f"pretrained=PATH, or allow_random=True)")
    return enc


def _load_pretrained(enc, pretrained: str | None, default: str, allow_random: bool, command: str, frozen: str):
    """Weights for voxnet-pretrained / depth-pretrained: the given file, else the shipped `default`; missing ->
    FileNotFoundError naming the command that makes it, unless allow_random (a warning, random frozen layers)."""
    path = pretrained if pretrained is not None else default
    if os.path.isfile(path):
        if path.endswith(".npz") and isinstance(enc, VoxNet):
            enc.load_npz(path)
        else:
            enc.load_pt(path)
    elif pretrained is not None or not allow_random:
        raise FileNotFoundError(f"{enc.kind}: weights file not found: {path} (make it with `python pretrain.py "
                                f"{command} --out {default}`, pass pretrained=PATH, or allow_random=True)")
    else:
        _warn_once(enc.kind, f"{enc.kind}: {path} not found, using RANDOM frozen {frozen} (allow_random=True)")
    return enc


def param_counts(m: nn.Module) -> tuple[int, int]:
    """(trainable, frozen) parameter counts."""
    tr = sum(p.numel() for p in m.parameters() if p.requires_grad)
    return tr, sum(p.numel() for p in m.parameters()) - tr
