"""Bad input from the command line: one `error:` line on stderr naming the file, exit 2."""

import subprocess
import sys

import pytest
from conftest import make_site


def clvit(*args):
    return subprocess.run([sys.executable, "-m", "clvit", *map(str, args)], capture_output=True, text=True)


def assert_one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert "Traceback" not in proc.stderr
    for f in fragments:
        assert f in lines[0]


@pytest.fixture(scope="module")
def broken_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("broken")
    make_site(root, "good")
    make_site(root, "nomask")
    (root / "nomask" / "masks" / "f0.png").unlink()
    make_site(root, "badsize", mask_size=(60, 48))
    make_site(root, "truncated")
    (root / "truncated" / "images" / "f1.png").write_bytes(b"\x89PNG\r\n\x1a\n trunc")
    (root / "empty" / "images").mkdir(parents=True)
    return root


@pytest.mark.parametrize(
    "site, fragments",
    [
        ("nomask", ["nomask/images/f0.png", "no mask"]),
        ("badsize", ["badsize/masks/f0.png", "60x48", "64x48"]),
        ("truncated", ["truncated/images/f1.png", "not a readable image"]),
        ("empty", ["empty/images", "no images"]),
    ],
)
def test_train_rejects_broken_data(broken_data, tmp_path, site, fragments):
    out = tmp_path / "run"
    proc = clvit("train", "--data", broken_data, "--train-sites", site, "--val-site", "", "--out", out)
    assert_one_line_error(proc, *fragments)
    assert not (out / "state.safetensors").exists()


def test_missing_data_folder_and_bad_flags(tmp_path):
    assert_one_line_error(
        clvit("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "r"), "nowhere", "does not exist"
    )
    assert_one_line_error(clvit("train", "--epochs", "many"), "--epochs")
    assert_one_line_error(clvit("train", "--data", tmp_path, "--size", "big"), "WIDTHxHEIGHT")


def test_ignoring_unseen_rope_needs_sites_that_have_it(broken_data, tmp_path):
    out = tmp_path / "run"
    proc = clvit(
        "train",
        "--data",
        broken_data,
        "--train-sites",
        "good",
        "--val-site",
        "",
        "--unseen-rope",
        "ignore",
        "--out",
        out,
    )
    assert_one_line_error(proc, str(broken_data), "--unseen-rope ignore", "ropes/", "no training site (good)")
    assert not out.exists()
    proc = clvit("experiment", "generalise", "--out", tmp_path / "g", "--unseen-rope", "ignore")
    assert_one_line_error(proc, "--unseen-rope ignore needs --truth seen")
    assert not (tmp_path / "g").exists()


def test_follow_names_a_bad_source_before_it_loads_a_model(tmp_path):
    # it once loaded the shipped model first: its note came before the error, and seconds passed
    assert_one_line_error(clvit("follow", tmp_path / "dive.mp4"), "dive.mp4", "no such file or folder")
    (tmp_path / "frame.png").write_bytes(b"")
    assert_one_line_error(clvit("follow", tmp_path / "frame.png"), "frame.png", "follow needs a camera")


def test_eval_rejects_a_checkpoint_of_another_model(tmp_path, broken_data):
    from clvit.checkpoint import ModelMeta, save_checkpoint
    from clvit.models import create_model

    # weights of another variant labelled as the default architecture
    odd = {"decoder_features": 64, "n_maps": 8}
    save_checkpoint(tmp_path / "w.safetensors", create_model("clvit-light", **odd), ModelMeta(model="clvit-light"))
    assert_one_line_error(
        clvit("eval", "--weights", tmp_path / "w.safetensors", "--data", broken_data, "--sites", "good"),
        "w.safetensors",
        "do not fit",
    )
    (tmp_path / "model.pt").write_bytes(b"\x80\x04pickle")
    assert_one_line_error(
        clvit("eval", "--weights", tmp_path / "model.pt", "--data", broken_data, "--sites", "good"), "model.pt"
    )


def test_help_lists_the_commands():
    proc = clvit("--help")
    assert proc.returncode == 0
    for command in ("train", "eval", "demo", "models"):
        assert command in proc.stdout


def test_help_imports_no_torch():
    code = "import sys, clvit.cli; clvit.cli.build_parser(); print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "False", proc.stderr


def test_every_argument_of_every_command_has_help():
    import argparse

    from clvit.cli import build_parser

    def undocumented(parser, name):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, subparser in action.choices.items():
                    yield from undocumented(subparser, f"{name} {sub}")
            elif not action.help:
                yield f"{name} {'/'.join(action.option_strings) or action.dest}"

    assert list(undocumented(build_parser(), "clvit")) == []


def test_every_training_setting_is_a_train_flag_and_weak_takes_a_few():
    from dataclasses import fields

    from clvit.cli import build_parser
    from clvit.cli.weak import _train_overrides
    from clvit.train import TrainConfig

    parser = build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]
    dests = {a.dest for a in train._actions}
    assert {f.name for f in fields(TrainConfig)} - dests == {"progress"}  # Python-only
    args = parser.parse_args(["weak", "train", "proj", "--epochs", "3", "--recipe", "paper", "--weak-weight", "0.2"])
    assert _train_overrides(args) == {"epochs": 3, "recipe": "paper", "weak_weight": 0.2}
    # the cpu recipe's strong augmentation washes out the new look a phase should adapt to
    args = parser.parse_args(["weak", "run", "proj", "--oracle", "truth", "--augment", "basic"])
    assert _train_overrides(args) == {"augment": "basic"}


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["train", "--epochs", "0"], "--epochs"),
        (["train", "--batch", "-2"], "--batch"),
        (["train", "--threshold", "1.5"], "--threshold"),
        (["train", "--lr", "-1e-3"], "--lr"),
        (["train", "--recipe", "fast"], "--recipe"),
        (["train", "--train-sites", ","], "at least one site"),
        (["train", "--model-kwargs", "[1]"], "JSON object"),
        (["detect", "x", "--weights", "w", "--out", "o", "--every", "0"], "--every"),
        (["weak", "run", "p", "--oracle", "g", "--phases", "0"], "--phases"),
        (["experiment", "table1", "--data", "d", "--out", "o", "--epochs", "0"], "--epochs"),
    ],
)
def test_impossible_flag_values_are_one_error_line(argv, fragment):
    assert_one_line_error(clvit(*argv), fragment)


def test_lines_with_a_missing_path_prints_only_the_error(tmp_path):
    proc = clvit("lines", str(tmp_path / "missing"))
    assert proc.stdout == ""
    assert_one_line_error(proc, "no such file or folder")
