"""Errors that carry a reject record, so a user sees file, record and reason, never a deep traceback.

Each error class carries the process exit code the CLI uses for it (documented in README.md):
0 ok, 1 failure (an output could not be written, or ``--strict`` met a reject), 2 usage (bad flag,
option or config), 3 input rejected (the input itself is bad).
"""

from __future__ import annotations

from .schema import Reason, Reject

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INPUT = 3


class LtdataError(Exception):
    """A user-facing failure (bad config or flag by default). The CLI prints it without a traceback."""

    exit_code = EXIT_USAGE


class UsageError(LtdataError):
    """A flag, option or config value that cannot work."""

    exit_code = EXIT_USAGE


class InputError(LtdataError):
    """The input (raw data, labels, a dataset) is bad or missing."""

    exit_code = EXIT_INPUT


class OutputError(LtdataError):
    """An output cannot be written: disk full, read-only, a file where a directory belongs, locked."""

    exit_code = EXIT_FAILURE


class StrictError(LtdataError):
    """`--strict` met a reject that a normal run would have reported and gone on from."""

    exit_code = EXIT_FAILURE


class RejectError(InputError):
    """Bad input for one record; batch stages turn it into a reject-report row and go on."""

    def __init__(self, stage: str, file: str, record: str, reason: Reason | str, message: str):
        self.reject = Reject(stage, str(file), str(record), Reason(reason).value, message)
        super().__init__(str(self.reject))

    def __reduce__(self):  # pickles whole (a worker process sends it to its parent)
        r = self.reject
        return type(self), (r.stage, r.file, r.record, r.reason, r.message)
