"""What the batch tests share (the fixtures are in conftest.py)."""

SEEDS = tuple(range(6))
"""The twin datasets' seeds."""
FAST = {"repeats": 5, "max_iterations": 2000}
"""Pipeline A with fewer RANSAC repeats: the same code paths, faster."""
