"""The one base class of every error partgraph raises for bad input or settings.

Each module defines its own error types (they say where the problem is: a PartNet
folder, a hierarchy file, a checkpoint...), and every one of them derives from
:class:`PartgraphError`, so a caller catches one thing. The ``partgraph`` command
prints such an error as one ``Error: ...`` line, without a traceback, and exits 1.
They also keep their builtin base (mostly ``ValueError``) for callers that catch that.
"""

from __future__ import annotations


class PartgraphError(Exception):
    """Bad input or settings: the message names the file, shape or part and the reason."""


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message, else its type name: the reason a library's
    exception gives, short enough for a one-line error."""
    text = str(exc)
    return text.splitlines()[0] if text.strip() else type(exc).__name__
