"""One base class for every error clon reports to a user.

The CLI prints ``clon: error: <message>`` for these and exits 2; anything else is a bug and keeps its
traceback. Messages name the file/field/object and what was expected versus what was found.
"""

from clon.display import printable


class ClonError(Exception):
    """An error caused by the user's input or environment, reported without a traceback."""


# Raised by the interpreter to stop it, not by a reader about its input: these always pass through.
_NOT_INPUT_ERRORS = (KeyboardInterrupt, SystemExit, GeneratorExit)


def exception_reason(exc: BaseException, limit: int = 200) -> str:
    """One printable line saying why ``exc`` happened: its message (a ValueError's message says it all),
    else ``Type: message``. Library messages can quote the bad input, so control characters are escaped."""
    try:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    except Exception:  # a broken __str__ of a foreign exception type
        msg = ""
    if not isinstance(exc, ValueError) or not msg:
        msg = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
    return printable(msg, limit)


class funnel_errors:
    """``with funnel_errors("b.clon: arrays.safetensors is unreadable", BundleError):`` turns anything a
    library reader raises inside into ``error("<what> (<reason>)")``: Python errors, RecursionError and
    MemoryError on crafted nesting or sizes, and BaseException subclasses of native extensions (PyO3's
    ``PanicException`` from the Rust tokenizers/safetensors readers) that ``except Exception`` misses.
    A ClonError passes unchanged (it already names the problem), and so do KeyboardInterrupt/SystemExit."""

    def __init__(self, what: str, error: type[ClonError] = ClonError):
        self.what, self.error = what, error

    def __enter__(self) -> "funnel_errors":
        return self

    def __exit__(self, tp, exc, tb) -> bool:
        if exc is None or isinstance(exc, (ClonError, *_NOT_INPUT_ERRORS)):
            return False
        raise self.error(f"{self.what} ({exception_reason(exc)})") from exc
