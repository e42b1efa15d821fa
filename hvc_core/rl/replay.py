"""Replay of fixed-length trajectories (padded with a mask when an episode ends early)."""
from __future__ import annotations

import numpy as np


class TrajectoryReplay:
    """A ring buffer of trajectories; each field has shape (capacity, T, ...) or (capacity, T+1, ...)."""

    def __init__(self, capacity: int, spec: dict[str, tuple[tuple[int, ...], np.dtype]], seed: int = 0):
        self.capacity = capacity
        self.spec = spec
        self.data = {k: np.zeros((capacity,) + shape, dtype) for k, (shape, dtype) in spec.items()}
        self.size = 0
        self.cursor = 0
        self.added = 0  # trajectories ever added
        self.rng = np.random.default_rng(seed)

    def add(self, traj: dict[str, np.ndarray]) -> None:
        for k, (shape, _) in self.spec.items():
            v = np.asarray(traj[k])
            if v.shape != shape:
                raise ValueError(f"replay field {k!r}: expected shape {shape}, got {v.shape}")
            self.data[k][self.cursor] = v
        self.cursor = (self.cursor + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.added += 1

    def add_many(self, trajs: list[dict]) -> None:
        for t in trajs:
            self.add(t)

    def sample(self, batch: int) -> dict[str, np.ndarray]:
        if self.size == 0:
            raise RuntimeError("replay is empty")
        idx = self.rng.integers(0, self.size, batch)
        return {k: v[idx] for k, v in self.data.items()}

    def state(self) -> dict:
        """Plain arrays and numbers for a checkpoint."""
        return {"data": {k: v[: self.size].copy() for k, v in self.data.items()}, "size": self.size,
                "cursor": self.cursor, "added": self.added}

    def load_state(self, st: dict) -> None:
        n = int(st["size"])
        for k, v in st["data"].items():
            self.data[k][:n] = v
        self.size, self.cursor, self.added = n, int(st["cursor"]), int(st["added"])
