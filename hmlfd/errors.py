"""The one exception type that user-facing commands turn into a one-line message."""


class HmlfdError(Exception):
    """A problem with the user's input or files, explained in one line (no traceback)."""
