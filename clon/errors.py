"""One base class for every error clon reports to a user.

The CLI prints ``clon: error: <message>`` for these and exits 2; anything else is a bug and keeps its
traceback. Messages name the file/field/object and what was expected versus what was found.
"""


class ClonError(Exception):
    """An error caused by the user's input or environment, reported without a traceback."""
