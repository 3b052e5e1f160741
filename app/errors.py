"""The CLI's user-facing error (its own module so ``python -m app.cli`` and the console
script share one class)."""


class CLIError(Exception):
    """A user-facing error: printed as one line ``lisc: error: …``."""
