"""The one exception type for errors a user can cause."""

from __future__ import annotations

from pathlib import Path


class FiteError(Exception):
    """A user-facing error: bad input file, wrong shape, missing key, NaN.

    The message names the file, the field, what was expected and what was found.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        field: str | None = None,
        expected: str | None = None,
        found: str | None = None,
    ) -> None:
        parts = []
        if path is not None:
            parts.append(f"{path}")
        if field is not None:
            parts.append(f"field '{field}'")
        head = ": ".join(parts)
        text = f"{head}: {message}" if head else message
        if expected is not None:
            text += f" (expected {expected}"
            text += f", found {found})" if found is not None else ")"
        elif found is not None:
            text += f" (found {found})"
        super().__init__(text)
        self.message = message
        self.path = None if path is None else str(path)
        self.field = field
        self.expected = expected
        self.found = found
