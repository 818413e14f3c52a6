"""One exception type for every user-facing failure.

The CLI turns a FalldataError into one line on stderr and a non-zero exit code; anything
else is a bug and keeps its traceback.
"""


class FalldataError(Exception):
    """Bad input or environment: missing/malformed model, policy, dataset or option."""
