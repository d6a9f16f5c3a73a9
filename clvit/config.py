"""Training configurations as YAML files, and the record of what a run actually used.

    clvit train --config runs.yaml --epochs 40     # flags given on the command line win

Precedence: flags given explicitly > the file > TrainConfig's defaults. A file holds TrainConfig
fields (clvit/train.py) by name; `train-sites` and `train_sites` both work:

    model: clvit-light
    data: data
    train_sites: [florida, spain]       # or "florida,spain"
    val_site: mexico
    size: 320x180                       # or [320, 180]
    epochs: 20
    model_kwargs: {decoder_features: 128}

Every run writes config.yaml (for people) and config.json (for programs) next to its checkpoints:
the resolved configuration plus `version` (clvit), `git_commit`/`git_dirty` (of the clvit source
tree, when it is a git checkout) and `runtime` (world size, device, precision, ...). Either file
is a valid --config: those record-only keys are ignored when read back.
"""

from __future__ import annotations

import difflib
import json
import subprocess
from dataclasses import fields
from pathlib import Path

from .errors import ClvitError

# Keys a saved config carries for the record; reading a file back skips them.
RECORD_KEYS = ("version", "git_commit", "git_dirty", "runtime")
# Sample lists come only from Python (the weak loop); a saved config holds their lengths.
PYTHON_ONLY = ("train_samples", "val_samples")


def _config_fields() -> dict[str, str]:
    """TrainConfig field name -> its annotation text (e.g. 'float | None')."""
    from .train import TrainConfig

    return {f.name: str(f.type) for f in fields(TrainConfig) if f.name not in PYTHON_ONLY}


def _convert(key: str, type_text: str, value, where: str):
    """A file's value for `key`, checked against the field's annotation and converted."""
    def wrong(expected: str):
        return ClvitError(f"{where}: {key}: expected {expected}, got {value!r}")

    optional = "None" in type_text
    base = type_text.replace("| None", "").strip()
    if value is None or (optional and value == "" and base == "str"):
        if optional:
            return None
        raise wrong(base)
    if base == "bool":
        if not isinstance(value, bool):
            raise wrong("true or false")
        return value
    if base == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong("an integer")
        return value
    if base == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong("a number")
        return float(value)
    if base == "str":
        if not isinstance(value, str):
            raise wrong("a string")
        return value
    if base == "list[str]":
        if isinstance(value, str):
            value = [s.strip() for s in value.split(",") if s.strip()]
        if not isinstance(value, list) or not value or not all(isinstance(s, str) for s in value):
            raise wrong("a list of names, e.g. [florida, spain]")
        return value
    if base == "tuple[int, int]":
        from .io import check_size, parse_size

        if isinstance(value, str):
            try:
                return parse_size(value)
            except ClvitError:
                raise wrong("WIDTHxHEIGHT, e.g. 320x180") from None
        if (isinstance(value, list) and len(value) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                                  for v in value)):
            check_size(*value, f"{where}: {key}")
            return tuple(value)
        raise wrong("WIDTHxHEIGHT, e.g. 320x180, or [width, height]")
    if base == "dict":
        if not isinstance(value, dict):
            raise wrong("a mapping, e.g. {decoder_features: 128}")
        return value
    raise AssertionError(f"TrainConfig.{key}: no converter for {type_text!r}")  # pragma: no cover


def config_values(raw: dict, where: str = "config") -> dict:
    """Check a mapping read from a file: known keys only, right types. Returns TrainConfig kwargs."""
    if not isinstance(raw, dict):
        raise ClvitError(f"{where}: expected a mapping of settings (key: value), got {type(raw).__name__}")
    known = _config_fields()
    values = {}
    for key, value in raw.items():
        name = str(key).replace("-", "_")
        if name in RECORD_KEYS or name in PYTHON_ONLY:
            continue
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"known keys: {', '.join(known)}"
            raise ClvitError(f"{where}: unknown setting {key!r} ({hint})")
        values[name] = _convert(name, known[name], value, where)
    return values


def load_config(path: str | Path) -> dict:
    """The settings in a YAML (or JSON) file, checked, as TrainConfig keyword arguments."""
    from .io import load_yaml

    path = Path(path)
    raw = load_yaml(path, "config file")  # bounded: a billion-laughs file is refused, not expanded
    return config_values(raw if raw is not None else {}, str(path))


def merge_config(file_values: dict | None = None, flag_values: dict | None = None):
    """TrainConfig from defaults, overridden by the file's values, overridden by explicit flags."""
    from .train import TrainConfig

    return TrainConfig(**{**(file_values or {}), **(flag_values or {})})


def config_record(cfg) -> dict:
    """cfg as plain JSON/YAML data (tuples as lists, sample lists as their lengths)."""
    return json.loads(json.dumps(cfg.to_json()))


def git_revision() -> dict:
    """{'git_commit': sha or None, 'git_dirty': bool or None} of the clvit source tree. Only when
    this package *is* a git checkout's clvit/ folder: an installed copy inside some other
    repository (a venv in a project) must not report that repository's commit."""
    package = Path(__file__).resolve().parent

    def git(*args) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(package), *args], capture_output=True, text=True, timeout=10)

    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() / "clvit" != package:
            return {"git_commit": None, "git_dirty": None}
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"git_commit": None, "git_dirty": None}
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".")
        return {"git_commit": head.stdout.strip(), "git_dirty": bool(dirty.stdout.strip()) if dirty.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):  # no git installed, or it hung
        return {"git_commit": None, "git_dirty": None}


def to_yaml(record: dict) -> str:
    import yaml

    return yaml.safe_dump(record, sort_keys=False, default_flow_style=None, width=100)


def save_run_config(out: str | Path, cfg, runtime: dict | None = None) -> dict:
    """Write out/config.yaml and out/config.json: cfg plus version, git commit and runtime facts."""
    from . import __version__
    from .io import write_json, write_text

    out = Path(out)
    record = {**config_record(cfg), "version": __version__, **git_revision(), "runtime": runtime or {}}
    record = json.loads(json.dumps(record, default=str))  # plain YAML types (torch's version is a str subclass)
    header = ("# The configuration this run used (clvit train --config FILE reruns it; "
              "version, git_* and runtime are for the record).\n")
    write_text(out / "config.yaml", header + to_yaml(record))
    write_json(out / "config.json", record)
    return record
