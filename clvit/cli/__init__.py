"""The `clvit` command line: one module per command, named after it (clvit/cli/train.py is
`clvit train`), each parsing its flags and calling into the library. Modules that pull in torch
are imported inside the handlers, so `clvit --help` stays fast; _common.py holds the argument
types, the flags made from TrainConfig and the --json output.

A module registers its command with `add_command(subparsers)`; every handler takes the parsed
`args` and returns an exit status (or None for 0).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys

from ..errors import ClvitError
from ._common import is_rank0

# In the order `clvit --help` lists them; a new command is one new module and one new name here.
COMMANDS = [
    "synth",
    "train",
    "eval",
    "demo",
    "models",
    "bench",
    "lines",
    "detect",
    "export",
    "weak",
    "review",
    "experiment",
    "sim",
    "follow",
]


# OSErrors that say something about the machine, not the code: a full or read-only disk, a
# file where a folder should be, no permission. The writes name their file (clvit.io.atomic_open,
# make_folder); these are the ones raised elsewhere (a library's own writes), shown in one line too.
ENVIRONMENT_ERRNOS = {
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EROFS,
    errno.EACCES,
    errno.EPERM,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.EEXIST,
    errno.ENAMETOOLONG,
    errno.EMFILE,
    errno.EIO,
}


def _one_line(e: Exception) -> str:
    """The error's message on one line (a newline inside, e.g. from a file name, is escaped)."""
    if isinstance(e, OSError):
        from ..errors import quote_path

        where = f"{quote_path(e.filename)}: " if e.filename else ""
        return f"{where}{e.strerror or type(e).__name__}"
    return str(e).replace("\r", "\\r").replace("\n", "\\n")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad flag as one `error:` line and exit status 2."""

    def error(self, message):  # noqa: D401 - argparse API
        sys.stderr.write(f"error: {self.prog}: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(
        prog="clvit",
        description="Find the caveline in underwater-cave video: render data, train CL-ViT and "
        "baselines, adapt to a new cave with a human in the loop, detect, export, benchmark.",
        epilog="Start with 'clvit demo'. Every command has --help.",
    )
    parser.add_argument("--version", action="version", version=f"clvit {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a bad flag (reported by _Parser.error)
        return int(e.code or 0)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        status = args.handler(args)
    except BrokenPipeError:  # `clvit lines ... | head`
        return 0
    except (ClvitError, OSError) as e:
        if isinstance(e, OSError) and e.errno not in ENVIRONMENT_ERRNOS:
            raise  # a bug, with its traceback
        if is_rank0():  # under torchrun every process fails alike; say it once
            sys.stderr.write(f"error: {_one_line(e)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
    return int(status or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
