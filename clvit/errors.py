"""The one exception type for problems a user can fix (bad file, bad flag, missing data).

The CLI turns it into a single `error: ...` line on stderr and exit status 2; any other
exception is a bug and keeps its traceback.
"""


class ClvitError(Exception):
    """A user-facing error. The message should name the file and what is wrong with it."""
