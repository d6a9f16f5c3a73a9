"""File helpers shared by every command: atomic writes and checked image reads.

Everything that matters is written to a temporary file in the same folder and then renamed,
so a killed command never leaves a half-written file behind. Output folders are created with
their missing parents, by every command alike (`make_folder`, and `atomic_open` for a file's
folder); a file in the way, a full or read-only disk is one ClvitError naming the path.

Every image from outside (a file, a bag message, an annotation's claimed size) passes one size
check before it is decoded: at least 1x1 and at most MAX_IMAGE_PIXELS pixels, read from the
header (Pillow reads only the header on open), so a 100000x100000 PNG of a few bytes is refused
instead of allocating 30 GB. `check_image_size` is that rule for sizes known another way.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path
from typing import IO

import cv2
import numpy as np

from .errors import ClvitError, quote_path

# 10^8 pixels: a 12000x8000 photo passes (its RGB array is 288 MB), a decompression bomb does not.
MAX_IMAGE_PIXELS = 100_000_000
# Sizes a model is trained, exported or rendered at (paper: 960x540).
MIN_SIZE_PX, MAX_SIZE_PX = 16, 8192
# A configuration or bag metadata file is a few kB; these bounds stop a hostile one early.
MAX_YAML_BYTES, MAX_YAML_NODES = 1_000_000, 100_000

_UMASK = os.umask(0)
os.umask(_UMASK)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def cache_dir() -> Path:
    """clvit's own cache folder (converted weights, compiled models): $XDG_CACHE_HOME/clvit,
    else ~/.cache/clvit. Not created here."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "clvit"


def make_folder(path: str | os.PathLike) -> Path:
    """Create an output folder and its missing parents (the rule for every command's outputs),
    or raise ClvitError naming it: a file in the way, a read-only or full disk, no permission."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), path)
        raise ClvitError(f"{quote_path(blocker)}: is a file, expected a folder for the outputs") from None
    except OSError as e:
        raise write_error(path, e) from None
    return path


def write_error(path: str | os.PathLike, e: OSError) -> ClvitError:
    """The one-line error for an OSError while writing `path` (disk full, read-only, not a folder, ...)."""
    return ClvitError(f"{quote_path(path)}: cannot write ({e.strerror or type(e).__name__})")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; rename it over `path` on success. Missing
    parent folders are created; an OSError on the way (disk full, read-only folder, `path` a
    folder) becomes a ClvitError naming `path`, and the temporary file is removed."""
    path = Path(path)
    make_folder(path.parent)
    if path.is_dir():
        raise ClvitError(f"{quote_path(path)}: is a folder, expected a file name to write")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise write_error(path, e) from None
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the mode open() would
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise write_error(path, e) from None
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
        raise ClvitError(f"{quote_path(path)}: could not encode image")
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
    mask = _decode_bytes(quote_path(path), data, cv2.IMREAD_UNCHANGED, "mask image")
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
        raise ClvitError(
            f"{where}: {what} claims {width}x{height} pixels, more than the "
            f"{MAX_IMAGE_PIXELS:,} clvit reads (clvit.io.MAX_IMAGE_PIXELS)"
        )


def image_size(path: str | os.PathLike, what: str = "image") -> tuple[int, int]:
    """(width, height) of an image file from its header alone, size-checked (check_image_size)."""
    path = Path(path)
    try:
        empty = path.stat().st_size == 0
    except OSError:
        empty = False  # _read_file says why
    if empty or not path.is_file():
        _read_file(path)
    return _header_size(quote_path(path), path, what)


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
        raise ClvitError(
            f"{where}: {what} claims more than the {MAX_IMAGE_PIXELS:,} pixels clvit reads (clvit.io.MAX_IMAGE_PIXELS)"
        ) from None
    except Exception:  # Pillow raises many kinds for a broken header; all mean the same here
        raise ClvitError(f"{where}: not a readable {what} (corrupt, truncated or unknown format)") from None
    check_image_size(width, height, where, what)
    return width, height


def _is_palette_png(data: bytes) -> bool:
    # PNG signature, then the IHDR chunk: length, type, width, height, bit depth, colour type
    return data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) > 25 and data[25] == 3


def _palette_indices(path: Path, data: bytes) -> np.ndarray:
    from PIL import Image

    _header_size(quote_path(path), data, "mask image")
    try:
        with Image.open(BytesIO(data)) as image:
            indices = np.asarray(image)
    except Exception:  # Pillow raises many kinds for a broken file; all mean the same here
        raise ClvitError(f"{quote_path(path)}: not a readable mask image (corrupt or truncated palette PNG)") from None
    return (indices > 0).astype(np.uint8)


