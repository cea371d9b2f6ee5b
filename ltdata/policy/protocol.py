"""The policy interface: the only thing the evaluator and the real-time runner know about a policy.

A policy keeps its own observation history (e.g. LAVA's 4-frame window). Language may change at
any moment: after `set_instruction`, the very next `act` already follows the new text. A policy
declares the control rate it was trained at; running it at another rate is an error (a delta
action at half the rate means twice the speed).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import LtdataError


@runtime_checkable
class Policy(Protocol):
    control_rate_hz: float  # the rate its actions are meant for
    image_size: tuple[int, int]  # (height, width) of the `rgb` it expects
    observation_keys: tuple[str, ...]  # simulator observation names it reads, e.g. ("rgb",)

    def reset(self, instruction: str) -> None:
        """Start an episode: clear the history, set the instruction."""

    def set_instruction(self, text: str) -> None:
        """Switch language mid-episode; the next `act` follows it."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """One (2,) float32 delta on the commanded effector target."""


class RateMismatchError(LtdataError):
    """A policy and an environment (or robot) disagree on the control rate."""


def check_rate(policy: Policy, env_rate_hz: float, what: str = "environment") -> None:
    if abs(policy.control_rate_hz - env_rate_hz) > 1e-6:
        raise RateMismatchError(
            f"policy runs at {policy.control_rate_hz:g} Hz but the {what} steps at {env_rate_hz:g} Hz; "
            "retrain at that rate or resample the data explicitly"
        )
