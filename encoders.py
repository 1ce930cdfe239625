"""encoders.py — the observation encoders of suction-serl, their augmentations, weight loaders and VoxNet pretraining.

Owns: frozen ImageNet ResNet18 / SERL ResNet10 + trainable spatial-softmax head (RGB), the small Conv2D depth
encoder (one instance shared by both cameras; scratch, or sim-pretrained with its convs frozen), VoxNet Conv3D
(scratch 32/16/8 and pretrained 64/64/32 with the first two convs frozen), a PointNet over occupied voxels (the
paper's future work), DrQ random shifts (2-D and 3-D), the bf16/channels_last speed switches, and pretraining as a
classifier: VoxNet on ModelNet .off folders or sim voxel grids, the depth CNN on sim depth images.
Does NOT own: the RL agents (agents.py), who trains what (the critic trains the trainable encoder parts, see agents.py).
Layers and numbers: the paper Sec. IV-C/IV-D and reference/voxel-serl.md §6-§7.

Every encoder made by `make_encoder(kind)` has `.out_dim` (int), `.obs_key` (the observation key it reads) and
`forward(x_uint8) -> (B, out_dim) float32`.  Frozen parts have requires_grad=False, run under no_grad and stay in
eval mode whatever `.train()` is called with.

Weight file formats:
- ResNet18: torchvision's ImageNet state_dict (`resnet18-f37072fd.pth`: conv1.weight, bn1.*, layer1.0.conv1.weight,
  ..., layer2.0.downsample.{0,1}.*, fc.* ignored).
- ResNet10: our own .pt, `{"format": "suction-serl-resnet10-v1", "state_dict": {...}}` (or the bare state_dict) with the
  same torchvision key layout, GroupNorm affine params under the bn* / downsample.1 names.
- Depth CNN ("depth-pretrained"): our own .pt, `{"format": "suction-serl-depth-v1", "num_cameras": 2, "image_size": 128,
  "state_dict": {...}, "meta": {...}}` written by `python encoders.py pretrain-depth ...`.
- VoxNet: (i) the reference's `c-11.npz` (keys `voxnet/conv{1,2,3}/conv3d/{kernel,bias}:0`, TF layout DHWIO, plus the
  BN `beta:0`/`gamma:0` of conv1/conv2 that become LayerNorm 0/1 bias/scale); (ii) our own .pt,
  `{"format": "suction-serl-voxnet-v1", "widths": [64, 64, 32], "grid": [50, 50, 40], "state_dict": {...}, "meta": {...}}`
  written by `python encoders.py pretrain-voxnet ...`.

Shipped: weights/voxnet_sim.pt (2.2 MB), the default of "voxnet-pretrained", made by
  python encoders.py pretrain-voxnet --source sim --samples 8000 --epochs 6 --seed 0 --threads 2 \
      --out weights/voxnet_sim.pt --data /tmp/enc/sim8000.npz
(8000 sim grids of seen boxes labelled with what lies under the cup; held-out accuracy 0.721, majority 0.562,
mean per-class recall 0.776 over 7 classes; the file's meta holds the full record). README: "Encoders".
Shipped: weights/depth_sim.pt (1.2 MB), the default of "depth-pretrained", made by
  python encoders.py pretrain-depth --source sim --samples 8000 --epochs 6 --seed 0 --threads 2 \
      --out weights/depth_sim.pt --data /tmp/enc/depth8000.npz
(the same 8000 starts and labels, the two wrist depth images; held-out accuracy 0.607, mean per-class recall 0.677).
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

from backend import VOXEL_SHAPE
from fast import autocast_context, bf16_supported
from files import atomic_torch_save

ENCODER_KINDS = ("resnet18", "resnet10", "depth", "depth-pretrained", "voxnet", "voxnet-pretrained", "pointnet")
OBS_KEY = {"resnet18": "rgb", "resnet10": "rgb", "depth": "depth", "depth-pretrained": "depth", "voxnet": "voxel",
           "voxnet-pretrained": "voxel", "pointnet": "voxel"}
IMAGENET_MEAN = (0.485, 0.456, 0.406)   # torchvision ImageNet normalisation (reference §6, SERL resnet_v1)
IMAGENET_STD = (0.229, 0.224, 0.225)
BOTTLENECK = 128                        # encoder output width (reference §6, --encoder_bottleneck_dim 128)
LEAKY_SLOPE = 0.1                       # VoxNet leaky-ReLU slope (reference §6)
VOXNET_WIDTHS = {"voxnet": (32, 16, 8), "voxnet-pretrained": (64, 64, 32)}  # F1/F2/F3 (reference §6 table)
RESNET18_FILE = "resnet18-f37072fd.pth"  # torchvision ImageNet-1K v1 weights
RESNET18_URL = "https://download.pytorch.org/models/" + RESNET18_FILE
RESNET10_FILE = "resnet10.pt"
WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")
VOXNET_SIM_WEIGHTS = os.path.join(WEIGHTS_DIR, "voxnet_sim.pt")  # shipped, made by `encoders.py pretrain-voxnet sim`
DEPTH_SIM_WEIGHTS = os.path.join(WEIGHTS_DIR, "depth_sim.pt")    # shipped, made by `encoders.py pretrain-depth`

# Where bf16 autocast (+ channels_last) is used when amp=None ("auto"). Filled from bench.py measurements on the
# 2-core AVX-512/AMX CPU (README encoders section); on CUDA bf16 is used for the conv encoders when supported.
AUTO_AMP_CPU = {"resnet18": True, "resnet10": True, "depth": True, "depth-pretrained": True, "voxnet": True,
                "voxnet-pretrained": True, "pointnet": True}


class _Encoder(nn.Module):
    """Base: `.out_dim`, `.obs_key`, frozen submodules kept in eval mode, optional bf16 autocast for forward."""

    out_dim: int
    obs_key: str

    def __init__(self, kind: str, amp: bool | None):
        super().__init__()
        self.kind = kind
        self.obs_key = OBS_KEY[kind]
        self._amp = amp                 # None = auto (AUTO_AMP_CPU on CPU, True on CUDA with bf16), or forced
        self._frozen: list[str] = []    # names of frozen child modules
        self.memory_format = torch.contiguous_format

    def use_channels_last(self, on: bool = True, dims: int = 2) -> "_Encoder":
        """Keep conv weights and activations channels_last (2-D) / channels_last_3d (3-D): faster oneDNN convs."""
        cl = torch.channels_last if dims == 2 else torch.channels_last_3d
        self.memory_format = cl if on else torch.contiguous_format
        self.to(memory_format=self.memory_format)
        return self

    def freeze(self, *names: str) -> None:
        """Mark child modules as frozen: no grads, eval mode forever."""
        for n in names:
            m = getattr(self, n)
            for p in m.parameters():
                p.requires_grad_(False)
            m.eval()
            self._frozen.append(n)

    def train(self, mode: bool = True):
        super().train(mode)
        for n in self._frozen:
            getattr(self, n).eval()    # frozen parts stay in eval mode (BN running stats, no dropout)
        return self

    def amp_enabled(self, device: torch.device) -> bool:
        if self._amp is None:
            want = AUTO_AMP_CPU.get(self.kind, False) if device.type == "cpu" else device.type == "cuda"
        else:
            want = self._amp
        return want and bf16_supported(device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with autocast_context(x.device, self.amp_enabled(x.device)):
            out = self._forward(x)
        return out.float()

    def _forward(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    # --- frozen trunk + trainable head: forward(x) == forward_from_trunk(encode_trunk(x)), exactly
    trunk_frozen = False  # True: _trunk is a frozen prefix (no layer in it trains), so a stored observation's trunk
    #                       output never changes and a learner without augmentation can compute it once
    #                       (agents.ReplayBuffer cache); _head is everything after it, trainable

    @torch.no_grad()
    def encode_trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Observation batch -> frozen trunk output (B, ...) in the dtype the head receives (bf16 under autocast)."""
        if not self.trunk_frozen:
            raise ValueError(f"{self.kind}: encode_trunk needs a frozen trunk (a ResNet, voxnet-pretrained or depth-pretrained)")
        with autocast_context(x.device, self.amp_enabled(x.device)):
            return self._trunk(x)

    def forward_from_trunk(self, t: torch.Tensor) -> torch.Tensor:
        """encode_trunk's output (any float dtype holding the same values) -> (B, out_dim) float32, with grad."""
        with autocast_context(t.device, self.amp_enabled(t.device)):
            out = self._head(t)
        return out.float()

    # --- our own weight files: {"format": ..., <header fields>, "state_dict": {...}, "meta": {...}}
    def trunk_state_dict(self) -> dict:
        """Everything but the Dense bottleneck `head.*` (which a policy starts fresh)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("head.")}

    def _read_pt(self, path: str, fmt: str, header: dict, load_head: bool) -> dict:
        """Load a `fmt` file whose header fields must equal `header`: the trunk always, `head.*` only with load_head.
        Returns the file's meta."""
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{self.kind}: pretrained weights file not found: {path}")
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(obj, dict) or obj.get("format") != fmt:
            raise ValueError(f"{path}: not a {fmt} file (format={obj.get('format') if isinstance(obj, dict) else None!r})")
        wrong = [f"{k} {obj.get(k)} (the encoder's: {v})" for k, v in header.items() if obj.get(k) != v]
        if wrong:
            raise ValueError(f"{path}: made for another encoder: {', '.join(wrong)}")
        sd = obj["state_dict"]
        want = self.state_dict() if load_head else self.trunk_state_dict()
        missing = [k for k in want if k not in sd]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        self.load_state_dict({k: sd[k] for k in want}, strict=False)
        return obj.get("meta", {})

    def _write_pt(self, path: str, fmt: str, header: dict, meta: dict | None) -> None:
        """Write the whole state_dict as a `fmt` file with `header` fields, atomically."""
        obj = {"format": fmt, **header,
               "state_dict": {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()},
               "meta": json.loads(json.dumps(meta or {}))}
        atomic_torch_save(obj, path)


