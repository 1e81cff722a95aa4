"""The one exception type for user errors: the CLI prints its message and exits non-zero."""


class PerfcapError(Exception):
    """A user-facing error (bad input file, unknown name, ...). Message says the file and the place."""
