"""Exception types of the package: bad input is an :class:`InputError` whose message
names the file, key or value; the CLI prints it on one line and exits 2."""


class InputError(ValueError):
    """An input (argument, file, key or value) is wrong; the message says which and why."""


class ConfigError(InputError):
    """A parameter or config file, key or value is wrong."""
