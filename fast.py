"""fast.py — where the code runs and the speed tricks, kept apart so that the paper's path reads plainly.

Owns: the device choice (`pick_device`: CUDA when there, else CPU), bf16 autocast where the hardware runs it
natively (`bf16_supported`, `autocast_context`; evaluation runs without it, in fp64: agents.LoadedPolicy), which CPU
an fp32 / bf16 number came from (`cpu_name`), and the speed tricks the encoders and the learner use. Each trick is a
small named function or module that says what it computes and is tested equal to the plain operation in test_all.py;
the measurements behind them are in docs/SPEED.md.
"""
from __future__ import annotations

import contextlib
import platform

import torch


def pick_device(device: str | torch.device | None = None) -> torch.device:
    """The given device, else CUDA when available, else CPU."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def reuse_freed_memory() -> bool:
    """Keep freed memory in this process (glibc: M_MMAP_MAX 0, M_TRIM_THRESHOLD 1 GiB) instead of returning every large
    block to the OS. glibc serves each allocation above 128 KB-32 MB with a fresh mmap, and on a 2-core CPU the page
    faults of re-touching those pages cost as much as the math in the conv encoders' big activations: a B=128 critic
    update went 1262 -> 860 ms (VoxNet), 1842 -> 1060 ms (pretrained VoxNet), 971 -> 788 ms (depth CNN); an
    out-of-place ReLU on a 130 MB tensor 62 -> 21 ms. Large requests still fall back to mmap when the heap cannot
    grow. Cost: the process keeps its peak memory. Called by train.py, bench.py and the async actor; a no-op (False)
    where libc has no mallopt."""
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-4, 0) and libc.mallopt(-1, 1 << 30))  # M_MMAP_MAX = 0, M_TRIM_THRESHOLD = 1 GiB
    except (OSError, AttributeError):
        return False


_CPU_BF16: bool | None = None


def bf16_supported(device: str | torch.device) -> bool:
    """True where bf16 runs natively: CUDA with bf16, or a CPU with AMX-BF16 / AVX512-BF16 (elsewhere oneDNN emulates
    bf16 and it is slower than fp32, so autocast stays off)."""
    global _CPU_BF16
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    if _CPU_BF16 is None:
        try:
            with open("/proc/cpuinfo") as f:
                flags = set(next((ln for ln in f if ln.startswith("flags")), "").split())
            _CPU_BF16 = bool(flags & {"amx_bf16", "avx512_bf16"})
        except OSError:  # not Linux: trust oneDNN
            _CPU_BF16 = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return _CPU_BF16


def cpu_name() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; else platform.processor()), with whether bf16 runs natively: what
    any number that depends on bf16 autocast must be reported next to."""
    name = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), name)
    except OSError:
        pass
    return f"{name} ({'native' if bf16_supported('cpu') else 'no native'} bf16)"


def autocast_context(device: str | torch.device, enabled: bool = True):
    """bf16 autocast for `device` where supported (else a no-op context). Outputs of autocast regions are bf16:
    the encoders cast their outputs back to float32 themselves."""
    device = torch.device(device)
    if enabled and bf16_supported(device):
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ---- encoders' speed tricks
# Each is called as what it computes (a stride-2 conv is a conv, a LayerNorm a LayerNorm) and is tested equal to the
# plain torch op in test_all.py (test_enc_fast_*); what each one saves is in docs/SPEED.md.
def bf16_autocast_on(device: torch.device) -> bool:
    """True inside a bf16 autocast region for `device`: where the encoders take their bf16 paths."""
    return torch.is_autocast_enabled(device.type) and torch.get_autocast_dtype(device.type) == torch.bfloat16


def channels_last_format(dims: int, on: bool = True) -> torch.memory_format:
    """The conv layout: channels_last (2-D convs) / channels_last_3d (3-D convs) when on, else torch's default.
    A memory layout only: the values are the same; oneDNN's convs run faster channels-last."""
    if not on:
        return torch.contiguous_format
    return torch.channels_last if dims == 2 else torch.channels_last_3d


