"""The `clvit` command line. Each subcommand lives in a small module of this package that
parses flags and calls into the library; heavy imports (torch) happen inside the handlers so
`clvit --help` stays fast.

A module registers itself with `add_commands(subparsers)`; every handler takes the parsed
`args` and returns an exit status (or None for 0).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from ..errors import ClvitError

# One line per command group; a new group is one new module and one new line here.
COMMAND_MODULES = [
    "clvit.cli.data",      # synth
    "clvit.cli.train",     # train, eval
    "clvit.cli.demo",      # demo
    "clvit.cli.models",    # models (list the registry)
    "clvit.cli.bench",     # bench                      (issue 3)
    "clvit.cli.detect",    # lines, detect, export      (issue 4)
    "clvit.cli.weak",      # weak ..., review, experiment (issue 5)
]


# OSErrors that say something about the machine, not the code: a full or read-only disk, a
# file where a folder should be, no permission. The writes name their file (clvit.io.atomic_open,
# make_folder); these are the ones raised elsewhere (a library's own writes), shown in one line too.
ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EISDIR,
                      errno.ENOTDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.EMFILE, errno.EIO}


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
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # a command group that has not landed yet
                continue
            raise
        module.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
        if os.environ.get("RANK", "0") == "0":  # under torchrun every process fails alike; say it once
            sys.stderr.write(f"error: {_one_line(e)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
    return int(status or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
