"""Exception types of the package: bad input is an :class:`InputError` whose message
names the file, key or value; the CLI prints it on one line and exits 2."""


class InputError(ValueError):
    """An input (argument, file, key or value) is wrong; the message says which and why."""


class ConfigError(InputError):
    """A parameter or config file, key or value is wrong."""


class QueueUnavailable(RuntimeError):
    """The lab queue's database did not answer within the retry budget (a PostgreSQL server
    restarting or away, an SQLite file locked for longer): not a state of the queue, the call
    may be made again; one line for people (the CLI prints it and exits 1, ``lmee serve``
    answers 503 with it)."""

    def __init__(self, url: str, why: str, applied_unknown: bool = False):
        self.url, self.why, self.applied_unknown = url, why, applied_unknown
        super().__init__(f"the lab's database is not answering: {url}: {why}"
                         + ("; the change may or may not have been made" if applied_unknown else ""))
