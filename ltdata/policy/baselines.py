"""Baseline policies that need no training: uniform random actions (the benchmark's floor)."""

from __future__ import annotations

import numpy as np

from ..schema import EFFECTOR_TARGET


class InstructedPolicy:
    """Keeps the current instruction; for scripted policies that do not read language."""

    instruction = ""

    def reset(self, instruction: str) -> None:
        self.instruction = instruction

    def set_instruction(self, text: str) -> None:
        self.instruction = text


class RandomPolicy(InstructedPolicy):
    """Uniform random actions in [-action_limit, action_limit]^2, from its own seeded generator."""

    observation_keys = (EFFECTOR_TARGET.sim,)

    def __init__(self, control_rate_hz: float, action_limit: float, image_size: tuple[int, int],
                 seed: int | None = None):
        self.control_rate_hz = control_rate_hz
        self.action_limit = action_limit
        self.image_size = image_size
        self._rng = np.random.default_rng(seed)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return self._rng.uniform(-self.action_limit, self.action_limit, 2).astype(np.float32)
