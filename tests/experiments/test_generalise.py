"""`clvit experiment generalise`: line errors by hand, and one tiny run end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from conftest import TINY_CLVIT

from clvit.cli import main
from clvit.errors import ClvitError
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


def test_seen_truth_is_scored_as_the_expert_scores(tmp_path):
    """A prediction of the whole rope where only its left half can be seen: recall (against the
    seen half) 1 and precision (against the rope) 1, so tolerance F1 1. Scored against the seen
    half alone, 58 of its 112 pixels lie within 2 px of the 56 seen ones (the seen half and two
    columns past its end): precision 58/112, F1 2p/(1+p). The line's geometry is the rope's."""
    import clvit.experiments.generalise as g
    from clvit.io import write_image

    rope = np.zeros((72, 128), np.uint8)
    rope[36, 8:120] = 255  # a horizontal line through the middle
    seen = rope.copy()
    seen[:, 64:] = 0
    site = tmp_path / "data" / "s"
    for folder, mask in (("masks", seen), ("ropes", rope)):
        (site / folder).mkdir(parents=True)
        write_image(site / folder / "s_00000.png", mask)
    (site / "images").mkdir()
    write_image(site / "images" / "s_00000.png", np.zeros((72, 128, 3), np.uint8))

    class WholeRope:
        def mask(self, image):
            return rope > 0

    scored = g.score_site(tmp_path / "data", "s", WholeRope())["model"]
    assert scored["tolerance_f1"] == pytest.approx(1.0)
    assert scored["angle_error_deg_median"] == pytest.approx(0.0, abs=0.5) and scored["line_found"] == 1.0
    for p in (site / "ropes").iterdir():
        p.unlink()
    p = 58 / 112
    assert g.score_site(tmp_path / "data", "s", WholeRope())["model"]["tolerance_f1"] == pytest.approx(
        2 * p / (1 + p), abs=1e-3
    )
    write_image(site / "ropes" / "s_00000.png", np.zeros((36, 64), np.uint8))  # a rope of another size
    with pytest.raises(ClvitError, match=r"ropes/s_00000\.png: rope mask is 64x36, its truth is 128x72"):
        g.score_site(tmp_path / "data", "s", WholeRope())


def test_cli_truth_seen_renders_ropes_and_says_so(tiny_checkpoint, tmp_path, capsys):
    args = ["experiment", "generalise", "--out", str(tmp_path / "g"), "--families", "clay", "--size", "128x72"]
    args += ["--train-frames", "1", "--val-frames", "1", "--test-frames", "2", "--weights", str(tiny_checkpoint)]
    assert main([*args, "--truth", "seen", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["truth"] == "seen" and result["families"]["clay"]["frames"] == 2
    assert len(list((tmp_path / "g" / "data" / "clay" / "ropes").iterdir())) == 2
    assert "can see" in (tmp_path / "g" / "generalise.md").read_text()
    assert main([*args, "--truth", "hazy"]) == 2
    assert "hazy" in capsys.readouterr().err
