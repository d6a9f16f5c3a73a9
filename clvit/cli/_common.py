"""What the command modules share: argument types, flags made from a config dataclass, output.

Argument types turn a bad value into argparse's one-line `error:` (exit 2):
    comma_list("site")("florida,spain") -> ["florida", "spain"];  positive_int("3") -> 3;
    size_arg("320x180") -> (320, 180)
`add_config_arguments(parser, TrainConfig, only=...)` adds one flag per dataclass field (help,
bounds and choices from the field's metadata and type hint), every one defaulting to None
("not given"), and `config_from_args(args, TrainConfig, only=...)` collects the flags given.
`report(args, obj, text)` prints a command's result: `obj` as one JSON document with --json,
else `text`; under torchrun only rank 0 prints.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import typing
from dataclasses import MISSING, fields


# -------------------------------------------------------------------- argument types
def comma_list(what: str = "name", example: str = "florida,spain"):
    """An argparse type: 'florida, spain' -> ['florida', 'spain']; empty items are dropped, and
    none at all is an error ("give at least one site")."""

    def parse(text: str) -> list[str]:
        items = [s.strip() for s in text.split(",") if s.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"{text!r}: give at least one {what}, comma-separated, e.g. {example}")
        return items

    parse.__name__ = f"{what} list"
    return parse


def int_at_least(low: int):
    """An argparse type: a whole number >= low."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be {low} or more")
        return value

    parse.__name__ = "whole number"  # argparse names the type in its messages
    return parse


positive_int = int_at_least(1)


def number_between(low: float | None = None, high: float | None = None):
    """An argparse type: a number within [low, high] (either bound may be open)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if value != value or (low is not None and value < low) or (high is not None and value > high):
            bounds = " and ".join(
                s for s in (f">= {low:g}" if low is not None else "", f"<= {high:g}" if high is not None else "") if s
            )
            raise argparse.ArgumentTypeError(f"{text!r} must be a number {bounds}")
        return value

    parse.__name__ = "number"
    return parse


def positive_number(text: str) -> float:
    """An argparse type: a number above 0 (a rate, a timeout)."""
    value = number_between(0)(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number above 0")
    return value


positive_number.__name__ = "number"


def port_number(text: str) -> int:
    """An argparse type: a TCP/UDP port 0..65535 (0: any free one)."""
    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (0 to 65535; 0: any free one)")
    return int(text)


def size_arg(text: str) -> tuple[int, int]:
    """'320x180' -> (320, 180), width x height in px, each at least 16."""
    from ..errors import ClvitError
    from ..io import parse_size

    try:
        return parse_size(text)
    except ClvitError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def json_object(text: str) -> dict:
    """'{"n_maps": 16}' -> {'n_maps': 16}; anything but a JSON object is an error."""
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise argparse.ArgumentTypeError(f"{text[:80]!r}: not JSON ({str(e)[:100] or 'nested too deeply'})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text[:80]!r}: expected a JSON object, e.g. '{{\"n_maps\": 16}}'")
    return value


class NoValue(str):
    """What an empty optional text flag parses to (e.g. --val-site '' for no validation site):
    given, unlike a flag left out (None), so config_from_args passes it on as None."""


def optional_text(text: str) -> str:
    return text or NoValue()


# -------------------------------------------------------------------- flags from a config dataclass
def _selected(cls, only, exclude) -> list:
    chosen = [f for f in fields(cls) if (only is None or f.name in only) and f.name not in exclude]
    if only is not None and len(chosen) != len(only):
        raise AssertionError(f"{cls.__name__} has no field(s) {set(only) - {f.name for f in chosen}}")
    return chosen


def _flag_options(f, hint) -> dict:
    """add_argument keywords for field f with type hint `hint`."""
    from ..train.config import literal_choices, split_optional

    base, optional = split_optional(hint)
    low, high = f.metadata.get("min"), f.metadata.get("max")
    if base is bool:
        return {"action": argparse.BooleanOptionalAction}
    if literal_choices(base):
        return {"choices": literal_choices(base)}
    if base is int:
        return {"type": int_at_least(low) if low is not None else int, "metavar": "N"}
    if base is float:
        return {"type": number_between(low, high), "metavar": "X"}
    if base == list[str]:
        return {"type": comma_list(f.metadata.get("item") or "name")}
    if base == tuple[int, int]:
        return {"type": size_arg}
    if base is dict:
        return {"type": json_object}
    return {"type": optional_text if optional else str}


def _shown_default(f) -> str | None:
    text = f.metadata.get("default_text")
    if text is not None:
        return text
    default = f.default_factory() if f.default_factory is not MISSING else f.default
    if default is None:
        return None
    if isinstance(default, bool):
        return "on" if default else "off"
    if isinstance(default, list):
        return ",".join(map(str, default))
    if isinstance(default, dict):
        return json.dumps(default)
    return f"{default:g}" if isinstance(default, float) else str(default)


def flag_of(cls, name: str) -> str:
    """The command-line flag of field `name` of `cls`: --field-name, or its `flag` metadata."""
    f = next(f for f in fields(cls) if f.name == name)
    return "--" + (f.metadata.get("flag") or f.name.replace("_", "-"))


def add_config_arguments(parser, cls, only=None, exclude=(), help: dict | None = None) -> None:
    """One flag per field of dataclass `cls` (--field-name, or the field's `flag` metadata).
    Every flag defaults to None, so a config file's value applies unless the flag is given;
    --help shows the dataclass's defaults. `help` replaces the help text of some fields."""
    hints = typing.get_type_hints(cls)
    for f in _selected(cls, only, exclude):
        flag = flag_of(cls, f.name)
        text = (help or {}).get(f.name)
        if text is None:
            text = f.metadata.get("help", "")
            default = _shown_default(f)
            if default is not None:
                text += f" (default: {default})"
        options = _flag_options(f, hints[f.name])
        if f.metadata.get("metavar"):
            options["metavar"] = f.metadata["metavar"]
        parser.add_argument(flag, dest=f.name, default=None, help=text.replace("%", "%%"), **options)


def config_from_args(args, cls, only=None, exclude=()) -> dict:
    """The fields' values of the flags given on the command line (those not None)."""
    return {
        f.name: None if isinstance(getattr(args, f.name), NoValue) else getattr(args, f.name)
        for f in _selected(cls, only, exclude)
        if getattr(args, f.name, None) is not None
    }


# -------------------------------------------------------------------- post-processing parameters
def add_weights_argument(p) -> None:
    """--weights for the commands that run a model on footage; without it the shipped checkpoint
    (clvit.shipped) is used, so a first run needs no training."""
    p.add_argument(
        "--weights",
        default=None,
        help="checkpoint (.safetensors), exported model (.onnx) or OpenVINO IR (.xml) (default: the shipped "
        "clvit-light-lite0 trained on rendered caves only, docs/model-card.md)",
    )
    add_input_size_argument(p)


def add_input_size_argument(p) -> None:
    """--input-size of the commands that run a model on frames (detect, follow, sim)."""
    p.add_argument(
        "--input-size",
        type=size_arg,
        metavar="WxH",
        help="run the model at WxH (each side 64 to 1920) instead of the size it was trained at; the "
        "outputs stay at the frame's size. Smaller is faster and less accurate: the shipped model, trained "
        "at 640x360, keeps most of its accuracy at 480x270 (docs/model-card.md). An exported .onnx / .xml "
        "runs only at its own size (a --dynamic ONNX export at any)",
    )


def add_runtime_arguments(p, spin: bool = False) -> None:
    """--runtime and --precision, the same on every command that runs a model (Predictor)."""
    p.add_argument(
        "--runtime",
        choices=("torch", "onnx", "openvino"),
        default=None,
        help="torch, onnx (ONNX Runtime) or openvino (default: the one the weights file is for: "
        ".onnx -> onnx, .xml -> openvino, else torch); onnx/openvino with a .safetensors "
        "checkpoint export it in memory first",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "int8"),
        default="auto",
        help="openvino: auto (int8 for a quantised IR, else bf16 where the CPU has it, else fp32), "
        "fp32, bf16, or int8 (a quantised IR from 'clvit export --int8')",
    )
    if spin:
        p.add_argument(
            "--no-spin",
            action="store_true",
            help="onnx runtime: idle worker threads sleep instead of spinning (faster when other "
            "processes share the CPU, slower when the model has it to itself)",
        )