def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    return _decode_bytes(quote_path(path), _read_file(path), flags, what)


def _decode_bytes(where: str, data: bytes, flags: int, what: str) -> np.ndarray:
    _header_size(where, data, what)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        image = None
    if image is None or image.size == 0:
        raise ClvitError(f"{where}: not a readable {what} (corrupt, truncated or unknown format)")
    return image


def read_grey(path: str | os.PathLike, what: str = "mask image") -> np.ndarray:
    """Read an image file as grey uint8 HxW (colour converted), or raise ClvitError naming the file."""
    return _decode(Path(path), cv2.IMREAD_GRAYSCALE, what)


def decode_image_bytes(data: bytes, where: str, what: str = "image") -> np.ndarray:
    """Decode an encoded image (PNG, JPEG, ...) held in memory, e.g. a ROS CompressedImage,
    as RGB uint8 HxWx3 after the size check; `where` names it in errors."""
    if not data:
        raise ClvitError(f"{where}: {what} is empty")
    return cv2.cvtColor(_decode_bytes(where, data, cv2.IMREAD_COLOR, what), cv2.COLOR_BGR2RGB)


def _read_file(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ClvitError(f"{quote_path(path)}: no such file") from None
    except IsADirectoryError:
        raise ClvitError(f"{quote_path(path)}: is a folder, expected an image file") from None
    except OSError as e:
        raise ClvitError(f"{quote_path(path)}: cannot read ({e.strerror})") from None
    if not data:
        raise ClvitError(f"{quote_path(path)}: file is empty")
    return data


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly inside `folder`, sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def parse_size(text: str) -> tuple[int, int]:
    """'960x540' -> (960, 540) as (width, height); each side MIN_SIZE_PX..MAX_SIZE_PX."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ClvitError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 960x540") from None
    check_size(w, h, f"size {text!r}")
    return w, h


def check_size(width: int, height: int, where: str) -> None:
    """A size clvit renders, trains or exports at: each side MIN_SIZE_PX..MAX_SIZE_PX."""
    if not (MIN_SIZE_PX <= width <= MAX_SIZE_PX and MIN_SIZE_PX <= height <= MAX_SIZE_PX):
        raise ClvitError(f"{where}: width and height must be {MIN_SIZE_PX} to {MAX_SIZE_PX} pixels")


def load_yaml(path: str | os.PathLike, what: str = "YAML file"):
    """Parse an outside YAML file, bounded: at most MAX_YAML_BYTES of text and MAX_YAML_NODES
    nodes once aliases are expanded (a "billion laughs" file of a few hundred bytes expands to
    10^9 nodes), no recursive aliases. ClvitError naming the file otherwise."""
    import yaml

    path = Path(path)
    try:
        if path.stat().st_size > MAX_YAML_BYTES:
            raise ClvitError(f"{quote_path(path)}: {what} is over {MAX_YAML_BYTES:,} bytes")
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ClvitError(f"{quote_path(path)}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ClvitError(f"{quote_path(path)}: cannot read ({e})") from None
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        if root is None:
            return None
        _count_expanded_nodes(root, path)
        return yaml.SafeLoader(text).get_single_data()
    except yaml.YAMLError as e:
        raise ClvitError(f"{quote_path(path)}: not valid YAML ({' '.join(str(e).split())[:300]})") from None
    except RecursionError:
        raise ClvitError(f"{quote_path(path)}: {what} is nested too deeply") from None


def _count_expanded_nodes(root, path: Path) -> int:
    """Nodes of a composed YAML graph with every alias expanded, counted without expanding
    (an aliased node is one shared object: its count is computed once)."""
    import yaml

    counts: dict[int, int] = {}
    in_progress: set[int] = set()

    def count(node) -> int:
        key = id(node)
        if key in counts:
            return counts[key]
        if key in in_progress:
            raise ClvitError(f"{quote_path(path)}: a YAML alias refers to itself")
        in_progress.add(key)
        if isinstance(node, yaml.SequenceNode):
            n = 1 + sum(count(child) for child in node.value)
        elif isinstance(node, yaml.MappingNode):
            n = 1 + sum(count(k) + count(v) for k, v in node.value)
        else:
            n = 1
        in_progress.discard(key)
        if n > MAX_YAML_NODES:
            raise ClvitError(
                f"{quote_path(path)}: YAML expands to more than {MAX_YAML_NODES:,} values "
                "(aliases repeated inside aliases)"
            )
        counts[key] = n
        return n

    return count(root)
