"""The one exception type for problems a user can fix (bad file, bad flag, missing data).

The CLI turns it into a single `error: ...` line on stderr and exit status 2; any other
exception is a bug and keeps its traceback.
"""


class ClvitError(Exception):
    """A user-facing error. The message should name the file and what is wrong with it."""


def quote_path(path) -> str:
    """A file name as an error message shows it: as it is when every character prints, else
    quoted with escapes, so a name holding a newline cannot split a message or forge a line.

    >>> quote_path("data/a b.png"), quote_path("x\\nerror: y.png")
    ('data/a b.png', "'x\\\\nerror: y.png'")
    """
    text = str(path)
    return text if text.isprintable() else repr(text)