def add_line_param_flag(p) -> None:
    """--param NAME=VALUE (repeatable) of `clvit lines` and `clvit detect`."""
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a post-processing threshold (clvit.lines.LineParams; pixels at 960x540, "
        "scaled to the mask size), e.g. --param merge_angle_deg=8; repeatable",
    )


def line_params_from_args(pairs: list[str]):
    """LineParams with the --param overrides."""
    from ..errors import ClvitError
    from ..lines import LineParams

    known = [f.name for f in fields(LineParams)]
    overrides = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in known:
            raise ClvitError(f"--param {pair!r}: expected NAME=VALUE with NAME one of {', '.join(known)}")
        kind = type(getattr(LineParams(), name))
        try:
            overrides[name] = kind(value) if kind is not int else int(float(value))
        except ValueError:
            raise ClvitError(f"--param {pair!r}: {value!r} is not a number") from None
    return LineParams(**overrides)


# -------------------------------------------------------------------- output
def is_rank0() -> bool:
    """False in the other processes of a torchrun run: only rank 0 prints (once, not N times)."""
    return os.environ.get("RANK", "0") == "0"


def report(args, obj, text: str | None = None, json_line: bool = False) -> None:
    """A command's result on stdout: `obj` as one JSON document with --json (or, with
    `json_line`, as one line of a JSON Lines stream), else `text`."""
    if not is_rank0():
        return
    if getattr(args, "json", False):
        sys.stdout.write((json.dumps(obj) if json_line else json.dumps(obj, indent=2)) + "\n")
    elif text is not None:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def work_output(args):
    """With --json, whatever the work prints (training's per-epoch lines) goes to stderr, so
    stdout holds only the JSON."""
    return contextlib.redirect_stdout(sys.stderr) if getattr(args, "json", False) else contextlib.nullcontext()
