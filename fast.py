"""fast.py — where the code runs and the speed tricks, kept apart so that the paper's path reads plainly.

Owns: the device choice (`pick_device`: CUDA when there, else CPU), bf16 autocast where the hardware runs it
natively (`bf16_supported`, `autocast_context`), and the speed tricks the encoders and the learner use. Each trick is
a small named function or module that says what it computes and is tested equal to the plain operation in
test_all.py; the measurements behind them are in docs/SPEED.md.
"""
from __future__ import annotations

import contextlib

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
            _CPU_BF16 = bool(getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)())
    return _CPU_BF16


def autocast_context(device: str | torch.device, enabled: bool = True):
    """bf16 autocast for `device` where supported (else a no-op context). Outputs of autocast regions are bf16:
    the encoders cast their outputs back to float32 themselves."""
    device = torch.device(device)
    if enabled and bf16_supported(device):
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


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
