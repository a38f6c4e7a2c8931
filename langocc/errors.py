"""One error family for bad input data; the CLI prints its message on one line and exits non-zero.

Internal invariants use ``assert``; caller mistakes (bad arguments) raise ``ValueError``; anything wrong with a
file the user handed us raises a :class:`LangOccError` subclass whose message names the file or token and says
what to do.
"""


class LangOccError(Exception):
    """Base of all data / input errors that the CLI reports as a one-line message."""


class DataError(LangOccError):
    """An input file is missing, truncated, malformed, or inconsistent (message names file or token)."""


class SchemaMismatchError(LangOccError):
    """A file was written with another schema version or layout than the reader expects."""


class ConfigError(LangOccError):
    """A config file or option is invalid (unknown key, wrong type, mismatching dimensions)."""
