"""test_all.py — the project's tests (pytest). One section per concern; each asserts real behaviour.

Run: .venv/bin/python -m pytest -q -p no:dash test_all.py
"""
import numpy as np
import pytest

# ==== env ====
# ==== end env ====

# ==== encoders ====
# ==== end encoders ====

# ==== agents ====
# ==== end agents ====

# ==== baselines ====
# ==== end baselines ====

# ==== real ====
# ==== end real ====
