"""The seen truth's contrast threshold and the rating study it comes from (bench/seen_study.py)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from clvit.data.synth.frame import SEEN_LEVELS, seen_mask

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
