"""What an annotation reader gives back: one `ImageLabel` per image, and an `ImportReport` of
what else it saw (shapes left out, labels, empty images), shared by the CVAT, COCO and LabelMe
readers; and `read_json`, their one way to read a JSON file."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np

from ...errors import ClvitError
from ...io import check_image_size
from .shapes import render_caveline_mask, validate_shapes


@dataclasses.dataclass
class ImageLabel:
    """One image's hand label as read from an annotation file; the lists run over its shapes."""

    name: str  # the image name as the file writes it (may include folders)
    width: int | None  # None: the file does not say (old LabelMe); `sized` sets it
    height: int | None
    shapes: list[dict]  # geometry, see clvit.weak.formats.shapes
    labels: list[str]  # the annotation label of each shape (e.g. "caveline")
    kinds: list[str] = dataclasses.field(default_factory=list)  # the shape type as the file names it
    sources: list[str] = dataclasses.field(default_factory=list)  # CVAT: "auto" (machine-made), "manual", ...

    def mask(self) -> np.ndarray:
        """The caveline mask, uint8 HxW in {0, 1}."""
        if self.width is None or self.height is None:
            raise ClvitError(f"{self.name}: the file gives no image size")
        return render_caveline_mask(self.shapes, self.width, self.height)

    def geometry(self, source: str) -> dict:
        """What `Project.save_hand_label` stores, so the label can be redrawn or re-edited."""
        return {"source": source, "width": self.width, "height": self.height, "shapes": self.shapes}

    def sized(self, width: int, height: int, where: str) -> ImageLabel:
        """This label on an image of width x height, its shapes checked against that size."""
        return dataclasses.replace(
            self, width=width, height=height, shapes=validate_shapes(self.shapes, width, height, where)
        )

    @property
    def machine_made(self) -> bool:
        """Every shape is one a machine made and nobody edited (CVAT source "auto")."""
        return bool(self.sources) and all(s == "auto" for s in self.sources)


@dataclasses.dataclass
class ImportReport:
    """What a reader saw besides the labels it returns: the shapes it left out, by kind (the
    shape type as the file names it: "point", "circle", a COCO "box", ...; LabelMe's
    "__ignore__" regions under that name), every annotation label in the file, and the images
    the file lists without a kept shape."""

    skipped: Counter = dataclasses.field(default_factory=Counter)
    labels_seen: Counter = dataclasses.field(default_factory=Counter)
    empty_images: list[str] = dataclasses.field(default_factory=list)

    def keep(self, label: str) -> None:
        self.labels_seen[label] += 1

    def skip(self, kind: str, label: str) -> None:
        self.skipped[kind] += 1
        self.labels_seen[label] += 1


def check_claimed_size(where: str, name: str, width: int, height: int, frame_size=None) -> None:
    """An image size an annotation file claims, checked before anything is drawn at it: the one
    pixel limit (clvit.io.check_image_size) and, when the caller knows the frame the image goes
    to (`frame_size(name)` -> its (width, height), or None), that frame's size."""
    check_image_size(width, height, f"{where}: image {name!r}")
    size = frame_size(name) if frame_size is not None else None
    if size is not None and tuple(size) != (width, height):
        raise ClvitError(
            f"{where}: image {name!r} is {width}x{height} in the file but the frame it matches is {size[0]}x{size[1]}"
        )


def read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8-sig"))  # a BOM (Windows editors) is not JSON
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ClvitError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:  # the parser recurses once per nesting level
        raise ClvitError(f"{path}: JSON nested too deeply") from None
    except OSError as e:
        raise ClvitError(f"{path}: cannot read ({e.strerror})") from None
