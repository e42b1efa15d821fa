"""Target networks refreshed by copy every `period` learner steps."""
from __future__ import annotations

import copy

import torch


class TargetNetwork:
    """Holds a frozen copy of `online`; `step()` counts learner steps and refreshes on period."""

    def __init__(self, online: torch.nn.Module, period: int):
        self.online = online
        self.target = copy.deepcopy(online).requires_grad_(False)
        self.period = period
        self.steps = 0

    def step(self) -> bool:
        self.steps += 1
        if self.steps % self.period == 0:
            self.target.load_state_dict(self.online.state_dict())
            return True
        return False

    def __call__(self, *args, **kwargs):
        return self.target(*args, **kwargs)
