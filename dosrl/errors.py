"""The one exception type for bad user input: a clear message naming the field and its range."""


class ConfigError(ValueError):
    """Invalid configuration or input; the command line prints the message and exits non-zero."""
