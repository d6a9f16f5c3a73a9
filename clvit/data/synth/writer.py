"""The dataset on disk: `write_dataset` renders frames into ROOT/<site>/{images,masks,lines.jsonl},
and `contact_sheet` makes the preview."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from ...errors import ClvitError
from ...io import read_mask, write_bytes, write_image, write_text
from .frame import TRUTHS, frame_rng, render, render_seen
from .presets import BROAD_SITE, CHALLENGE_CONDITIONS, CHALLENGE_SITE, SITES, BroadSpace

MAX_SIDE_PX = 4096
PREVIEW_FRAMES_PER_SITE = 3
STORED = (("images", "jpg"), ("masks", "png"), ("ropes", "png"))  # a frame's files, by folder
# --------------------------------------------------------------------------------------------


def parse_sites(sites, extra=()) -> list[str]:
    """'florida,mexico' or a list -> checked, de-duplicated site names in the order given; 'broad'
    draws from the whole broad space, `extra` names more (the keys of write_dataset's `spaces`)."""
    known = SITES + (BROAD_SITE,) + tuple(extra)
    if isinstance(sites, str):
        sites = [s.strip() for s in sites.split(",")]
    names = []
    for s in sites:
        if not s:
            continue
        if s == CHALLENGE_SITE:
            raise ClvitError(f"site {s!r}: the challenge set is asked for with --challenge N (challenge=N)")
        if s not in known:
            raise ClvitError(f"site {s!r}: unknown (known: {', '.join(known)})")
        if s not in names:
            names.append(s)
    return names


# What a site folder holds while `clvit synth` renders it; removed once the site is complete.
INCOMPLETE_MARKER = ".clvit-synth-incomplete"


def rope_path(mask: str | Path) -> Path | None:
    """SITE/ropes/<name>.png beside SITE/masks/<name>.png where that file exists, else None."""
    mask = Path(mask)
    path = mask.parent.parent / "ropes" / mask.name
    return path if mask.parent.name == "masks" and path.is_file() else None


def read_rope(mask: str | Path, shape: tuple[int, int]) -> np.ndarray | None:
    """The whole rope beside a mask that marks only what can be seen (truth "seen"):
    SITE/ropes/<name>.png for SITE/masks/<name>.png, checked to be `shape` (rows, columns);
    None for an ordinary mask, or one that a ropes/ folder merely lies beside."""
    path = rope_path(mask)
    if path is None:
        return None
    rope = read_mask(path)
    if rope.shape != tuple(shape):
        raise ClvitError(f"{path}: rope mask is {rope.shape[1]}x{rope.shape[0]}, its truth is {shape[1]}x{shape[0]}")
    return rope


def write_dataset(
    out,
    sites=SITES,
    per_site: int = 100,
    challenge: int = 0,
    size=(960, 540),
    seed: int = 0,
    preview: bool = False,
    progress: bool = True,
    spaces: dict[str, BroadSpace] | None = None,
    truth: str = "rope",
) -> dict:
    """Render `per_site` frames for each site (and `challenge` CL-Challenge frames) into

        OUT/<site>/images/<site>_<index>.jpg   the frame (the camera's own JPEG, stored as is)
        OUT/<site>/masks/<site>_<index>.png    0 background, 255 caveline
        OUT/<site>/lines.jsonl                 one JSON object per frame (README, 'clvit synth')

    plus OUT/preview.png (a contact sheet) with `preview`. With `truth` "seen" the masks mark only
    the rope a person can see (`frame.seen_mask`) and OUT/<site>/ropes/<name>.png the whole rope,
    which the simulated expert of the labelling loop reads too (clvit.weak.expert). Site 'broad'
    draws every frame's look from the whole broad space; `spaces` adds named sites drawn from parts of it, e.g.
    {"train": BroadSpace().without(FAMILIES["tannic"]), "tannic": BroadSpace().only(FAMILIES["tannic"])}.
    Returns a summary dict (the CLI's --json).
    Frames listed in an earlier lines.jsonl but not rendered now are removed, so images, masks and
    lines.jsonl always agree. A site being rendered holds OUT/<site>/INCOMPLETE_MARKER until its
    lines.jsonl is written, so a run killed part-way leaves a site that datasets refuse to read.
    """
    from ...progress import progress_bar

    out = Path(out)
    spaces = dict(spaces or {})
    for name in spaces:
        if name in SITES + (CHALLENGE_SITE, BROAD_SITE) or not name or "/" in name or name.startswith("."):
            raise ClvitError(f"broad space name {name!r}: must be a plain folder name other than the site styles")
    names = parse_sites(sites, spaces)
    names += [n for n in spaces if n not in names]
    w, h = _check_size(size)
    for value, what in ((per_site, "per_site"), (challenge, "challenge"), (seed, "seed")):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
            raise ClvitError(f"{what} {value!r}: expected a whole number")
    if names and per_site < 1:
        raise ClvitError(f"per-site count {per_site}: must be at least 1")
    if challenge < 0:
        raise ClvitError(f"challenge count {challenge}: must be 0 or more")
    if seed < 0:
        raise ClvitError(f"seed {seed}: must be 0 or more")
    if not names and challenge == 0:
        raise ClvitError("nothing to render: give at least one site or a challenge count")
    if truth not in TRUTHS:
        raise ClvitError(f"truth {truth!r}: unknown (known: {', '.join(TRUTHS)})")
    if out.exists() and not out.is_dir():
        raise ClvitError(f"{out}: exists and is not a folder")
    plan = [(s, per_site) for s in names] + ([(CHALLENGE_SITE, challenge)] if challenge else [])
    for site, _ in plan:
        for sub in ("", "images", "masks", "ropes"):
            folder = out / site / sub
            if folder.exists() and not folder.is_dir():
                raise ClvitError(f"{folder}: exists and is not a folder")

    started = time.perf_counter()
    samples: dict[str, list] = {}
    total = sum(n for _, n in plan)
    with progress_bar(total=total, desc="synth", unit="frame", enabled=progress) as bar:
        for site, count in plan:
            site_dir = out / site
            marker = site_dir / INCOMPLETE_MARKER
            write_text(marker, json.dumps({"seed": seed, "per_site": count, "size": [w, h]}) + "\n")
            stale = set(_listed_names(site_dir / "lines.jsonl"))
            lines = []
            for index in range(count):
                condition = CHALLENGE_CONDITIONS[index % len(CHALLENGE_CONDITIONS)] if site == CHALLENGE_SITE else None
                style = BROAD_SITE if site in spaces else site
                name = f"{site}_{index:05d}"
                args = (style, frame_rng(seed, site, index), (w, h), condition, spaces.get(site))
                if truth == "seen":
                    jpeg, image, rope, mask, meta = render_seen(*args)
                    write_image(site_dir / "ropes" / f"{name}.png", rope * np.uint8(255))
                else:
                    jpeg, image, mask, meta = render(*args)
                    (site_dir / "ropes" / f"{name}.png").unlink(missing_ok=True)  # of an earlier "seen" run
                write_bytes(site_dir / "images" / f"{name}.jpg", jpeg)
                write_image(site_dir / "masks" / f"{name}.png", mask * np.uint8(255))
                lines.append(
                    json.dumps(
                        {
                            "name": name,
                            "image": f"images/{name}.jpg",
                            "mask": f"masks/{name}.png",
                            **({"rope": f"ropes/{name}.png"} if truth == "seen" else {}),
                            "site": site,
                            **meta,
                        },
                        separators=(",", ":"),
                    )
                )
                stale.discard(name)
                if preview and index < PREVIEW_FRAMES_PER_SITE:
                    samples.setdefault(site, []).append((image, mask, meta["condition"] or name))
                bar.update(1)
            write_text(site_dir / "lines.jsonl", "\n".join(lines) + "\n")
            for name in sorted(stale):  # frames of an earlier, larger run
                for path in (site_dir / sub / f"{name}.{ext}" for sub, ext in STORED):
                    path.unlink(missing_ok=True)
            if truth == "rope" and (site_dir / "ropes").is_dir() and not any((site_dir / "ropes").iterdir()):
                (site_dir / "ropes").rmdir()  # emptied of an earlier "seen" run's ropes
            marker.unlink()
    seconds = time.perf_counter() - started
    preview_path = None
    if preview:
        preview_path = out / "preview.png"
        write_image(preview_path, contact_sheet([(site, samples[site]) for site, _ in plan]))
    return {
        "out": str(out),
        "sites": [site for site, _ in plan],
        "counts": {site: n for site, n in plan},
        "frames": total,
        "size": [w, h],
        "seed": int(seed),
        "truth": truth,
        "seconds": round(seconds, 3),
        "frames_per_second": round(total / seconds, 2) if seconds > 0 else None,
        "preview": None if preview_path is None else str(preview_path),
    }


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ClvitError(f"size {size!r}: expected (width, height)") from None
    if not (16 <= w <= MAX_SIDE_PX and 16 <= h <= MAX_SIDE_PX):
        raise ClvitError(f"size {w}x{h}: width and height must be between 16 and {MAX_SIDE_PX} px")
    return w, h


def _listed_names(path: Path) -> list[str]:
    """Frame names in an existing lines.jsonl (none if it is missing or unreadable)."""
    try:
        text = path.read_text()
    except OSError:
        return []
    names = []
    for line in text.splitlines():
        try:
            name = json.loads(line).get("name")
        except (ValueError, AttributeError):
            continue
        if isinstance(name, str) and "/" not in name and "\\" not in name and not name.startswith("."):
            names.append(name)
    return names


def contact_sheet(rows, panel_width: int = 320) -> np.ndarray:
    """One row per site: each frame beside a copy with its mask tinted, the site name on the left.

    `rows` is [(label, [(image RGB, mask {0,1}, caption), ...]), ...]; returns an RGB uint8 image.
    """
    label_w, gap, caption_h = 110, 6, 18
    first = next(frames[0] for _, frames in rows if frames)
    ph = max(16, int(round(panel_width * first[0].shape[0] / first[0].shape[1])))
    cols = max(len(frames) for _, frames in rows)
    sheet_w = label_w + cols * (2 * panel_width + gap) + gap
    sheet_h = len(rows) * (ph + caption_h + gap) + gap
    sheet = np.full((sheet_h, sheet_w, 3), 24, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for r, (label, frames) in enumerate(rows):
        top = gap + r * (ph + caption_h + gap)
        cv2.putText(sheet, label, (8, top + caption_h + ph // 2), font, 0.6, (235, 235, 235), 1, cv2.LINE_AA)
        for c, (image, mask, caption) in enumerate(frames):
            left = label_w + c * (2 * panel_width + gap)
            small = cv2.resize(image, (panel_width, ph), interpolation=cv2.INTER_AREA)
            # area-shrunk mask, any coverage kept: a 2 px line must stay visible in the sheet
            small_mask = cv2.resize(mask.astype(np.float32), (panel_width, ph), interpolation=cv2.INTER_AREA) > 0.05
            tinted = small.copy()
            tinted[small_mask] = (0.35 * tinted[small_mask] + 0.65 * np.array([255, 40, 200])).astype(np.uint8)
            y = top + caption_h
            sheet[y : y + ph, left : left + panel_width] = small
            sheet[y : y + ph, left + panel_width : left + 2 * panel_width] = tinted
            cv2.putText(
                sheet, str(caption), (left + 2, top + caption_h - 5), font, 0.45, (200, 200, 200), 1, cv2.LINE_AA
            )
    return sheet
