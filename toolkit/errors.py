"""The one exception type the CLI turns into a single error line and exit status 2."""


class CrgnavError(Exception):
    """A problem with the user's input (path, file, config): reported, never a traceback."""
