"""The one exception type for problems a user can fix (bad file, bad flag, missing data).

The CLI turns it into a single `error: ...` line on stderr and exit status 2; any other
exception is a bug and keeps its traceback.
"""


class ClvitError(Exception):
    """A user-facing error. The message should name the file and what is wrong with it."""

    def __init__(self, message: str = ""):
        # An error in a DataLoader worker comes back re-made as ClvitError("Caught ClvitError in
        # DataLoader worker process N.\nOriginal Traceback ...\nclvit.errors.ClvitError: MESSAGE"):
        # the user gets MESSAGE, not the worker's traceback.
        if isinstance(message, str) and message.startswith("Caught ClvitError in DataLoader worker"):
            message = message.rstrip().rsplit("ClvitError: ", 1)[-1]
        super().__init__(message)


def quote_path(path) -> str:
    """A file name as an error message shows it: as it is when every character prints, else
    quoted with escapes, so a name holding a newline cannot split a message or forge a line.

    >>> quote_path("data/a b.png"), quote_path("x\\nerror: y.png")
    ('data/a b.png', "'x\\\\nerror: y.png'")
    """
    text = str(path)
    return text if text.isprintable() else repr(text)
