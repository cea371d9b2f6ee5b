"""Errors that carry a reject record, so a user sees file, record and reason, never a deep traceback."""

from __future__ import annotations

from .schema import Reason, Reject


class LtdataError(Exception):
    """A user-facing failure (bad input, bad config). The CLI prints it without a traceback."""


class RejectError(LtdataError):
    """Bad input for one record; batch stages turn it into a reject-report row and go on."""

    def __init__(self, stage: str, file: str, record: str, reason: Reason | str, message: str):
        self.reject = Reject(stage, str(file), str(record), Reason(reason).value, message)
        super().__init__(str(self.reject))
