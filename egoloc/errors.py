"""Errors that reach a user.

Every failure caused by bad input is raised as an :class:`InputError` that names the file, the
field and what was expected, so the command line can print one clear sentence instead of a
traceback. Anything else escaping from the package is a bug.
"""

from __future__ import annotations

from os import PathLike


class EgolocError(Exception):
    """A failure with a message meant for the user (printed by the CLI without a traceback)."""


class InputError(EgolocError):
    """Bad input: a file, a field inside it, and what was expected there.

    Args:
        source: the file (or other input, e.g. ``"--query-box"``) that is wrong.
        field: where inside it, e.g. ``"videos[3].clips[0].annotations[2].query_sets['1']"``;
            ``None`` when the whole input is wrong (missing file, not JSON, ...).
        expected: what should have been there, in words.
        got: what was found instead (shortened), if useful.
    """

    def __init__(
        self,
        source: str | PathLike[str],
        field: str | None,
        expected: str,
        got: object | None = None,
    ) -> None:
        self.source = str(source)
        self.field = field
        self.expected = expected
        self.got = got
        where = self.source if field is None else f"{self.source}: {field}"
        message = f"{where}: expected {expected}"
        if got is not None:
            shown = repr(got)
            if len(shown) > 80:
                shown = shown[:77] + "..."
            message += f", got {shown}"
        super().__init__(message)
