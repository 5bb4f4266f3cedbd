"""The one exception type for users' mistakes.

Anything a user can get wrong (a missing file, a wrong shape, an unknown config key, no CUDA)
raises :class:`GausstrError` (or a subclass) with a message that names the thing and the fix.
The CLI prints that message on one line and exits with status 2 instead of a traceback.
"""


class GausstrError(Exception):
    """A user-facing error: the message names what is wrong and what to do."""


class ConfigError(GausstrError, ValueError):
    """A bad config: unknown key, wrong type, missing file."""
