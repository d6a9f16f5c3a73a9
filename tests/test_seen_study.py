"""The seen truth's contrast threshold and the rating study it comes from (bench/seen_study.py)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from clvit.data.synth.frame import SEEN_LENGTH_SHARE, SEEN_LEVELS, seen_mask

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "bench" / "seen-study"


@pytest.fixture(scope="module")
def seen_study():
    spec = importlib.util.spec_from_file_location("seen_study", ROOT / "bench" / "seen_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("levels, seen_px", [(7.5, 0), (10.0, 300)])
def test_a_rope_under_the_raters_threshold_is_not_seen(levels, seen_px):
    """A 1 px rope 300 px long at a uniform contrast: at 7.5 levels (which the blind raters saw in
    fewer than half of the crops; the rule's earlier 6 levels kept it) none of it is seen, at 10 all."""
    mask = np.zeros((20, 320), np.uint8)
    mask[10, 10:310] = 1
    assert int(seen_mask(mask, levels * mask.astype(np.float32), 1.0).sum()) == seen_px


def test_the_fit_recovers_the_contrast_that_half_see(seen_study):
    """Ratings drawn as the expected votes of a logistic in log contrast with its half point at 9
    levels (and the fit's 4 % floor): the fit finds 9 (its grid step in log contrast is 0.025)."""
    x = np.geomspace(1.0, 60.0, 80)
    y = 0.04 + 0.96 / (1 + np.exp(-4.0 * (np.log(x) - np.log(9.0))))
    assert seen_study.fifty_percent_point(x, y) == pytest.approx(9.0, abs=0.25)
    assert seen_study.fifty_percent_point(x * 2, y) == pytest.approx(18.0, abs=0.5)


def test_the_seen_rule_sits_where_the_stored_raters_put_it(seen_study):
    """SEEN_LEVELS lies within the 90 % interval of the stored study's half point; the raters'
    answers are read from the committed files, so a changed constant or key fails here."""
    ratings = sorted(STUDY.glob("ratings-*.json"))
    assert len(ratings) >= 2
    report = seen_study.score(STUDY / "key.json", ratings)
    lo, hi = report["fifty_percent_90ci"]
    assert lo <= SEEN_LEVELS <= hi
    assert report["controls_seen"] < 0.15  # the raters rarely saw a rope that was not there
    key = json.loads((STUDY / "key.json").read_text())
    assert {t["kind"] for t in key} == {"rope", "bare"}


def test_a_ratings_file_with_a_bad_answer_is_one_error_line(seen_study, tmp_path, capsys):
    bad = tmp_path / "ratings.json"
    bad.write_text(json.dumps({"sheet01": {"1": "maybe"}}))
    with pytest.raises(SystemExit) as exit_info:
        seen_study.rated_key(STUDY / "key.json", [bad])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: sheet01 tile 1: 'maybe'")


# ---------------------------------------------------------------- the whole-frame study
def test_grid_cells_are_named_from_the_top_left(seen_study):
    """8 columns A-H of 80 px and 4 rows of 90 px on a 640x360 frame (by hand)."""
    mask = np.zeros((360, 640), np.uint8)
    mask[0, 0] = mask[359, 639] = mask[90, 79] = mask[89, 80] = 1
    assert seen_study._cells(mask) == ["A1", "A2", "B1", "H4"]


def _frame_key(tmp_path, **frame):
    key = tmp_path / "key.json"
    key.write_text(json.dumps([{"id": "f001", "kind": "rope", "rope_cells": ["C2", "D2"], **frame}]))
    return key


def test_a_yes_counts_only_where_the_rope_is(seen_study, tmp_path):
    """A yes in a cell the rope crosses is found (1), an unsure there half; a yes elsewhere is a
    false alarm and counts as not found; a rater who left the frame out adds no vote."""
    key = _frame_key(tmp_path)
    answers = [
        {"f001": {"line": "yes", "cells": ["D2", "E2"]}},
        {"f001": {"line": "unsure", "cells": ["C2"]}},
        {"f001": {"line": "yes", "cells": ["A4"]}},
        {},
    ]
    paths = []
    for n, answer in enumerate(answers):
        paths.append(tmp_path / f"r{n}.json")
        paths[-1].write_text(json.dumps(answer))
    (frame,) = seen_study.rated_frames(key, paths)
    assert frame["votes"] == [1.0, 0.5, 0.0]
    assert frame["false_alarms"] == 1


def test_a_whole_frame_answer_without_its_form_is_one_error_line(seen_study, tmp_path, capsys):
    key = _frame_key(tmp_path)
    bad = tmp_path / "ratings.json"
    bad.write_text(json.dumps({"f001": "yes"}))
    with pytest.raises(SystemExit) as exit_info:
        seen_study.rated_frames(key, [bad])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: f001: 'yes'")


def test_the_fit_recovers_a_length_half_point(seen_study):
    """The same fit over lengths (its grid moved to 7-1100 px): a logistic in log length with
    its half point at 100 px is found at 100 (grid step 0.031 in log length: about 3 %)."""
    x = np.geomspace(5.0, 1000.0, 80)
    y = 0.04 + 0.96 / (1 + np.exp(-3.0 * (np.log(x) - np.log(100.0))))
    assert seen_study.fifty_percent_point(x, y, (2.0, 7.0)) == pytest.approx(100.0, rel=0.04)


def test_the_seen_length_sits_where_the_whole_frame_raters_put_it(seen_study):
    """SEEN_LENGTH_SHARE of the study's 640 px frames lies within the 90 % interval of the stored
    whole-frame study's half point; its controls drew no "yes", and short seen stretches (under
    40 px) were found less often than long ones (over 320 px)."""
    ratings = sorted(STUDY.glob("frames-ratings-*.json"))
    assert len(ratings) >= 2
    report = seen_study.score_frames(STUDY / "frames-key.json", ratings)
    lo, hi = report["fifty_percent_seen_length_90ci"]
    assert lo <= SEEN_LENGTH_SHARE * 640 <= hi
    assert report["controls_false_alarm"] < 0.1
    found = {tuple(b["seen_px"]): b["found"] for b in report["bins"]}
    assert found[(1, 40)] < 0.5 < found[(320, 10**6)]
