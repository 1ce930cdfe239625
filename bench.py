"""bench.py — measures the project's speed and memory goals and prints them as tables.

Each section registers row functions with @section; `python bench.py` runs all, `--only env,learner` a subset.
Rows are (what, value, unit, goal/note). Numbers are wall-clock on this machine; nothing here is a test.
"""
import argparse
import time

SECTIONS = {}  # name -> list of row-producing functions


def section(name):
    """Register a function returning a list of (what, value, unit, note) rows under a section name."""
    def deco(fn):
        SECTIONS.setdefault(name, []).append(fn)
        return fn
    return deco


def timeit(fn, n=50, warmup=5):
    """Mean seconds per call of fn() over n calls after warmup calls."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def print_table(title, rows):
    print(f"\n## {title}\n")
    print("| what | value | unit | goal / note |")
    print("|---|---:|---|---|")
    for what, value, unit, note in rows:
        v = f"{value:,.2f}" if isinstance(value, float) else str(value)
        print(f"| {what} | {v} | {unit} | {note} |")


# ==== env ====
# ==== end env ====

# ==== encoders ====
ENC_BATCH = 128   # learner batch (reference §9)
ENC_INPUTS = {"resnet18": (128, 128, 3), "resnet10": (128, 128, 3), "depth": (2, 128, 128, 1),
              "voxnet": (50, 50, 40), "voxnet-pretrained": (50, 50, 40), "pointnet": (50, 50, 40)}


def _enc_input(kind, b):
    import torch
    g = torch.Generator().manual_seed(0)
    shape = (b, *ENC_INPUTS[kind])
    if kind in ("voxnet", "voxnet-pretrained", "pointnet"):       # a box surface a few cm below the cup, ~2% occupied
        x = torch.zeros(shape, dtype=torch.uint8)
        x[:, :, :, 25:27] = 1
        x[:, 40:, :, 25:] = 0
        return x
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)


@section("encoders")
def encoder_rows():
    """Per encoder: params, B=1 forward (eval, no_grad) and B=128 forward+backward (train), in fp32 contiguous,
    fp32 channels_last, bf16 autocast + channels_last. Few repetitions (2 shared cores): +-10%."""
    import warnings
    import torch
    import encoders
    torch.manual_seed(0)
    rows = []
    for kind in encoders.ENCODER_KINDS:
        variants = [("fp32", dict(amp=False, channels_last=False)), ("fp32+cl", dict(amp=False, channels_last=True)),
                    ("bf16+cl", dict(amp=True, channels_last=True))]
        if kind == "pointnet":
            variants = [("fp32", dict(amp=False)), ("bf16", dict(amp=True))]
        for name, kw in variants:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                enc = encoders.make_encoder(kind, allow_random=True, **kw)
            if name == variants[0][0]:
                tr, fr = encoders.param_counts(enc)
                rows.append((f"{kind} params trainable / frozen", f"{tr:,} / {fr:,}", "", f"obs `{enc.obs_key}` -> {enc.out_dim}"))
            x1, xb = _enc_input(kind, 1), _enc_input(kind, ENC_BATCH)
            enc.eval()
            with torch.no_grad():
                t1 = timeit(lambda: enc(x1), n=10, warmup=2)
            enc.train()

            def step():
                enc.zero_grad(set_to_none=True)
                enc(xb).square().mean().backward()
            tb = timeit(step, n=2, warmup=1)
            rows.append((f"{kind} {name} fwd B=1", t1 * 1e3, "ms", "actor step"))
            rows.append((f"{kind} {name} fwd+bwd B={ENC_BATCH}", tb * 1e3, "ms",
                         "reference style.md: VoxNet 637 fp32 -> 342 bf16+cl" if kind == "voxnet" else ""))
    xv, xd = _enc_input("voxnet", ENC_BATCH), _enc_input("depth", ENC_BATCH)
    rows.append((f"random_shift_3d B={ENC_BATCH} (50x50x40 uint8)", timeit(lambda: encoders.random_shift_3d(xv), n=5, warmup=1) * 1e3, "ms", "pad 3, zeros"))
    rows.append((f"random_shift_2d B={ENC_BATCH} (2x128x128x1 uint8)", timeit(lambda: encoders.random_shift_2d(xd), n=5, warmup=1) * 1e3, "ms", "pad 4, replicate"))
    return rows
# ==== end encoders ====

# ==== learner ====
# ==== end learner ====

# ==== async ====
# ==== end async ====


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated sections to run (default: all): " + ", ".join(SECTIONS))
    args = ap.parse_args()
    names = [s for s in args.only.split(",") if s] or list(SECTIONS)
    unknown = [s for s in names if s not in SECTIONS]
    if unknown:
        raise SystemExit(f"bench.py: unknown section(s) {unknown}; choose from {list(SECTIONS)}")
    for name in names:
        rows = []
        for fn in SECTIONS[name]:
            rows += fn()
        print_table(name, rows)


if __name__ == "__main__":
    main()
