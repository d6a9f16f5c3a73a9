"""`clvit experiment generalise`: line errors by hand, and one tiny run end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from conftest import TINY_CLVIT

from clvit.cli import main
from clvit.experiments.generalise import LineErrors, dominant_line_error, generalise
from clvit.lines import Line, detect_lines


def _line(angle_deg, offset_px):
    return Line(0, 0, 1, 1, angle_deg=angle_deg, offset_px=offset_px, votes=100)


def test_dominant_line_error_by_hand():
    assert dominant_line_error(_line(30, 5), _line(40, -5)) == pytest.approx((10.0, 10.0))
    # 1 and 179 deg are 2 deg apart; their directions point opposite ways, so the offsets' signs flip
    assert dominant_line_error(_line(1, 10), _line(179, -12)) == pytest.approx((2.0, 2.0))


def test_line_errors_count_misses_and_measure_found_lines():
    true = np.zeros((180, 320), np.uint8)
    cv2.line(true, (160, 0), (160, 179), 1, 3)  # vertical through the centre: angle 90, offset 0
    shifted = np.zeros_like(true)
    cv2.line(shifted, (150, 0), (150, 179), 1, 3)  # 10 px to the left
    errors = LineErrors()
    true_line = detect_lines(true).dominant
    errors.update(shifted, true_line)
    errors.update(np.zeros_like(true), true_line)
    errors.update(shifted, None)  # no truth line: not counted
    result = errors.result()
    assert result["frames_with_line"] == 2 and result["line_found"] == 0.5
    assert result["angle_error_deg_median"] == pytest.approx(0.0, abs=0.5)
    assert result["offset_error_px_median"] == pytest.approx(10.0, abs=1.0)


def test_tiny_run_end_to_end(tmp_path):
    out = tmp_path / "gen"
    result = generalise(
        out,
        families=["tannic", "open_water"],
        size=(96, 64),
        train_frames=6,
        val_frames=2,
        test_frames=3,
        epochs=1,
        batch=4,
        presets=1,
        model_kwargs=TINY_CLVIT,
        progress=False,
    )
    assert result == json.loads((out / "generalise.json").read_text())
    assert set(result["families"]) == {"tannic", "open_water"} and result["rendered"] is True
    assert result["trained_on"] == (
        "broad space without tannic, open_water, and 1 frames of each site style (florida, mexico, spain)"
    )
    # The site styles were trained on (one frame each) and scored on fresh frames of another seed.
    assert yaml.safe_load((out / "run" / "config.yaml").read_text())["train_sites"] == [
        "train",
        "florida",
        "mexico",
        "spain",
    ]
    assert {name: entry["frames"] for name, entry in result["presets"].items()} == {
        "florida": 1,
        "mexico": 1,
        "spain": 1,
    }
    trained = (out / "data" / "florida" / "images" / "florida_00000.jpg").read_bytes()
    assert (out / "preset-test" / "florida" / "images" / "florida_00000.jpg").read_bytes() != trained
    for entry in [*result["families"].values(), result["in_distribution"]]:
        for who in ("model", "classic"):
            assert 0.0 <= entry[who]["iou"] <= 1.0 and 0.0 <= entry[who]["tolerance_f1"] <= 1.0
            assert set(entry[who]) >= {"angle_error_deg_median", "offset_error_px_median", "line_found"}
    assert result["families"]["tannic"]["frames"] == 3 and result["in_distribution"]["frames"] == 2

    def looks(site):
        return [json.loads(line)["look"] for line in (out / "data" / site / "lines.jsonl").read_text().splitlines()]

    assert all(look["water"] == "tannic" and look["scene"] != "open_water" for look in looks("tannic"))
    assert all(look["scene"] == "open_water" and look["water"] != "tannic" for look in looks("open_water"))
    assert all(look["water"] != "tannic" and look["scene"] != "open_water" for look in looks("train") + looks("val"))
    text = (out / "generalise.md").read_text()
    assert "| held-out tannic | 3 |" in text and "| site style mexico | 1 |" in text and "rendered" in text


def test_cli_scores_given_weights_and_rejects_bad_families(tiny_checkpoint, tmp_path, capsys):
    code = main(
        [
            "experiment",
            "generalise",
            "--out",
            str(tmp_path / "g"),
            "--families",
            "clay",
            "--size",
            "128x72",
            "--train-frames",
            "1",
            "--val-frames",
            "1",
            "--test-frames",
            "2",
            "--weights",
            str(tiny_checkpoint),
            "--json",
        ]
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["trained_on"] is None and result["families"]["clay"]["frames"] == 2
    assert main(["experiment", "generalise", "--out", str(tmp_path / "h"), "--families", "atlantis"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "atlantis" in err and err.count("\n") == 1
