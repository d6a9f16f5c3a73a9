"""`clvit review`: the browser app where the expert accepts, rejects and draws hand labels."""

from __future__ import annotations

import getpass

from ._common import port_number


def default_expert() -> str:
    try:
        return getpass.getuser() or "expert"
    except Exception:  # no user name in some containers
        return "expert"


def add_command(sub) -> None:
    p = sub.add_parser(
        "review",
        help="review predictions in the browser: accept, reject, draw hand labels",
        description="Serve the review app for a labelling project: a grid of frames with the predicted caveline "
        "overlaid, sorted by confidence; keys a (accept), r (reject), u (undo), j/k or arrows (move), "
        "d (draw a hand label: polyline with a width, brush, eraser). Every decision is saved to "
        "PROJ/project.db as it is made; several tabs may share a project.",
        epilog="Listens on 127.0.0.1 only, unless --host says otherwise; then the address it prints carries a "
        "token every request needs. Example: clvit review PROJ --open",
    )
    p.add_argument("project", metavar="PROJ", help="labelling project folder (made by 'clvit weak init')")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; anything else exposes the project to the network)",
    )
    p.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="beyond the loopback: another name the expert opens the app by (repeatable)",
    )
    p.add_argument("--port", type=port_number, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--open", action="store_true", help="open the app in the default web browser")
    p.add_argument(
        "--by", default=None, metavar="NAME", help="expert name recorded with each decision (default: your user name)"
    )
    p.set_defaults(handler=_review)


def _check_address(host: str, port: int) -> None:
    """Resolve `host` and try to bind (host, port) before the server starts, so a bad host or a
    busy port is one error line (werkzeug prints its own text and exits 1)."""
    import socket

    from ..errors import ClvitError

    try:
        family, kind, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[
            0
        ]
    except (OSError, UnicodeError) as e:
        raise ClvitError(
            f"--host {host!r}: not an address of this machine ({getattr(e, 'strerror', None) or e})"
        ) from None
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            probe.bind(address)
        except OSError as e:
            raise ClvitError(
                f"{host}:{port}: cannot listen ({e.strerror or e}); try another --port, or --port 0"
            ) from None


def _review(args) -> int:
    from ..weak.review import serve

    _check_address(args.host, args.port)
    serve(
        args.project,
        host=args.host,
        port=args.port,
        open_browser=args.open,
        by=args.by or default_expert(),
        allow_hosts=tuple(args.allow_host),
    )
    return 0
