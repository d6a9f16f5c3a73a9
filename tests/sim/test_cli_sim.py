"""`clvit sim` from the command line: a tiny suite, and one `error:` line with exit 2 for bad input."""

from __future__ import annotations

import json

import pytest

from clvit.cli import main

TINY = ["sim", "--courses", "1", "--length-m", "3", "--size", "160x90", "--latency-ms", "100"]


def test_tiny_suite_json_and_outputs(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(TINY + ["--detector", "oracle,blind", "--json", "--out", str(out)]) == 0
    results = json.loads(capsys.readouterr().out)
    assert set(results["detectors"]) == {"oracle", "blind"}
    oracle = results["detectors"]["oracle"]["summary"]
    for field in (
        "metres_before_first_intervention",
        "interventions_per_100m",
        "cross_track_mean_m",
        "cross_track_p95_m",
        "heading_error_mean_deg",
        "heading_error_p95_deg",
        "lost_time_share",
        "recoveries",
        "junctions_right_line",
    ):
        assert field in oracle
    assert oracle["interventions"] == 0
    assert json.loads((out / "results.json").read_text()) == results
    for name in ("oracle_course0.png", "oracle_course0.mp4", "blind_course0.mp4"):
        assert (out / name).stat().st_size > 0


def test_table_has_a_row_per_detector(capsys):
    assert main(TINY + ["--detector", "oracle"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("detector") and lines[1].startswith("oracle") and len(lines) == 2


CAMERA = "width: 480\nheight: 270\nfx: 340\nfy: 340\ncx: 240\ncy: 135\nmount: {height_m: 0.8, pitch_deg: 35}\n"


@pytest.mark.parametrize(
    "make,flags,problem",
    [
        (None, ["--camera", "{p}"], "no such camera file"),
        ("width: [\n", ["--camera", "{p}"], "not valid YAML"),
        (CAMERA.replace("pitch_deg: 35", "pitch_deg: -5"), ["--camera", "{p}"], "horizon"),
        (None, ["--control", "{p}"], "no such control gains file"),
        ("speed: 3\n", ["--control", "{p}"], "unknown gain"),
        (None, ["--detector", "oracle,yolo"], "detector 'yolo'"),
        ("not a checkpoint", ["--detector", "{p}.safetensors"], "not a readable .safetensors"),
        (None, ["--fps", "30"], "5 to 10 Hz"),
    ],
)
def test_bad_input_is_one_error_line(tmp_path, capsys, make, flags, problem):
    path = tmp_path / "input.yaml"
    if make is not None:
        path.write_text(make)
        if any("safetensors" in f for f in flags):
            (tmp_path / "input.yaml.safetensors").write_text(make)
    argv = TINY + [f.format(p=path) for f in flags]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and problem in err[0]
    if "{p}" in " ".join(flags):
        assert str(path) in err[0]


def test_checkpoint_of_the_wrong_kind(tmp_path, capsys):
    """A real .safetensors file that is no clvit checkpoint (no metadata)."""
    import torch
    from safetensors.torch import save_file

    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(path))
    assert main(TINY + ["--detector", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and str(path) in err[0] and "not a clvit checkpoint" in err[0]


def test_ctrl_c_keeps_what_finished(tmp_path, capsys, monkeypatch):
    import clvit.sim.run as sim_run

    real, calls = sim_run.run_course, []

    def interrupted_on_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(sim_run, "run_course", interrupted_on_the_second)
    out = tmp_path / "out"
    assert main(TINY + ["--courses", "3", "--detector", "oracle", "--json", "--out", str(out)]) == 130
    results = json.loads(capsys.readouterr().out)
    assert results["interrupted"] is True
    assert [c["course_seed"] for c in results["detectors"]["oracle"]["courses"]] == [0]
    assert json.loads((out / "results.json").read_text())["interrupted"] is True
