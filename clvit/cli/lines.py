"""`clvit lines`: caveline masks -> lines (clvit/lines.py)."""

from __future__ import annotations

from ._common import add_line_param_flag, line_params_from_args, report


def add_command(sub) -> None:
    p = sub.add_parser(
        "lines",
        help="turn caveline masks into lines (Hough, merging, voting)",
        description="Post-process caveline masks (paper Sec. III-C.5): candidate segments by the "
        "probabilistic Hough transform, iterative merging of nearly parallel close segments, and "
        "voting with non-maxima suppression that yields the dominant caveline plus the other lines "
        "(junctions, T-joins). angle_deg is measured from the +x axis (x right, y down) in [0, 180); "
        "offset_px is the signed distance from the image centre to the line, positive when the "
        "centre lies right of the line's direction (cos a, sin a).",
        epilog="example: clvit lines out/masks --json > lines.jsonl",
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="mask image(s) or folder(s) of masks (non-zero = caveline)")
    p.add_argument(
        "--json", action="store_true", help="print one JSON object per mask (JSON Lines), in the order given"
    )
    p.add_argument(
        "--probability",
        action="store_true",
        help="read grey values as probabilities (value/255) instead of binarising at > 0",
    )
    p.add_argument("--draw", metavar="DIR", help="also write each mask with its lines drawn to DIR/<stem>.png")
    add_line_param_flag(p)
    p.set_defaults(handler=run_lines)


def _mask_paths(paths: list[str]):
    from pathlib import Path

    from ..errors import ClvitError
    from ..io import list_images

    for text in paths:
        path = Path(text)
        if path.is_dir():
            masks = list_images(path)
            if not masks:
                raise ClvitError(f"{path}: no mask images in this folder")
            yield from masks
        elif path.exists():
            yield path
        else:
            raise ClvitError(f"{path}: no such file or folder")


def run_lines(args) -> int:
    from pathlib import Path

    import numpy as np

    from ..detect import draw_overlay
    from ..io import read_grey, read_mask, write_image
    from ..lines import detect_lines

    params = line_params_from_args(args.param)
    paths = list(_mask_paths(args.paths))  # a missing path fails before the table's header is printed
    if not args.json:
        print(f"{'source':<40}{'angle_deg':>10}{'offset_px':>11}{'votes':>8}{'lines':>7}")
    for path in paths:
        if args.probability:
            mask = read_grey(path).astype(np.float32) / 255.0
        else:
            mask = read_mask(path)
        result = detect_lines(mask, params)
        d = result.dominant
        cells = f"{d.angle_deg:>10.2f}{d.offset_px:>11.1f}{round(d.votes):>8d}" if d else f"{'-':>10}{'-':>11}{'-':>8}"
        report(args, result.to_dict(source=str(path)), f"{str(path):<40}{cells}{len(result.lines):>7d}", json_line=True)
        if args.draw:
            binary = (mask > params.probability_threshold if args.probability else mask > 0).astype(np.uint8)
            picture = np.dstack([binary * 90] * 3).astype(np.uint8)
            write_image(Path(args.draw) / f"{path.stem}.png", draw_overlay(picture, binary, result))
    return 0
