"""What an annotation reader gives back: one `ImageLabel` per image, and an `ImportReport` of
what it kept and what it left out, shared by the CVAT, COCO and LabelMe readers."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np

from ...errors import ClvitError
from .shapes import render_caveline_mask


@dataclasses.dataclass
class ImageLabel:
    """One image's hand label as read from an annotation file."""

    name: str                 # the image name as the file writes it (may include folders)
    width: int
    height: int
    shapes: list[dict]        # geometry, see the module docstring
    labels: list[str]         # the annotation label of each shape (e.g. "caveline")

    def mask(self) -> np.ndarray:
        """The caveline mask, uint8 HxW in {0, 1}."""
        return render_caveline_mask(self.shapes, self.width, self.height)

    def geometry(self, source: str) -> dict:
        """What `Project.save_hand_label` stores, so the label can be redrawn or re-edited."""
        return {"source": source, "width": self.width, "height": self.height, "shapes": self.shapes}


@dataclasses.dataclass
class ImportReport:
    """Shapes a reader kept (`imported`) and left out (`skipped`), counted by kind: the shape
    type as the file names it ("polyline", "polygon", "mask", LabelMe's "circle", ...); and
    the kept shapes counted by annotation label (`labels`)."""

    imported: Counter = dataclasses.field(default_factory=Counter)
    skipped: Counter = dataclasses.field(default_factory=Counter)
    labels: Counter = dataclasses.field(default_factory=Counter)

    def keep(self, kind: str, label: str) -> None:
        self.imported[kind] += 1
        self.labels[label] += 1

    def skip(self, kind: str) -> None:
        self.skipped[kind] += 1


def read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ClvitError(f"{path}: not valid JSON ({e})") from None
    except OSError as e:
        raise ClvitError(f"{path}: cannot read ({e.strerror})") from None
