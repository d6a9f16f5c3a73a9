"""How much contrast does a rope need to be seen? A blind rating study that calibrates the seen
truth (`clvit.data.synth.frame.SEEN_LEVELS`, what `clvit synth --truth seen` keeps of a rope).

`sheets DIR` renders crops (64x64 px, shown 3x) of held-out-family frames at 640x360 (seed 779:
no frame of the test pools, which are 777 and 778), most with their rope, some controls rendered
without it, in a shuffled order on numbered sheets DIR/sheetNN.png, and the key DIR/key.json
(per tile: family, frame, centre, and the rope's statistics, among them `diff_mean`, the mean
difference over the tile's rope pixels that the seen rule thresholds). Raters who never see the
key write, per sheet and tile, "yes" (I can see a line), "no" or "unsure":
{"sheet01": {"1": "no", ...}, ...}. `score KEY RATINGS...` then reports, per contrast bin, the
share of raters who saw the rope, the contrast at which half of them see it (a logistic fit with a
bootstrap interval), how often each threshold agrees with them, and how well other statistics
(luminance, contrast over the wall's noise) separate seen from unseen tiles (ROC AUC);
`--as-applied` adds how much of a tile's rope the rule keeps, applied as the loop applies it
(per window along the whole frame's rope), where the raters saw a rope and where they did not.

A crop asks how much contrast a rope needs; a reviewer looks at whole frames, where a short faint
stretch goes unnoticed. `frames DIR KEY` renders whole frames (640x360 at their size, on a margin
naming grid columns A-H and rows 1-4; other frames of seed 779), chosen across how much rope the
seen rule keeps (`seen_px`), with controls rendered without rope, and writes the key to KEY, away
from what raters see. Raters answer per frame {"f001": {"line": "yes"|"no"|"unsure", "cells":
["C3", ...]}, ...}. `score-frames KEY RATINGS...` counts a vote as found where it names a cell the
rope crosses, and fits the seen length at which half the votes find the rope
(`clvit.data.synth.frame.SEEN_LENGTH_SHARE`).

    .venv/bin/python bench/seen_study.py sheets /tmp/study
    .venv/bin/python bench/seen_study.py score bench/seen-study/key.json bench/seen-study/ratings-*.json \
        [--as-applied] [--json]
    .venv/bin/python bench/seen_study.py frames /tmp/frames /tmp/frames-key.json
    .venv/bin/python bench/seen_study.py score-frames bench/seen-study/frames-key.json \
        bench/seen-study/frames-ratings-*.json

Rendered data only; a crop shows less of the rope than a whole frame does, and the zoom shows more.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from clvit.data.synth import FAMILIES, BroadSpace, frame_rng  # noqa: E402
from clvit.data.synth.frame import render_twin, seen_mask, seen_runs  # noqa: E402
from clvit.io import write_image  # noqa: E402

SEED, SIZE, CROP, ZOOM, FRAMES = 779, (640, 360), 64, 3, 40
STUDY_FAMILIES = ("tannic", "thin_white", "open_water")
# tiles per bin of diff_mean (sRGB levels), most near the expected threshold; then bare controls
STRATA = ((0, 3, 16), (3, 6, 30), (6, 10, 34), (10, 16, 30), (16, 30, 24), (30, 999, 16))
CONTROLS = 42
BINS = (0, 3, 6, 10, 16, 30, 999)
ANSWERS = {"yes": 1.0, "unsure": 0.5, "no": 0.0}


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _frame_and_difference(family: str, i: int):
    """A study frame's (image, bare twin, rope mask, meta, the difference the seen rule thresholds)."""
    only = BroadSpace().only(FAMILIES[family])
    twin = render_twin("broad", frame_rng(SEED, family, i), SIZE, space=only)
    return twin.image, twin.bare, twin.rope, twin.meta, twin.seen_difference


