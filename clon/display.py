"""Text from files and users made safe to print on a terminal.

Object names, phrases and paths come from bundles and folders a user may not have written; a control
character in one (ANSI escapes, carriage returns, bidi overrides) could rewrite what the terminal shows,
e.g. hide the "built from RANDOM weights" warning. :func:`printable` escapes them visibly.
"""

from __future__ import annotations

import unicodedata

# Unicode categories a terminal acts on rather than draws: controls, format characters (bidi overrides,
# zero-width joiners), line/paragraph separators, surrogates, private use, unassigned.
_UNSAFE_CATEGORIES = {"Cc", "Cf", "Zl", "Zp", "Cs", "Co", "Cn"}


def _escape(ch: str) -> str:
    code = ord(ch)
    return f"\\x{code:02x}" if code < 0x100 else (f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")


def printable(text: object, limit: int = 200) -> str:
    """``text`` with every character a terminal would act on shown as an escape (``\\x1b``), and cut
    to ``limit`` characters (with an ellipsis) so a megabyte-long name cannot flood the screen."""
    s = str(text)
    if len(s) > limit:
        s = s[:limit] + "..."
    return "".join(_escape(c) if c != " " and unicodedata.category(c) in _UNSAFE_CATEGORIES else c for c in s)
