"""One exception type for every bad input, so the CLI can print it without a traceback, and one
warning category for input that is accepted but probably not what was meant."""


class TvauditError(Exception):
    """Bad input or an impossible request; the message says what, where and what to do."""


class TvauditWarning(UserWarning):
    """Accepted input that likely yields a meaningless result (a zero task vector, an edit that
    changes nothing); the CLI prints it as one `warning:` line, and strict mode raises instead."""


def warn_or_raise(message: str, strict: bool) -> None:
    """TvauditError in strict mode, else a TvauditWarning attributed to the caller's caller."""
    if strict:
        raise TvauditError(message)
    import warnings

    warnings.warn(message, TvauditWarning, stacklevel=3)


def closest(name: str, known) -> str | None:
    """The known name closest to a misspelled one (for "did you mean"), or None."""
    import difflib

    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1)
    return close[0] if close else None
