"""--config FILE: YAML -> TrainConfig -> YAML round trips, precedence of flags, bad files."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from clvit import __version__
from clvit.cli import build_parser, main
from clvit.cli.train import train_config_of_args
from clvit.errors import ClvitError
from clvit.train import TrainConfig
from clvit.train.config import git_revision, load_config, merge_config, save_run_config


def config_of(argv):
    return train_config_of_args(build_parser().parse_args(["train", *argv]))


def test_run_config_round_trips_through_yaml_and_json(tmp_path):
    cfg = TrainConfig(
        model="unet",
        data="data",
        train_sites=["florida", "mexico"],
        val_site=None,
        out=str(tmp_path),
        size=(160, 96),
        epochs=3,
        batch=5,
        lr=1e-4,
        lambda_dice=0.5,
        seed=7,
        amp="bf16",
        sync_bn=False,
        model_kwargs={"n_maps": 16, "nested": {"a": [1, 2]}},
        max_steps=40,
    )
    record = save_run_config(tmp_path, cfg, runtime={"world_size": 2, "device": "cpu"})
    for name in ("config.yaml", "config.json"):
        assert TrainConfig(**load_config(tmp_path / name)) == cfg
    saved = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert saved == json.loads((tmp_path / "config.json").read_text()) == record
    assert saved["version"] == __version__ and saved["runtime"] == {"world_size": 2, "device": "cpu"}
    assert saved["size"] == [160, 96]
    # A second trip gives the same file.
    save_run_config(tmp_path / "again", TrainConfig(**load_config(tmp_path / "config.yaml")), record["runtime"])
    assert yaml.safe_load((tmp_path / "again" / "config.yaml").read_text()) == saved


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_commit_is_that_of_the_source_tree():
    package = Path(__file__).resolve().parents[2] / "clvit"
    head = subprocess.run(["git", "-C", str(package), "rev-parse", "HEAD"], capture_output=True, text=True)
    info = git_revision()
    if head.returncode == 0:
        assert info["git_commit"] == head.stdout.strip() and isinstance(info["git_dirty"], bool)
    else:
        assert info == {"git_commit": None, "git_dirty": None}


def test_flags_given_win_over_the_file_which_wins_over_defaults(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(
        "model: unet\ndata: data\ntrain-sites: florida,mexico\nval_site: ''\nsize: 160x96\n"
        "epochs: 7\nbatch: 3\nlr: 0.01\nmodel_kwargs: {n_maps: 16}\n"
    )
    cfg, resume = config_of(["--config", str(path), "--epochs", "9", "--batch", "8", "--lambda-ce", "2"])
    assert not resume
    assert (cfg.epochs, cfg.batch, cfg.lambda_ce) == (9, 8, 2.0)  # flags, even --batch 8 = the default
    assert (cfg.model, cfg.train_sites, cfg.val_site, cfg.size, cfg.lr) == (
        "unet",
        ["florida", "mexico"],
        None,
        (160, 96),
        0.01,
    )  # the file
    assert cfg.model_kwargs == {"n_maps": 16}
    assert (cfg.lambda_dice, cfg.seed, cfg.device, cfg.out) == (1.0, 0, "auto", "runs/unet")  # defaults
    assert merge_config(load_config(path), {"epochs": 1}).epochs == 1


def test_print_config_gives_a_file_that_reads_back_the_same(tmp_path, capsys):
    argv = [
        "--data",
        "d",
        "--size",
        "128x72",
        "--model-kwargs",
        '{"decoder_features": 128}',
        "--no-sync-bn",
        "--val-site",
        "",
        "--amp",
        "off",
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(["train", *argv, "--print-config"]) == 0
    path = tmp_path / "printed.yaml"
    path.write_text(capsys.readouterr().out)
    assert config_of(["--config", str(path)]) == config_of(argv)
    assert not (tmp_path / "o").exists()  # printing trains nothing


@pytest.mark.parametrize(
    "text, message",
    [
        ("epoch: 3\n", "unknown setting 'epoch' (did you mean 'epochs'?)"),
        ("epochs: ten\n", "epochs: expected an integer, got 'ten'"),
        ("size: 12x8\n", "size: expected WIDTHxHEIGHT"),
        ("compile: yes please\n", "compile: expected true or false"),
        ("train_sites: []\n", "train_sites: expected a list of names"),
        ("epochs: [3\n", "not valid YAML"),
        ("- a\n- b\n", "expected a mapping of settings"),
        ("epochs: 0\n", "epochs: must be at least 1"),
        ("threshold: 1.5\n", "threshold: must be at most 1"),
        ("recipe: fast\n", "recipe: expected one of cpu, paper"),
    ],
)
def test_bad_config_file_is_one_error_line(tmp_path, capsys, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ClvitError, match="bad.yaml"):
        load_config(path)
    assert main(["train", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: ") and message in err and err.count("\n") == 1


def test_missing_config_and_missing_data(tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path / "none.yaml")]) == 2
    assert "no such config file" in capsys.readouterr().err
    (tmp_path / "empty.yaml").write_text("# nothing\n")
    assert main(["train", "--config", str(tmp_path / "empty.yaml")]) == 2
    assert "--data ROOT is required" in capsys.readouterr().err


def test_a_caller_deciding_some_settings_passes_on_only_the_others():
    from clvit.train.config import config_with

    cfg = config_with({"model": "unet", "out": "o"}, {"epochs": 3, "lr": None})
    assert (cfg.model, cfg.out, cfg.epochs, cfg.lr) == ("unet", "o", 3, None)
    with pytest.raises(ClvitError, match="unknown training option.*epoch, model"):
        config_with({"model": "unet"}, {"model": "dpt", "epoch": 3})


def test_python_configs_are_checked_against_the_same_bounds():
    with pytest.raises(ClvitError, match="batch 0: must be at least 1"):
        TrainConfig(batch=0).resolved()
    with pytest.raises(ClvitError, match="amp 'fp8': choose one of auto, bf16, fp16, off"):
        TrainConfig(amp="fp8").resolved()