def _check_shape(kind: str, x: torch.Tensor, tail: tuple, what: str) -> None:
    if x.dim() != len(tail) + 1 or tuple(x.shape[1:]) != tuple(tail):
        raise ValueError(f"{kind}: expected {what} of shape (B, {', '.join(map(str, tail))}), got {tuple(x.shape)}")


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
        att = torch.softmax(x.flatten(2).float(), dim=-1)          # (B, C, H*W)
        return torch.cat([att @ self.pos_x, att @ self.pos_y], -1)  # (B, 2C): [x(C), y(C)]


class SpatialLearnedEmbeddings(nn.Module):
    """SERL's learned per-channel spatial readout: out[b, c, f] = sum_hw x[b, c, h, w] K[h, w, c, f] -> (B, C*F)."""

    def __init__(self, height: int, width: int, channels: int, features: int = 8):
        super().__init__()
        self.kernel = nn.Parameter(torch.randn(height, width, channels, features) / math.sqrt(height * width * channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bchw,hwcf->bcf", x, self.kernel.to(x.dtype)).flatten(1)


# ---------------------------------------------------------------------------------------------- ResNets (RGB)
class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs), torchvision parameter names."""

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


class ResNetTrunk(nn.Module):
    """ResNet v1 up to the last stage, no pooling/fc: (B, 3, 128, 128) -> (B, 512, 4, 4). torchvision key layout.

    stages=(2,2,2,2) + BatchNorm = ResNet18; stages=(1,1,1,1) + GroupNorm(4) = SERL's ResNet10."""

    def __init__(self, stages=(2, 2, 2, 2), norm: str = "batch"):
        super().__init__()
        if norm == "batch":
            mk = nn.BatchNorm2d
        elif norm == "group":
            def mk(c):
                return nn.GroupNorm(4, c)  # SERL ResNet10: GroupNorm with 4 groups
        else:
            raise ValueError(f"ResNetTrunk: norm must be 'batch' or 'group', got {norm!r}")
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = mk(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, n in enumerate(stages):
            cout = 64 * 2 ** i
            blocks = [BasicBlock(cin if j == 0 else cout, cout, (1 if i == 0 else 2) if j == 0 else 1, mk) for j in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = cout
        self.n_stages = len(stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x):                                     # (B, 3, 128, 128)
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))     # (B, 64, 32, 32)
        for i in range(self.n_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return x                                              # (B, 512, 4, 4)


def load_torchvision_resnet(trunk: ResNetTrunk, state_dict: dict, source: str = "state_dict") -> None:
    """Copy a torchvision-layout ResNet state_dict into `trunk` (fc.* ignored); ValueError naming missing/bad keys."""
    sd = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}
    own = trunk.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        raise ValueError(f"{source}: not a matching torchvision ResNet state_dict: missing {missing[:4]}"
                         f"{'...' if len(missing) > 4 else ''}, unexpected {unexpected[:4]}{'...' if len(unexpected) > 4 else ''}")
    bad = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise ValueError(f"{source}: shape mismatch for {bad[0]}: {tuple(sd[bad[0]].shape)} vs {tuple(own[bad[0]].shape)}")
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
    """Frozen ImageNet ResNet trunk (running-stat BN / GroupNorm) + trainable pooling head.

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
            raise ValueError(f"{kind}: pooling must be 'spatial_softmax' or 'spatial_learned_embeddings', got {pooling!r}")
        self.pooling = pooling
        self.image_size = image_size
        self.trunk = ResNetTrunk((2, 2, 2, 2), "batch") if kind == "resnet18" else ResNetTrunk((1, 1, 1, 1), "group")
        self.freeze("trunk")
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
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected a state_dict (dict of tensors), got {type(obj).__name__}")
        load_torchvision_resnet(self.trunk, obj, source=path)

    trunk_frozen = True  # the ResNet is always frozen: its features can be cached (see _Encoder.encode_trunk)

    def _forward(self, x):
        return self._head(self._trunk(x))

    def _trunk(self, x):
        if x.dim() == 4 and x.shape[-1] == 1:
            x = x.expand(*x.shape[:-1], 3)                    # grey -> 3 channels (reference §6)
        s = self.image_size
        _check_shape(self.kind, x, (s, s, 3), "rgb")
        x = x.permute(0, 3, 1, 2).float().div(255.0)          # (B, 128, 128, 3) -> (B, 3, 128, 128)
        x = ((x - self.mean) / self.std).contiguous(memory_format=self.memory_format)
        with torch.no_grad():                                 # frozen trunk: stop-gradient
            return self.trunk(x)                              # (B, 512, 4, 4)

    def _head(self, f):
        f = f.contiguous(memory_format=self.memory_format)
        return self.head(self.pool(self.keypoints(f)))        # (B, 256 | 4096) -> (B, 128)


# ---------------------------------------------------------------------------------------------- depth (Conv2D)
def conv_s2_space_to_depth(x: torch.Tensor, conv: nn.Module, scale: float = 1.0) -> torch.Tensor:
    """A 1-channel, stride-2, VALID conv (`conv`: nn.Conv2d / nn.Conv3d) of x (B, *S) (no channel axis, e.g. uint8),
    computed in bf16 as the equal stride-1 conv over 2x2(x2) blocks folded into 4 (8) channels; `scale` multiplies x
    (folded into the weight). Same sums: the kernel is zero-padded to even size and split like the input,
    w'[o, r, p] = w[o, 2p + r]. Why: oneDNN's bf16/AMX kernels are slow on 1 input channel (VoxNet conv1 at B=64:
    134 -> 9 ms). Output (B, O, *S_out) bf16, channels-last; conv.weight keeps its shape (weights files load as is)."""
    nd = x.dim() - 1
    b, size = x.shape[0], x.shape[1:]
    x = F.pad(x, [p for n in reversed(size) for p in (0, n % 2)])        # even sizes (extra cells meet 0 taps)
    half = [n // 2 for n in x.shape[1:]]
    # (B, S1, S2[, S3]) -> (B, S1/2, 2, S2/2, 2, ...) -> block offsets last: they become the channels (channels-last)
    x = x.reshape(b, *[d for h in half for d in (h, 2)])
    x = x.permute(0, *range(1, 2 * nd, 2), *range(2, 2 * nd + 1, 2)).reshape(b, *half, 2 ** nd)
    x = x.to(torch.bfloat16).movedim(-1, 1)                              # (B, 2^nd, *S/2), channels-last memory
    w = conv.weight * scale                                              # (O, 1, k, k[, k])
    k = w.shape[2:]
    w = F.pad(w, [p for n in reversed(k) for p in (0, n % 2)])           # (O, 1, k', ...), k' even, last taps 0
    kh = [n // 2 for n in w.shape[2:]]
    w = w.reshape(w.shape[0], *[d for h in kh for d in (h, 2)])
    w = w.permute(0, *range(2, 2 * nd + 1, 2), *range(1, 2 * nd, 2)).reshape(w.shape[0], 2 ** nd, *kh)
    w = w.to(torch.bfloat16).contiguous(memory_format=torch.channels_last if nd == 2 else torch.channels_last_3d)
    op = F.conv2d if nd == 2 else F.conv3d
    return op(x, w, None if conv.bias is None else conv.bias.to(torch.bfloat16))


def _bf16_autocast_on(device: torch.device) -> bool:
    return torch.is_autocast_enabled(device.type) and torch.get_autocast_dtype(device.type) == torch.bfloat16


class DepthEncoder(_Encoder):
    """Reference "small" depth CNN, ONE instance shared by all cameras, outputs concatenated.

    depth (B, N=2, 128, 128, 1) uint8 -> (B*N, 1, 128, 128) /255 -> 4x Conv k3 (64, 64, 32, 32), strides (2, 2, 1, 1),
    VALID, ReLU: 128 -> 63 -> 31 -> 29 -> 27 -> 1x1 conv to 32 (no bias) -> SLE 8 features (B*N, 256) -> Dropout 0.1
    -> Dense 128 -> LayerNorm -> tanh -> (B, N*128).

    frozen=True ("depth-pretrained", NOT in the paper: the depth counterpart of voxnet-pretrained with all convs frozen):
    the five convs and the SLE readout come from a sim-pretrained file (`pretrain-depth`) and stay frozen, only the
    Dropout + Dense bottleneck trains; the frozen part is the cacheable trunk, (B, N, 256) per observation."""

    def __init__(self, num_cameras: int = 2, image_size: int = 128, dropout: float = 0.1, amp: bool | None = None,
                 channels_last: bool = True, frozen: bool = False):
        super().__init__("depth-pretrained" if frozen else "depth", amp)
        self.num_cameras, self.image_size, self.frozen = num_cameras, image_size, frozen
        layers, cin, s = [], 1, image_size
        for cout, stride in zip((64, 64, 32, 32), (2, 2, 1, 1)):
            layers += [nn.Conv2d(cin, cout, 3, stride), nn.ReLU(inplace=True)]  # in place: one big tensor less
            cin, s = cout, (s - 3) // stride + 1
        layers += [nn.Conv2d(cin, 32, 1, bias=False)]
        self.convs = nn.Sequential(*layers)
        self.pool = nn.Sequential(SpatialLearnedEmbeddings(s, s, 32, 8), nn.Dropout(dropout))
        self.head = Bottleneck(32 * 8)
        self.out_dim = num_cameras * BOTTLENECK
        self.use_channels_last(channels_last, 2)
        if frozen:
            self.freeze("convs")
            self.pool[0].requires_grad_(False)    # the SLE readout (no mode-dependent layers); pool[1], Dropout, trains

    @property
    def trunk_frozen(self) -> bool:
        return self.frozen

    def _trunk(self, x):
        """(B, N, 128, 128, 1) uint8 -> convs + SLE readout (B, N, 256); under no_grad when frozen."""
        n, s = self.num_cameras, self.image_size
        _check_shape(self.kind, x, (n, s, s, 1), "depth")
        b = x.shape[0]
        with torch.no_grad() if self.frozen else contextlib.nullcontext():
            if _bf16_autocast_on(x.device):  # the first conv over 2x2 blocks (faster in bf16; same sums)
                x = self.convs[1](conv_s2_space_to_depth(x.reshape(b * n, s, s), self.convs[0], 1.0 / 255.0))
                x = self.convs[2:](x)                             # (B*N, 64, 63, 63) -> (B*N, 32, 27, 27)
            else:
                x = x.reshape(b * n, s, s, 1).permute(0, 3, 1, 2).float().div(255.0)  # (B*N, 1, 128, 128)
                x = self.convs(x.contiguous(memory_format=self.memory_format))          # -> (B*N, 32, 27, 27)
            return self.pool[0](x).reshape(b, n, -1)                # (B, N, 256)

    def _head(self, t):
        b = t.shape[0]
        f = self.head(self.pool[1](t.reshape(b * self.num_cameras, -1)))  # Dropout, Dense -> (B*N, 128)
        return f.reshape(b, self.num_cameras * BOTTLENECK)       # (B, N*128), camera 0 first

    def _forward(self, x):
        return self._head(self._trunk(x))

    # --- weights (depth-pretrained): our own .pt, format suction-serl-depth-v1, written by `pretrain-depth`
    def _header(self) -> dict:
        return {"num_cameras": self.num_cameras, "image_size": self.image_size}

    def load_pt(self, path: str, load_head: bool = False) -> dict:
        """Load a suction-serl-depth-v1 .pt: the convs and the SLE readout always, the Dense head only with load_head
        (default off: the policy's bottleneck starts fresh, as for VoxNet). Returns the file's meta."""
        return self._read_pt(path, "suction-serl-depth-v1", self._header(), load_head)

    def save_pt(self, path: str, meta: dict | None = None) -> None:
        """Write the encoder's state_dict in the suction-serl-depth-v1 .pt format, atomically."""
        self._write_pt(path, "suction-serl-depth-v1", self._header(), meta)


# ---------------------------------------------------------------------------------------------- VoxNet (Conv3D)
class ChannelLayerNorm(nn.LayerNorm):
    """LayerNorm over the channel axis only (Flax LayerNorm on channels-last): (B, C, D, H, W) in and out."""

    def forward(self, x):
        if x.dtype == torch.bfloat16:
            # bf16 in (under autocast): normalise in bf16 (the kernel accumulates in fp32) and stay bf16 for the next
            # leaky-ReLU and conv; autocast would cast to fp32 and back, two full copies of the largest activation
            with torch.autocast(x.device.type, enabled=False):
                return F.layer_norm(x.movedim(1, -1), self.normalized_shape, self.weight.to(x.dtype),
                                    self.bias.to(x.dtype), self.eps).movedim(-1, 1)
        return super().forward(x.movedim(1, -1)).movedim(-1, 1)


class VoxNet(_Encoder):
    """VoxNet as in reference §6 (valid convs, xavier-normal init, zero bias, leaky-ReLU 0.1, channel LayerNorm).

    voxel (B, 50, 50, 40) uint8 0/1 -> (B, 1, 50, 50, 40) float
      conv1 F1 k5 s2 (B, F1, 23, 23, 18) -> ln0 + leaky -> conv2 F2 k3 (B, F2, 21, 21, 16) -> maxpool 2 (10, 10, 8)
      -> [stop-gradient when pretrained: conv1, ln0, conv2 frozen] -> ln1 + leaky -> conv3 F3 k2 s2 (B, F3, 5, 5, 4)
      -> ln2 + leaky -> flatten channels-last (B, 100*F3) -> Dense 128 -> LayerNorm -> tanh (B, 128).
    Widths F1/F2/F3: (32, 16, 8) from scratch, (64, 64, 32) pretrained."""

    def __init__(self, widths=(32, 16, 8), frozen: bool = False, grid=VOXEL_SHAPE, amp: bool | None = None,
                 channels_last: bool = True, kind: str | None = None, freeze_trunk: bool = False):
        super().__init__(kind or ("voxnet-pretrained" if frozen else "voxnet"), amp)
        if freeze_trunk and not frozen:
            raise ValueError("voxnet: freeze_trunk freezes a pretrained trunk; a scratch VoxNet must train its convs")
        f1, f2, f3 = widths
        self.widths, self.grid, self.frozen = tuple(widths), tuple(grid), frozen
        self.all_convs_frozen = freeze_trunk  # all of conv1..ln2 frozen (not in the paper, which trains conv3 on)
        self.conv1 = nn.Conv3d(1, f1, 5, 2)
        self.ln0 = ChannelLayerNorm(f1)
        self.conv2 = nn.Conv3d(f1, f2, 3, 1)
        self.ln1 = ChannelLayerNorm(f2)
        self.conv3 = nn.Conv3d(f2, f3, 2, 2)
        self.ln2 = ChannelLayerNorm(f3)
        d = [(((g - 5) // 2 + 1 - 2) // 2 - 2) // 2 + 1 for g in grid]  # 50,50,40 -> 5,5,4
        self.flat_dim = f3 * d[0] * d[1] * d[2]
        self.head = Bottleneck(self.flat_dim)
        for m in (self.conv1, self.conv2, self.conv3):
            nn.init.xavier_normal_(m.weight)
            nn.init.zeros_(m.bias)
        self.use_channels_last(channels_last, 3)
        if frozen:
            self.freeze("conv1", "ln0", "conv2", *(("ln1", "conv3", "ln2") if freeze_trunk else ()))
        self.out_dim = BOTTLENECK

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 50, 50, 40) uint8 -> (B, 100*F3) flattened conv features (before the Dense head)."""
        return self._trainable_convs(self._frozen_convs(x))

    def _frozen_convs(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 50, 50, 40) uint8 -> conv1, ln0, conv2, max-pool (B, F2, 10, 10, 8); no grad when pretrained."""
        _check_shape(self.kind, x, self.grid, "voxel")
        with torch.no_grad() if self.frozen else contextlib.nullcontext():
            if _bf16_autocast_on(x.device):  # conv1 over 2x2x2 blocks (faster in bf16; same sums)
                x = conv_s2_space_to_depth(x, self.conv1)                # (B, F1, 23, 23, 18)
            else:
                x = self.conv1(x.unsqueeze(1).float().contiguous(memory_format=self.memory_format))
            x = F.leaky_relu(self.ln0(x), LEAKY_SLOPE)               # (B, F1, 23, 23, 18)
            return F.max_pool3d(self.conv2(x), 2)                     # (B, F2, 21, 21, 16) -> (B, F2, 10, 10, 8)

    def _trainable_convs(self, x: torch.Tensor) -> torch.Tensor:
        """max-pool output -> ln1, conv3, ln2 -> (B, 100*F3) (frozen too with freeze_trunk)."""
        x = F.leaky_relu(self.ln1(x), LEAKY_SLOPE)
        x = F.leaky_relu(self.ln2(self.conv3(x)), LEAKY_SLOPE)        # (B, F3, 5, 5, 4)
        return x.movedim(1, -1).flatten(1)                            # (B, 5*5*4*F3), channels-last order

    def _forward(self, x):
        return self.head(self.trunk(x))                               # (B, 128)

    # the cacheable split (pretrained only): all convs frozen -> trunk | Dense head; else the paper's stop-gradient
    # point -> conv1..max-pool (B, F2, 10, 10, 8) | ln1, conv3, ln2, Dense head (what trains)
    @property
    def trunk_frozen(self) -> bool:
        return self.frozen

    def _trunk(self, x):
        if self.all_convs_frozen:
            return self.trunk(x)
        t = self._frozen_convs(x)  # float32 (autocast pools in fp32) but, under bf16 autocast, max-pooled bf16 conv
        return t.to(torch.bfloat16) if _bf16_autocast_on(x.device) else t  # outputs: bf16 holds them exactly (½ cache)

    def _head(self, t):
        if self.all_convs_frozen:
            return self.head(t)
        # ln1 gets the float32 pool output in the full path: the same values, layout and dtype here give the same bits
        return self.head(self._trainable_convs(t.float().contiguous(memory_format=self.memory_format)))

    # --- weights
    def load_npz(self, path: str) -> None:
        """Load the reference's c-11.npz (TF VoxNet, DHWIO kernels): conv1-3 (first F out channels), BN beta/gamma of
        conv1/conv2 -> ln0/ln1 bias/weight. The BN running statistics and everything else are ignored."""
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

    def load_pt(self, path: str, load_head: bool = False) -> dict:
        """Load our own .pt (format suction-serl-voxnet-v1). Conv and LayerNorm layers always; the Dense head only when
        load_head (default off: like the reference, the policy's bottleneck starts fresh). Returns the file's meta."""
        return self._read_pt(path, "suction-serl-voxnet-v1", self._header(), load_head)

    def save_pt(self, path: str, meta: dict | None = None) -> None:
        """Write the encoder's state_dict in our .pt format, atomically."""
        self._write_pt(path, "suction-serl-voxnet-v1", self._header(), meta)


# ---------------------------------------------------------------------------------------------- PointNet
class PointNetEncoder(_Encoder):
    """PointNet over the occupied voxels (the paper's future work): each occupied voxel is a point at its centre.

    voxel (B, 50, 50, 40) uint8 -> up to `max_points` occupied voxels per grid, chosen deterministically (the first
    max_points occupied ones in a fixed, seeded order of the voxel positions, i.e. a uniform sample that is the same
    for the same grid) -> coordinates centred and divided by half the largest grid side (isotropic, in [-1, 1])
    (B, P, 3) -> shared per-point MLP 3->64->128->256 (ReLU; no per-point norm, it doubled the cost here) ->
    max-pool over the valid points (B, 256; an empty grid gives zeros) -> Dense 128 -> LayerNorm -> tanh."""

    def __init__(self, max_points: int = 512, hidden=(64, 128, 256), grid=VOXEL_SHAPE, amp: bool | None = None):
        super().__init__("pointnet", amp)
        self.grid, self.max_points = tuple(grid), max_points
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
        pts = torch.zeros(b, p, 3, device=x.device)
        valid = torch.zeros(b, p, dtype=torch.bool, device=x.device)
        pts[rows, rank] = self.coords[self.order[cols]]
        valid[rows, rank] = True
        return pts, valid

    def _forward(self, x):
        pts, valid = self.points(x)                                     # (B, P, 3), (B, P)
        f = self.mlp(pts)                                               # (B, P, 256)
        f = f.masked_fill(~valid.unsqueeze(-1), float("-inf")).amax(1)  # (B, 256)
        f = torch.where(valid.any(1, keepdim=True), f, torch.zeros_like(f))  # empty grid -> zeros
        return self.head(f)                                             # (B, 128)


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
    Batched: the padded grid's unfold views hold every crop; one advanced index picks each sample's (3x faster
    than three gathers here)."""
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
    flattened cells (4x faster here than one gather per axis: 24 vs 100 ms for 128x64x10x10x8)."""
    if x.dim() != 5:
        raise ValueError(f"random_shift_cells: expected (B, C, X, Y, Z), got {tuple(x.shape)}")
    b, c, nx, ny, nz = x.shape
    d = _draw_shift(b, 3, pad, generator).to(x.device)
    src = [(torch.arange(n, device=x.device).unsqueeze(0) - d[:, a:a + 1]).clamp(0, n - 1)  # (B, n) source index
           for a, n in enumerate((nx, ny, nz))]
    flat = (src[0][:, :, None, None] * ny + src[1][:, None, :, None]) * nz + src[2][:, None, None, :]  # (B, X, Y, Z)
    out = torch.gather(x.reshape(b, c, -1), 2, flat.reshape(b, 1, -1).expand(b, c, -1)).view(x.shape)
    return (out, d) if return_shift else out


# ---------------------------------------------------------------------------------------------- factory
def make_encoder(kind: str, *, pretrained: str | None = None, allow_random: bool = False, **kw) -> nn.Module:
    """Build an encoder by name: one of ENCODER_KINDS.

    pretrained: weights path (ResNet18: torchvision .pth; ResNet10: our .pt; voxnet-pretrained: c-11-layout .npz or
    our .pt; depth-pretrained: our .pt). Without it: ResNet18 looks in torch hub's cache, ResNet10 in
    weights/resnet10.pt and ~/.serl/, voxnet-pretrained uses the shipped weights/voxnet_sim.pt, depth-pretrained
    weights/depth_sim.pt. If nothing is found: FileNotFoundError, unless
    allow_random=True (a warning, then random weights). kw go to the encoder class (pooling=, amp=, ...)."""
    if kind not in ENCODER_KINDS:
        raise ValueError(f"unknown encoder kind {kind!r}; choose from {', '.join(ENCODER_KINDS)}")
    if pretrained is not None and kind in ("depth", "voxnet", "pointnet"):
        raise ValueError(f"{kind}: takes no pretrained weights (trained from scratch); got pretrained={pretrained!r}"
                         f"{' - did you mean voxnet-pretrained?' if kind == 'voxnet' else ''}")
    if kind in ("resnet18", "resnet10"):
        enc = ResNetEncoder(kind, **kw)
        path = _find_resnet_weights(kind, pretrained)
        if path is not None:
            enc.load_weights(path)
        elif allow_random:
            _warn_once(kind, f"{kind}: no pretrained weights found, using RANDOM frozen weights (allow_random=True; fine when a checkpoint restores them)")
        elif kind == "resnet18":
            raise FileNotFoundError(f"resnet18: ImageNet weights not found; download {RESNET18_URL} into "
                                    f"{os.path.join(torch.hub.get_dir(), 'checkpoints')}/ (or pass pretrained=PATH, or allow_random=True)")
        else:
            raise FileNotFoundError(f"resnet10: weights not found; put a suction-serl-resnet10-v1 .pt (torchvision "
                                    f"key layout, GroupNorm) at {os.path.join(WEIGHTS_DIR, RESNET10_FILE)} (or pass "
                                    f"pretrained=PATH, or allow_random=True)")
        return enc
    if kind == "depth":
        return DepthEncoder(**kw)
    if kind == "depth-pretrained":
        return _load_pretrained(DepthEncoder(frozen=True, **kw), pretrained, DEPTH_SIM_WEIGHTS, allow_random,
                                "depth", "convs")
    if kind == "pointnet":
        return PointNetEncoder(**kw)
    if kind == "voxnet":
        return VoxNet(kw.pop("widths", VOXNET_WIDTHS["voxnet"]), frozen=False, **kw)
    return _load_pretrained(VoxNet(kw.pop("widths", VOXNET_WIDTHS["voxnet-pretrained"]), frozen=True, **kw), pretrained,
                            VOXNET_SIM_WEIGHTS, allow_random, "voxnet", "conv1/conv2")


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
                                f"{command} --source sim --out {default}`, pass pretrained=PATH, or allow_random=True)")
    else:
        _warn_once(enc.kind, f"{enc.kind}: {path} not found, using RANDOM frozen {frozen} (allow_random=True)")
    return enc


def param_counts(m: nn.Module) -> tuple[int, int]:
    """(trainable, frozen) parameter counts."""
    tr = sum(p.numel() for p in m.parameters() if p.requires_grad)
    return tr, sum(p.numel() for p in m.parameters()) - tr
