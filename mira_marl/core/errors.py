"""The one exception class of what the user gave (importable without torch).

``mira`` tells two kinds of failure apart (``cli.main``): a *user error*, a flag, value,
file or run directory that is not allowed, is one line naming the field, the value and
what is allowed (exit 2); anything else is an *internal error*, a bug, reported as such
with its traceback written to a file (``MIRA_DEBUG=1`` or ``--debug`` shows it instead).
"""

from __future__ import annotations


class UserError(ValueError):
    """A setting, flag, value or file the user gave is not allowed; the message is one
    line that names it, the value and what is allowed.

    A ``ValueError`` so that every caller (and test) catching those still does. The
    validation layers raise it; a plain ``ValueError`` or ``TypeError`` raised by a
    ``raise`` statement of this package counts as one too (``cli.is_user_error``), so
    that the checks written before this class existed keep their one-line report."""
