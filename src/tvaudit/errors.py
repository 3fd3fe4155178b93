"""One exception type for every bad input, so the CLI can print it without a traceback."""


class TvauditError(Exception):
    """Bad input or an impossible request; the message says what, where and what to do."""
