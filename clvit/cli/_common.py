"""Small argument types shared by the command modules."""

from __future__ import annotations

import argparse


def sites_arg(text: str) -> list[str]:
    """'florida,spain' -> ['florida', 'spain']."""
    sites = [s.strip() for s in text.split(",") if s.strip()]
    if not sites:
        raise argparse.ArgumentTypeError("expected comma-separated site names, e.g. florida,spain")
    return sites