def _conv_stride2_by_space_to_depth(x: torch.Tensor, conv: torch.nn.Module, divisor: float) -> torch.Tensor:
    """conv(x / divisor) in bf16 for a 1-channel, stride-2, VALID conv (nn.Conv2d / nn.Conv3d) of x (B, *S) (no
    channel axis, any dtype): the equal stride-1 conv over the 2x2(x2) blocks of x folded into 4 (8) channels. The
    same sums: the kernel is zero-padded to an even size and split like the input, w'[o, r, p] = w[o, 2p + r];
    1 / divisor multiplies the weight, not x (uint8 depth stays exact in bf16). Why: oneDNN's bf16 kernels are slow
    on 1 input channel. Returns (B, O, *S_out) bf16, channels-last; conv.weight keeps its shape and gets its grad."""
    nd = x.dim() - 1                                                     # 2 (image) or 3 (voxel grid)
    b, size = x.shape[0], x.shape[1:]
    x = torch.nn.functional.pad(x, [p for n in reversed(size) for p in (0, n % 2)])  # even sizes (pads meet 0 taps)
    half = [n // 2 for n in x.shape[1:]]
    # (B, S1, S2[, S3]) -> (B, S1/2, 2, S2/2, 2, ...) -> block offsets last: they become the channels (channels-last)
    x = x.reshape(b, *[d for h in half for d in (h, 2)])
    x = x.permute(0, *range(1, 2 * nd, 2), *range(2, 2 * nd + 1, 2)).reshape(b, *half, 2 ** nd)
    x = x.to(torch.bfloat16).movedim(-1, 1)                              # (B, 2^nd, *S/2), channels-last memory
    w = conv.weight * (1.0 / divisor)                                    # (O, 1, k, k[, k])
    k = w.shape[2:]
    w = torch.nn.functional.pad(w, [p for n in reversed(k) for p in (0, n % 2)])  # (O, 1, k', ...): k' even
    kh = [n // 2 for n in w.shape[2:]]
    w = w.reshape(w.shape[0], *[d for h in kh for d in (h, 2)])          # (O, k'/2, 2, k'/2, 2, ...)
    w = w.permute(0, *range(2, 2 * nd + 1, 2), *range(1, 2 * nd, 2)).reshape(w.shape[0], 2 ** nd, *kh)
    w = w.to(torch.bfloat16).contiguous(memory_format=channels_last_format(nd))
    conv_nd = torch.nn.functional.conv2d if nd == 2 else torch.nn.functional.conv3d
    return conv_nd(x, w, None if conv.bias is None else conv.bias.to(torch.bfloat16))


class _Stride2OneChannelConv:
    """forward(x) = conv(x / input_divisor) in the weight's dtype for x (B, 1, *S) of any dtype (raw uint8 sensor
    values), where the conv has 1 input channel, stride 2 and no padding. Under bf16 autocast it runs as the
    space-to-depth conv above (the same sums in bf16), else as the plain conv. Parameters and state_dict keys are the
    conv's own."""

    def _check_one_channel(self, input_divisor: float) -> None:
        if self.in_channels != 1 or self.padding not in ((0, 0), (0, 0, 0)):
            raise ValueError(f"{type(self).__name__}: 1 input channel and no padding only (the space-to-depth path)")
        self.input_divisor = input_divisor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if bf16_autocast_on(x.device):
            return _conv_stride2_by_space_to_depth(x.squeeze(1), self, self.input_divisor)
        x = x.to(self.weight.dtype)                           # float32 (float64 in an fp64 policy)
        if self.input_divisor != 1.0:
            x = x.div(self.input_divisor)
        return super().forward(x)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", input_divisor={self.input_divisor}"


class Conv2dStride2(_Stride2OneChannelConv, torch.nn.Conv2d):
    """nn.Conv2d(1, out_channels, kernel_size, stride=2) of x / input_divisor; x (B, 1, H, W) of any dtype."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, input_divisor: float = 1.0,
                 bias: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, 2, bias=bias)
        self._check_one_channel(input_divisor)


class Conv3dStride2(_Stride2OneChannelConv, torch.nn.Conv3d):
    """nn.Conv3d(1, out_channels, kernel_size, stride=2) of x / input_divisor; x (B, 1, D, H, W) of any dtype."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, input_divisor: float = 1.0,
                 bias: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, 2, bias=bias)
        self._check_one_channel(input_divisor)


class ChannelLayerNorm(torch.nn.LayerNorm):
    """LayerNorm over the channel axis of (B, C, ...) (Flax's LayerNorm on a channels-last tensor), in and out
    (B, C, ...). A bf16 input (under autocast) is normalised in bf16 (the kernel accumulates in fp32) and stays bf16
    for the next activation and conv, where autocast would cast the largest activation to fp32 and back."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.bfloat16:
            with torch.autocast(x.device.type, enabled=False):
                return torch.nn.functional.layer_norm(x.movedim(1, -1), self.normalized_shape,
                                                      self.weight.to(x.dtype), self.bias.to(x.dtype),
                                                      self.eps).movedim(-1, 1)
        return super().forward(x.movedim(1, -1)).movedim(-1, 1)


def to_cache_dtype(t: torch.Tensor) -> torch.Tensor:
    """A frozen trunk's output as the feature cache stores it: inside bf16 autocast, bf16 (t holds bf16 values there,
    e.g. autocast max-pools bf16 conv outputs in fp32, so the cast is exact and halves the bytes); else t as is."""
    return t.to(torch.bfloat16) if bf16_autocast_on(t.device) else t


def from_cache(t: torch.Tensor, memory_format: torch.memory_format) -> torch.Tensor:
    """A cached trunk output (bf16 or float32) back as the float32 tensor, in the conv layout, that the full forward
    passes on at that point: the same values, dtype and layout, so the rest of the forward gives the same bits."""
    return t.float().contiguous(memory_format=memory_format)


# ---- learner's speed tricks (agents.py)
def dropout_mask(x: torch.Tensor, p: float, scale: bool = True) -> torch.Tensor:
    """The dropout mask for x: same shape and dtype, each entry 0 with probability p' and else 1/(1-p') (scale=False:
    1), so that x * dropout_mask(x, p) is F.dropout(x, p') with this mask. Drawn from random BYTES (8 per int64 draw):
    ~3x cheaper than F.dropout on CPU, where the RNG dominates the small MLPs. p is quantised to 1/256: p' =
    round(256 p) / 256 (0.1 -> 26/256 = 0.1016). scale=False is for right before a LayerNorm, where the 1/(1-p')
    factor cancels anyway."""
    t = max(1, min(255, round(p * 256)))
    n = x.numel()
    r = torch.randint(-2 ** 63, 2 ** 63 - 1, ((n + 7) // 8,), dtype=torch.int64, device=x.device)
    keep = (r.view(torch.uint8)[:n].view(x.shape) >= t).to(x.dtype)
    return keep.mul_(256.0 / (256 - t)) if scale else keep


def ensemble_linear_shared_input(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """E Linear layers on ONE input that all members share: x (B, in), weight (E, in, out), bias (E, 1, out) ->
    (E, B, out) = x @ weight[e] + bias[e] for each member e, computed as one (B, in) @ (in, E*out) matmul instead of
    a batched matmul over E copies of x."""
    w = weight.permute(1, 0, 2).reshape(x.shape[-1], -1)                          # (in, E*out)
    return (x @ w).view(x.shape[0], weight.shape[0], -1).transpose(0, 1) + bias   # (E, B, out)


def polyak_update_(target: list, online: list, tau: float):
    """p_t <- (1 - tau) p_t + tau p for every pair (p_t, p) of target and online tensors, in place and without grad,
    as one foreach kernel over all tensors (torch.lerp's form: p_t + tau (p - p_t))."""
    with torch.no_grad():
        torch._foreach_lerp_(target, online, tau)


def adam(params, lr: float) -> torch.optim.Optimizer:
    """torch.optim.Adam in its fused implementation (one kernel updates every tensor) where this torch has it, else
    the foreach one: the same update rule as the plain per-tensor loop."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


@contextlib.contextmanager
def no_weight_grads(params: list):
    """Within the block these parameters take no gradient: a loss that differentiates THROUGH a network but must not
    train it (the actor loss's dQ/da through the critic) then skips the network's weight-gradient work. The
    requires_grad flags are restored on exit."""
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(params, flags):
            p.requires_grad_(f)
