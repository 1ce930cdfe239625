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
