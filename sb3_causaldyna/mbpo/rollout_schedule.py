"""The rollout length ``K`` of MBPO and CausalDyna: a constant, or MBPO's linear schedule over epochs.

The user gives ``rollout_length`` as an integer or as ``[start_epoch, end_epoch, start_length, end_length]``;
:class:`RolloutLengthSchedule` is built from either once, checks it, and answers ``K`` for a number of env steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Env steps per epoch of a rollout-length schedule (MBPO's epoch).
ROLLOUT_SCHEDULE_EPOCH = 1000


@dataclass(frozen=True)
class RolloutLengthSchedule:
    """``K`` after a number of env steps: ``start_length`` up to epoch ``start_epoch``, ``end_length`` from
    ``end_epoch`` on, linearly interpolated (rounded down) in between, in epochs of
    :data:`ROLLOUT_SCHEDULE_EPOCH` env steps. A constant ``K`` is the schedule ``(0, 1, K, K)``.

    :param start_epoch: the last epoch at ``start_length`` (>= 0).
    :param end_epoch: the first epoch at ``end_length`` (> ``start_epoch``).
    :param start_length: ``K`` at the start (>= 1).
    :param end_length: ``K`` at the end (>= 1).
    :param constant: whether it was given as one integer (:attr:`value` gives it back in that form).
    """

    start_epoch: int
    end_epoch: int
    start_length: int
    end_length: int
    constant: bool = False

    @classmethod
    def from_value(cls, value: Any) -> RolloutLengthSchedule:
        """The schedule of a ``rollout_length`` as the user (or a saved file, as JSON) gives it.

        :param value: an integer >= 1, or ``[start_epoch, end_epoch, start_length, end_length]`` of integers with
            ``0 <= start_epoch < end_epoch`` and lengths >= 1.
        :raises ValueError: naming the value and what is allowed.
        """
        message = (
            f"rollout_length={value!r} must be an integer >= 1 or a schedule [start_epoch, end_epoch, start_length, "
            "end_length] of integers with 0 <= start_epoch < end_epoch and lengths >= 1"
        )
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if value < 1:
                raise ValueError(message)
            return cls(0, 1, int(value), int(value), constant=True)
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 4:
            raise ValueError(message)
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in value):
            raise ValueError(message)
        start_epoch, end_epoch, start_length, end_length = (int(v) for v in value)
        if not (0 <= start_epoch < end_epoch and start_length >= 1 and end_length >= 1):
            raise ValueError(message)
        return cls(start_epoch, end_epoch, start_length, end_length)

    @property
    def value(self) -> int | tuple[int, int, int, int]:
        """The schedule as ``rollout_length`` takes it (and saved files hold it): the integer, or the 4-tuple."""
        if self.constant:
            return self.start_length
        return self.start_epoch, self.end_epoch, self.start_length, self.end_length

    def __call__(self, timesteps: int) -> int:
        """``K`` after ``timesteps`` env steps."""
        progress = (timesteps // ROLLOUT_SCHEDULE_EPOCH - self.start_epoch) / (self.end_epoch - self.start_epoch)
        return int(self.start_length + min(max(progress, 0.0), 1.0) * (self.end_length - self.start_length))


__all__ = ["ROLLOUT_SCHEDULE_EPOCH", "RolloutLengthSchedule"]
