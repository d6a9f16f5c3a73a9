"""`clvit review` (the browser app for the expert) and the annotation-format commands
`clvit weak import` / `clvit weak export-cvat`. Added by clvit/cli/weak.py through
`add_review_commands(sub, weak_sub)`."""

from __future__ import annotations

import getpass
import json
import sys


def _default_expert() -> str:
    try:
        return getpass.getuser() or "expert"
    except Exception:  # no user name in some containers
        return "expert"


def add_review_commands(sub, weak_sub) -> None:
    p = sub.add_parser(
        "review", help="review predictions in the browser: accept, reject, draw hand labels",
        description="Serve the review app for a labelling project: a grid of frames with the predicted caveline "
        "overlaid, sorted by confidence; keys a (accept), r (reject), u (undo), j/k or arrows (move), "
        "d (draw a hand label: polyline with a width, brush, eraser). Every decision is saved to "
        "PROJ/project.db as it is made; several tabs may share a project.",
        epilog="Listens on 127.0.0.1 only, unless --host says otherwise. Example: clvit review PROJ --open")
    p.add_argument("project", metavar="PROJ", help="labelling project folder (made by 'clvit weak init')")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; anything else exposes the project to the network)")
    p.add_argument("--port", type=_port, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--open", action="store_true", help="open the app in the default web browser")
    p.add_argument("--by", default=None, metavar="NAME",
                   help="expert name recorded with each decision (default: your user name)")
    p.set_defaults(handler=_review)

    p = weak_sub.add_parser(
        "import", help="import hand labels from CVAT XML, COCO JSON or LabelMe JSON",
        description="Read hand labels made in an annotation tool and store them as the hand labels of the "
        "project frames with the same file names. CVAT: 'CVAT for images 1.1' XML with polylines (drawn "
        "--width-px wide, or as wide as a numeric 'width_px' attribute says), polygons and masks. COCO: "
        "polygons and RLE. LabelMe: a .json file or a folder of them, linestrip/line and polygon/rectangle "
        "shapes. Nothing is written unless every image matches a frame of the project.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("file", metavar="FILE", help="annotation file (LabelMe: a file or a folder of .json files)")
    p.add_argument("--format", required=True, choices=("cvat", "coco", "labelme"), help="annotation format")
    p.add_argument("--width-px", type=float, default=5.0, metavar="W",
                   help="drawn width of polylines in pixels (default 5)")
    p.add_argument("--label", action="append", default=None, metavar="NAME",
                   help="import only shapes with this label / category (repeatable; default: all)")
    p.add_argument("--by", default=None, metavar="NAME", help="annotator name to record (default: your user name)")
    p.add_argument("--dry-run", action="store_true", help="check the file against the project, write nothing")
    p.add_argument("--json", action="store_true",
                   help="print {imported, frames, unmatched, labels} as JSON")
    p.set_defaults(handler=_import)

    p = weak_sub.add_parser(
        "export-cvat", help="write the predictions as CVAT XML to correct them in CVAT",
        description="Write each frame's latest predicted mask as 'CVAT for images 1.1' XML (upload it to a CVAT "
        "task holding the frames with 'Upload annotations'); bring the corrections back with "
        "'clvit weak import PROJ FILE --format cvat'.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("out", metavar="OUT.xml", help="XML file to write")
    p.add_argument("--status", default=None, metavar="S,S",
                   help="only frames with these statuses, e.g. predicted,rejected (default: every predicted frame)")
    p.add_argument("--shape", choices=("mask", "polygon"), default="mask",
                   help="mask: CVAT brush masks, exact (CVAT >= 2.3); polygon: outlines, any CVAT (default mask)")
    p.add_argument("--label", default="caveline", help="CVAT label name (default caveline)")
    p.add_argument("--json", action="store_true", help="print {images, shapes, path} as JSON")
    p.set_defaults(handler=_export_cvat)


def _port(text: str) -> int:
    import argparse

    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (0 to 65535)")
    return int(text)


def _check_address(host: str, port: int) -> None:
    """Resolve `host` and try to bind (host, port) before the server starts, so a bad host or a
    busy port is one error line (werkzeug prints its own text and exits 1)."""
    import socket

    from ..errors import ClvitError

    try:
        family, kind, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except (OSError, UnicodeError) as e:
        raise ClvitError(f"--host {host!r}: not an address of this machine ({getattr(e, 'strerror', None) or e})") from None
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            probe.bind(address)
        except OSError as e:
            raise ClvitError(f"{host}:{port}: cannot listen ({e.strerror or e}); try another --port, or --port 0") from None


def _review(args) -> int:
    from ..weak.review import serve

    _check_address(args.host, args.port)
    serve(args.project, host=args.host, port=args.port, open_browser=args.open, by=args.by or _default_expert())
    return 0


def _import(args) -> int:
    from ..weak.formats import import_hand_labels
    from ..weak.project import Project

    with Project.open(args.project) as project:
        result = import_hand_labels(project, args.file, args.format, by=args.by or _default_expert(),
                                    width_px=args.width_px, labels=args.label, dry_run=args.dry_run)
    if args.json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    else:
        verb = "would import" if args.dry_run else "imported"
        labels = ", ".join(f"{n} {name or '(no label)'}" for name, n in sorted(result["labels"].items()))
        sys.stdout.write(f"{verb} {len(result['frames'])} hand labels from {args.file} ({labels})\n")
    return 0


def _export_cvat(args) -> int:
    from ..weak.formats import export_cvat
    from ..weak.project import Project

    statuses = [s.strip() for s in args.status.split(",") if s.strip()] if args.status else None
    with Project.open(args.project) as project:
        result = export_cvat(project, args.out, statuses=statuses, shape=args.shape, label=args.label)
    if args.json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    else:
        sys.stdout.write(f"wrote {result['shapes']} {args.shape}s for {result['images']} frames to {result['path']}\n")
    return 0