def candidates(pick: np.random.Generator) -> list[dict]:
    """Up to three crops per frame centred on a random rope pixel, with the crop and its bare twin."""
    out = []
    for family in STUDY_FAMILIES:
        for i in range(FRAMES):
            image, bare, rope, meta, diff = _frame_and_difference(family, i)
            grey_bare = _grey(bare)
            fine = grey_bare - cv2.GaussianBlur(grey_bare, (0, 0), 2.0)  # sensor noise and fine texture
            grey_diff = np.abs(_grey(image) - grey_bare)
            ys, xs = np.nonzero(rope)
            for _ in range(3 if len(ys) else 0):
                k = pick.integers(len(ys))
                cy = int(np.clip(ys[k], CROP // 2, SIZE[1] - CROP // 2))
                cx = int(np.clip(xs[k], CROP // 2, SIZE[0] - CROP // 2))
                box = np.s_[cy - CROP // 2 : cy + CROP // 2, cx - CROP // 2 : cx + CROP // 2]
                on = rope[box] > 0
                if on.sum() < 20:
                    continue
                out.append(
                    dict(
                        family=family,
                        frame=i,
                        cx=cx,
                        cy=cy,
                        width_px=meta["width_px"],
                        rope_px=int(on.sum()),
                        diff_mean=float(diff[box][on].mean()),
                        grey_diff_mean=float(grey_diff[box][on].mean()),
                        fine_std=float(fine[box][~on].std()),
                        grey_std=float(grey_bare[box][~on].std()),
                        crop=image[box].copy(),
                        bare=bare[box].copy(),
                    )
                )
    return out


def write_sheets(out: Path) -> None:
    pick = np.random.default_rng(12345)
    cands = candidates(pick)
    chosen = []
    for lo, hi, n in STRATA:
        pool = [c for c in cands if lo <= c["diff_mean"] < hi]
        chosen += [dict(pool[j], kind="rope") for j in pick.permutation(len(pool))[:n]]
    chosen += [dict(cands[j], kind="bare") for j in pick.permutation(len(cands))[:CONTROLS]]
    tiles = [chosen[j] for j in pick.permutation(len(chosen))]
    side, key = CROP * ZOOM, []
    for s in range((len(tiles) + 15) // 16):
        sheet = np.full((4 * (side + 28) + 8, 4 * (side + 8) + 8, 3), 255, np.uint8)
        for t, c in enumerate(tiles[s * 16 : s * 16 + 16]):
            row, col = divmod(t, 4)
            y0, x0 = 8 + row * (side + 28) + 24, 8 + col * (side + 8)
            crop = c["crop"] if c["kind"] == "rope" else c["bare"]
            sheet[y0 : y0 + side, x0 : x0 + side] = cv2.resize(crop, (side, side), interpolation=cv2.INTER_CUBIC)
            cv2.putText(sheet, str(t + 1), (x0 + 2, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
            key.append({k: v for k, v in c.items() if k not in ("crop", "bare")} | {"sheet": s + 1, "tile": t + 1})
        write_image(out / f"sheet{s + 1:02d}.png", sheet)
    (out / "key.json").write_text(json.dumps(key, indent=1) + "\n")
    print(f"{len(key)} tiles on {(len(key) + 15) // 16} sheets in {out}; give raters the sheets, not key.json")


def fifty_percent_point(x: np.ndarray, y: np.ndarray, log_range=(0.5, 4.5)) -> float:
    """The contrast (or length) at which a logistic in its log (floor 4 %, the controls' false-yes
    rate rounded) crosses one half, by maximum likelihood on a grid of log half points."""
    a = np.linspace(*log_range, 161)[:, None, None]  # log half point
    b = np.linspace(0.5, 10, 39)[None, :, None]  # slope
    lx = np.log(np.maximum(x, 0.3))[None, None, :]
    p = np.clip(0.04 + 0.96 / (1 + np.exp(-b * (lx - a))), 1e-6, 1 - 1e-6)
    ll = np.sum(y * np.log(p) + (1 - y) * np.log(1 - p), axis=2)
    return float(np.exp(a.ravel()[np.unravel_index(np.argmax(ll), ll.shape)[0]]))


def bootstrap_interval(x: np.ndarray, y: np.ndarray, log_range=(0.5, 4.5)) -> list[float]:
    """The 90 % interval of fifty_percent_point over 200 resamples of the rated items (seed 0)."""
    boot, rs = [], np.random.default_rng(0)
    for _ in range(200):
        j = rs.integers(len(x), size=len(x))
        boot.append(fifty_percent_point(x[j], y[j], log_range))
    return [float(np.percentile(boot, q)) for q in (5, 95)]


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """ROC AUC of `score` between the tiles most raters saw (y >= 0.75) and those they did not (<= 0.25)."""
    pos, neg = score[y >= 0.75], score[y <= 0.25]
    return float(np.mean((pos[:, None] > neg[None, :]) + 0.5 * (pos[:, None] == neg[None, :])))


def rated_key(key_path: Path, rating_paths: list[Path]) -> tuple[list[dict], int]:
    """The key's tiles, each with its `votes` (1 seen, 0.5 unsure, 0 not) and their mean `seen`;
    and the number of raters."""
    key = _read_json(key_path)
    for tile in key:
        tile["votes"] = []
    for path in rating_paths:
        answers = _read_json(path)
        for tile in key:
            sheet, number = f"sheet{tile['sheet']:02d}", str(tile["tile"])
            answer = answers.get(sheet, {}).get(number) if isinstance(answers, dict) else None
            if answer not in ANSWERS:
                _fail(f"{path}: {sheet} tile {number}: {answer!r}, not one of {', '.join(ANSWERS)}")
            tile["votes"].append(ANSWERS[answer])
    for tile in key:
        tile["seen"] = float(np.mean(tile["votes"]))
    return key, len(rating_paths)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        _fail(f"{path}: {exc}")


def _fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def score(key_path: Path, rating_paths: list[Path]) -> dict:
    key, raters = rated_key(key_path, rating_paths)
    rope = [t for t in key if t["kind"] == "rope"]
    bare = [t for t in key if t["kind"] == "bare"]
    x = np.array([t["diff_mean"] for t in rope])
    y = np.array([t["seen"] for t in rope])
    report = {"raters": raters, "rope_tiles": len(rope), "control_tiles": len(bare)}
    report["controls_seen"] = round(float(np.mean([t["seen"] for t in bare])), 3)
    if raters > 1:
        votes = np.array([t["votes"] for t in rope])
        report["raters_agree"] = round(float(np.mean(np.all(votes == votes[:, :1], axis=1))), 3)
    report["bins"] = [
        {"levels": [lo, hi], "tiles": int(np.sum(sel)), "seen": round(float(y[sel].mean()), 2)}
        for lo, hi in zip(BINS[:-1], BINS[1:], strict=True)
        if np.any(sel := (x >= lo) & (x < hi))
    ]
    report["fifty_percent_levels"] = round(fifty_percent_point(x, y), 1)
    report["fifty_percent_90ci"] = [round(v, 1) for v in bootstrap_interval(x, y)]
    report["agreement_at"] = {
        str(t): round(float(np.mean(np.where(x >= t, y, 1 - y))), 3) for t in (4, 6, 8, 9, 10, 12, 16)
    }
    fine = np.array([max(t["fine_std"], 0.5) for t in rope])
    grey = np.array([max(t["grey_std"], 0.5) for t in rope])
    gd = np.array([t["grey_diff_mean"] for t in rope])
    report["auc"] = {
        "diff_mean": round(auc(x, y), 3),
        "grey_diff_mean": round(auc(gd, y), 3),
        "diff_mean / fine_std": round(auc(x / fine, y), 3),
        "diff_mean / grey_std": round(auc(x / grey, y), 3),
    }
    return report


def as_applied(key_path: Path, rating_paths: list[Path], levels=(6.0, 9.0, 12.0)) -> dict:
    """The seen rule's contrast threshold as the labelling loop applies it (per window along the
    whole frame's rope; without the length rule, which the whole-frame study measures):
    per level, the mean share of a tile's rope it keeps where most raters saw a rope and where
    most did not. Renders the study's frames again (seconds)."""
    key = [t for t in rated_key(key_path, rating_paths)[0] if t["kind"] == "rope"]
    y = np.array([t["seen"] for t in key])
    frames = {(t["family"], t["frame"]) for t in key}
    rendered = {f: _frame_and_difference(*f) for f in sorted(frames)}
    out = {}
    for level in levels:
        share = []
        for t in key:
            _, _, rope, meta, diff = rendered[(t["family"], t["frame"])]
            seen = seen_mask(rope, diff, meta["width_px"], level, length_share=0.0)  # contrast alone
            box = np.s_[t["cy"] - CROP // 2 : t["cy"] + CROP // 2, t["cx"] - CROP // 2 : t["cx"] + CROP // 2]
            share.append(seen[box].sum() / max(1, rope[box].sum()))
        share = np.array(share)
        out[str(level)] = {
            "kept_where_seen": round(float(share[y >= 0.75].mean()), 2),
            "kept_where_not_seen": round(float(share[y <= 0.25].mean()), 2),
        }
    return out


# ---------------------------------------------------------------- whole frames: how much rope
# The crops above ask how much contrast a rope needs; a reviewer of the labelling loop looks at
# whole frames, where a short faint stretch is easy to miss. `frames DIR` shows whole frames at
# their size (640x360, a margin with column letters A-H and row numbers 1-4), and raters say
# whether they see a caveline and in which cells.
FRAME_RANGE = range(40, 400)  # frames of seed 779 the crops did not use (short stretches are rare)
LENGTH_STRATA = ((0, 1, 12), (1, 40, 16), (40, 80, 16), (80, 160, 16), (160, 320, 14), (320, 10**6, 12))
FRAME_CONTROLS = 14
LENGTH_BINS = (1, 40, 80, 160, 320, 10**6)
COLUMNS, ROWS, MARGIN = "ABCDEFGH", 4, 24


def _cells(mask: np.ndarray) -> list[str]:
    """The grid cells (A1 .. H4) holding any pixel of `mask`."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    return sorted({f"{COLUMNS[x * len(COLUMNS) // w]}{y * ROWS // h + 1}" for y, x in zip(ys, xs, strict=True)})


def frame_candidates() -> list[dict]:
    """Every study frame with what the seen rule keeps of its rope: `seen_px`, the longest run
    (`longest_run_px`), and the grid cells of the rope and of what is seen."""
    out = []
    for family in STUDY_FAMILIES:
        for i in FRAME_RANGE:
            image, bare, rope, meta, diff = _frame_and_difference(family, i)
            if not rope.any():
                continue
            seen = seen_mask(rope, diff, meta["width_px"], length_share=0.0)  # the length is what is asked
            run_px = seen_runs(seen)[1][1:]
            out.append(
                dict(
                    family=family,
                    frame=i,
                    width_px=meta["width_px"],
                    rope_px=int(rope.sum()),
                    seen_px=int(seen.sum()),
                    longest_run_px=int(run_px.max()) if len(run_px) else 0,
                    seen_levels=round(float(diff[seen > 0].mean()), 1) if seen.any() else 0.0,
                    rope_cells=_cells(rope),
                    seen_cells=_cells(seen),
                    image=image,
                    bare=bare,
                )
            )
    return out


def _with_margin(image: np.ndarray) -> np.ndarray:
    """The frame on a white margin that names the grid's columns (top) and rows (left)."""
    h, w = image.shape[:2]
    page = np.full((h + MARGIN, w + MARGIN, 3), 255, np.uint8)
    page[MARGIN:, MARGIN:] = image
    for c, letter in enumerate(COLUMNS):
        x = MARGIN + c * w // len(COLUMNS)
        cv2.line(page, (x, 0), (x, MARGIN - 2), (0, 0, 0), 1)
        cv2.putText(page, letter, (x + w // len(COLUMNS) // 2 - 6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    for r in range(ROWS):
        y = MARGIN + r * h // ROWS
        cv2.line(page, (0, y), (MARGIN - 2, y), (0, 0, 0), 1)
        cv2.putText(page, str(r + 1), (6, y + h // ROWS // 2 + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    return page


def write_frames(out: Path, key_path: Path) -> None:
    pick = np.random.default_rng(54321)
    cands = frame_candidates()
    chosen = []
    for lo, hi, n in LENGTH_STRATA:
        pool = [c for c in cands if lo <= c["seen_px"] < hi]
        chosen += [dict(pool[j], kind="rope") for j in pick.permutation(len(pool))[:n]]
    chosen += [dict(cands[j], kind="bare") for j in pick.permutation(len(cands))[:FRAME_CONTROLS]]
    key = []
    for n, j in enumerate(pick.permutation(len(chosen)), start=1):
        c = chosen[j]
        write_image(out / f"f{n:03d}.png", _with_margin(c["image"] if c["kind"] == "rope" else c["bare"]))
        key.append({k: v for k, v in c.items() if k not in ("image", "bare")} | {"id": f"f{n:03d}"})
    key_path.parent.mkdir(parents=True, exist_ok=True)
    key_path.write_text(json.dumps(key, indent=1) + "\n")
    print(f"{len(key)} frames in {out}, key in {key_path}; give raters the frames, not the key")


def rated_frames(key_path: Path, rating_paths: list[Path]) -> list[dict]:
    """The key's frames, each with its `votes`: 1 where a rater saw a caveline in a cell the rope
    passes through, 0.5 for "unsure" there, 0 otherwise (a "yes" in cells without rope is a false
    alarm: `false_alarms`). A rater may leave frames out; each frame keeps the votes it has."""
    key = _read_json(key_path)
    for frame in key:
        frame["votes"], frame["false_alarms"] = [], 0
    for path in rating_paths:
        answers = _read_json(path)
        if not isinstance(answers, dict):
            _fail(f"{path}: expected an object of frame ids")
        for frame in key:
            answer = answers.get(frame["id"])
            if answer is None:
                continue
            line, cells = (answer.get("line"), answer.get("cells", [])) if isinstance(answer, dict) else (None, None)
            if line not in ANSWERS or not isinstance(cells, list):
                _fail(f'{path}: {frame["id"]}: {answer!r}, expected {{"line": yes|no|unsure, "cells": [...]}}')
            on_rope = frame["kind"] == "rope" and bool(set(cells) & set(frame["rope_cells"]))
            frame["votes"].append(ANSWERS[line] if on_rope else 0.0)
            frame["false_alarms"] += int(line == "yes" and not on_rope)
    return [f for f in key if f["votes"]]


def _mean(values: list) -> float | None:
    return round(float(np.mean(values)), 3) if values else None


def score_frames(key_path: Path, rating_paths: list[Path]) -> dict:
    key = rated_frames(key_path, rating_paths)
    rope = [f for f in key if f["kind"] == "rope"]
    bare = [f for f in key if f["kind"] == "bare"]
    unseen = [f for f in rope if f["seen_px"] == 0]
    some = [f for f in rope if f["seen_px"] > 0]
    x = np.array([f["seen_px"] for f in some], float)
    y = np.array([np.mean(f["votes"]) for f in some])
    report = {"raters": len(rating_paths), "frames": len(key), "votes": sum(len(f["votes"]) for f in key)}
    if not some:
        _fail(f"{key_path}: no rated frame shows any seen rope: nothing to fit")
    report["controls_false_alarm"] = _mean([f["false_alarms"] / len(f["votes"]) for f in bare])
    report["unseen_rope_found"] = _mean([np.mean(f["votes"]) for f in unseen])
    report["bins"] = [
        {"seen_px": [lo, hi], "frames": int(np.sum(sel)), "found": round(float(y[sel].mean()), 2)}
        for lo, hi in zip(LENGTH_BINS[:-1], LENGTH_BINS[1:], strict=True)
        if np.any(sel := (x >= lo) & (x < hi))
    ]
    run = np.array([f["longest_run_px"] for f in some], float)
    length = x / np.maximum(1.0, [f["width_px"] for f in some])  # px along the rope, as seen_mask counts
    span = (2.0, 7.0)  # 7 to 1100 px
    for name, stat in (("seen_px", x), ("seen_length", length)):
        report[f"fifty_percent_{name}"] = round(fifty_percent_point(stat, y, span), 0)
        report[f"fifty_percent_{name}_90ci"] = [round(v, 0) for v in bootstrap_interval(stat, y, span)]
    report["auc"] = {
        "seen_px": round(auc(x, y), 3),
        "longest_run_px": round(auc(run, y), 3),
        "seen_length": round(auc(length, y), 3),
    }
    report["agreement_at"] = {
        str(t): round(float(np.mean(np.where(x >= t, y, 1 - y))), 3) for t in (13, 40, 60, 80, 120, 160)
    }
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sheets", help="render the rating sheets and their key")
    s.add_argument("out", type=Path)
    r = sub.add_parser("score", help="score ratings against the key")
    r.add_argument("key", type=Path)
    r.add_argument("ratings", type=Path, nargs="+")
    r.add_argument("--as-applied", action="store_true", help="also the rule as the loop applies it (renders)")
    r.add_argument("--json", action="store_true")
    f = sub.add_parser("frames", help="render whole frames for raters, and their key")
    f.add_argument("out", type=Path)
    f.add_argument("key", type=Path, help="where to write the key (outside OUT: raters see OUT)")
    g = sub.add_parser("score-frames", help="score whole-frame ratings against their key")
    g.add_argument("key", type=Path)
    g.add_argument("ratings", type=Path, nargs="+")
    args = ap.parse_args()
    if args.command == "frames":
        args.out.mkdir(parents=True, exist_ok=True)
        write_frames(args.out, args.key)
        return
    if args.command == "score-frames":
        print(json.dumps(score_frames(args.key, args.ratings), indent=1))
        return
    if args.command == "sheets":
        args.out.mkdir(parents=True, exist_ok=True)
        write_sheets(args.out)
        return
    report = score(args.key, args.ratings)
    if args.as_applied:
        report["as_applied"] = as_applied(args.key, args.ratings)
    if args.json:
        print(json.dumps(report, indent=1))
        return
    print(f"{report['raters']} raters, {report['rope_tiles']} rope tiles, {report['control_tiles']} controls")
    print(f"controls called seen: {report['controls_seen']}")
    for b in report["bins"]:
        print(f"  {b['levels'][0]:>3}-{b['levels'][1]:<3} levels: {b['tiles']:3d} tiles, seen by {b['seen']:.2f}")
    lo, hi = report["fifty_percent_90ci"]
    print(f"half the raters see a rope at {report['fifty_percent_levels']} levels (90 % interval {lo}-{hi})")
    print("agreement of a threshold with the raters:", report["agreement_at"])
    print("ROC AUC per statistic:", report["auc"])
    for level, kept in report.get("as_applied", {}).items():
        print(
            f"rule at {level} levels keeps {kept['kept_where_seen']:.2f} of the rope where raters saw it,"
            f" {kept['kept_where_not_seen']:.2f} where they did not"
        )


if __name__ == "__main__":
    main()
