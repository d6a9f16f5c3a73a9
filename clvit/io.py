"""File helpers shared by every command: atomic writes and checked image reads.

Everything that matters is written to a temporary file in the same folder and then renamed,
so a killed command never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from io import BytesIO
from pathlib import Path
from typing import IO, Iterator

import cv2
import numpy as np

from .errors import ClvitError

# 10^8 pixels: a 12000x8000 photo passes (its RGB array is 288 MB), a decompression bomb does not.
MAX_IMAGE_PIXELS = 100_000_000

_UMASK = os.umask(0)
os.umask(_UMASK)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; rename it over `path` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the mode open() would
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def write_json(path: str | os.PathLike, obj) -> None:
    write_text(path, json.dumps(obj, indent=2) + "\n")


def write_image(path: str | os.PathLike, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB (HxWx3) or grey (HxW) uint8 image atomically; format from the suffix."""
    path = Path(path)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    try:
        ok, buf = cv2.imencode(path.suffix or ".png", image, params)
    except cv2.error:  # OpenCV raises, rather than returns False, for a suffix it has no encoder for
        ok = False
    if not ok:
        raise ClvitError(f"{path}: could not encode image")
    write_bytes(path, buf.tobytes())


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as RGB uint8 HxWx3, or raise ClvitError naming the file."""
    return cv2.cvtColor(_decode(Path(path), cv2.IMREAD_COLOR, "image"), cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a caveline mask as uint8 HxW with values {0, 1}.

    The rule, by kind of file:

    - grey (8 or 16 bit): any non-zero pixel is caveline;
    - colour: a pixel is caveline when any colour channel is non-zero;
    - with an alpha channel (grey + alpha, RGBA): alpha is coverage, so a transparent pixel
      (alpha 0) is background whatever its colour, and an opaque or partly covered one follows
      the colour rule (an opaque RGBA mask with a black background is not all caveline);
    - palette (indexed) PNG: by index, not colour: index 0 is background, any other index is
      caveline (a white-background palette mask is not read inverted).
    """
    path = Path(path)
    data = _read_file(path)
    if _is_palette_png(data):
        return _palette_indices(path, data)
    mask = _decode_bytes(path, data, cv2.IMREAD_UNCHANGED, "mask image")
    if mask.ndim == 2:
        return (mask > 0).astype(np.uint8)
    colour = mask[..., :3] if mask.shape[2] >= 3 else mask[..., :1]
    caveline = colour.max(axis=2) > 0
    if mask.shape[2] in (2, 4):
        caveline &= mask[..., -1] > 0
    return caveline.astype(np.uint8)


def check_image_size(width: int, height: int, where: str, what: str = "image") -> None:
    """The one size rule for outside images: ClvitError unless 1 <= width, height and
    width * height <= MAX_IMAGE_PIXELS. `where` names the file or message."""
    if width < 1 or height < 1:
        raise ClvitError(f"{where}: {what} is {width}x{height} pixels (empty)")
    if width * height > MAX_IMAGE_PIXELS:
        raise ClvitError(f"{where}: {what} claims {width}x{height} pixels, more than the "
                         f"{MAX_IMAGE_PIXELS:,} clvit reads (clvit.io.MAX_IMAGE_PIXELS)")


def image_size(path: str | os.PathLike, what: str = "image") -> tuple[int, int]:
    """(width, height) of an image file from its header alone, size-checked (check_image_size)."""
    path = Path(path)
    try:
        empty = path.stat().st_size == 0
    except OSError:
        empty = False  # _read_file says why
    if empty or not path.is_file():
        _read_file(path)
    return _header_size(str(path), path, what)


def _header_size(where: str, data: bytes | Path, what: str) -> tuple[int, int]:
    """Pillow opens lazily: only the header of `data` (bytes or a file) is read here."""
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our limit decides
            with Image.open(BytesIO(data) if isinstance(data, bytes) else data) as image:
                width, height = image.size
    except Image.DecompressionBombError:
        raise ClvitError(f"{where}: {what} claims more than the {MAX_IMAGE_PIXELS:,} pixels "
                         "clvit reads (clvit.io.MAX_IMAGE_PIXELS)") from None
    except Exception:  # Pillow raises many kinds for a broken header; all mean the same here
        raise ClvitError(f"{where}: not a readable {what} (corrupt, truncated or unknown format)") from None
    check_image_size(width, height, where, what)
    return width, height


def _is_palette_png(data: bytes) -> bool:
    # PNG signature, then the IHDR chunk: length, type, width, height, bit depth, colour type
    return data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) > 25 and data[25] == 3


def _palette_indices(path: Path, data: bytes) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(BytesIO(data)) as image:
            indices = np.asarray(image)
    except Exception:  # Pillow raises many kinds for a broken file; all mean the same here
        raise ClvitError(f"{path}: not a readable mask image (corrupt or truncated palette PNG)") from None
    return (indices > 0).astype(np.uint8)


def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    return _decode_bytes(path, _read_file(path), flags, what)


def _decode_bytes(path: Path, data: bytes, flags: int, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ClvitError(f"{path}: not a readable {what} (corrupt, truncated or unknown format)")
    return image


def _read_file(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ClvitError(f"{path}: is a folder, expected an image file") from None
    except OSError as e:
        raise ClvitError(f"{path}: cannot read ({e.strerror})") from None
    if not data:
        raise ClvitError(f"{path}: file is empty")
    return data


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly inside `folder`, sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def parse_size(text: str) -> tuple[int, int]:
    """'960x540' -> (960, 540) as (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ClvitError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 960x540") from None
    if w < 16 or h < 16:
        raise ClvitError(f"size {text!r}: width and height must be at least 16 pixels")
    return w, h
