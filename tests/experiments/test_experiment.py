"""`clvit experiment table1`: the table from a hand-made result, and one tiny real case."""

from __future__ import annotations

import json

import pytest

from clvit.cli import main
from clvit.experiments import table1


def _result():
    phases = [
        {
            "phase": 1,
            "iou": 0.25,
            "f1": 0.4,
            "good_share": 0.15,
            "accepted": 3,
            "rejected": 17,
            "hand_labelled": 4,
            "labelled": 7,
            "remaining": 13,
            "decided_automatically": 0,
        },
        {
            "phase": 2,
            "iou": 0.5,
            "f1": 0.6667,
            "good_share": 0.4,
            "accepted": 8,
            "rejected": 5,
            "hand_labelled": 5,
            "labelled": 20,
            "remaining": 0,
            "decided_automatically": 0,
        },
    ]
    return {
        "data": "data",
        "phases": 2,
        "accept_iou": 0.5,
        "auto_error": None,
        "reduced": True,
        "size": [96, 64],
        "epochs": 1,
        "frames_per_site": 20,
        "budget_per_phase": 4,
        "models": ["clvit-light", "unet"],
        "cases": [
            {
                "train_sites": ["florida", "spain"],
                "test_site": "mexico",
                "models": {
                    "clvit-light": {
                        "frames": 20,
                        "hand_labels": 9,
                        "weak_labels": 11,
                        "hand_share": 0.45,
                        "decisions": {},
                        "seconds": 1.0,
                        "phases": phases,
                    }
                },
            }
        ],
    }


def test_markdown_rows_by_hand():
    text = table1.table1_markdown(_result())
    assert "| Florida + Spain | Mexico | 1 | IoU | 25.00 | - |" in text
    assert "|  |  |  | F1 | 66.67 | - |" in text  # phase 2's F1 row; unet did not run
    assert "| Mexico | clvit-light | 20 | 2 | 40.0 | 5 | 0 |" in text
    assert "| Mexico | clvit-light | 20 | all | 55.0 | 9 | 0 |" in text  # 11 of 20 weak


def test_bad_arguments(tmp_path, capsys):
    with pytest.raises(Exception, match="nosuchmodel"):
        table1.table1(tmp_path, ["nosuchmodel"], out=tmp_path / "out")
    assert main(["experiment", "table1", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "needs images/ and masks/" in capsys.readouterr().err


def test_one_tiny_case_end_to_end(synthetic_root, tmp_path, capsys):
    out = tmp_path / "t1"
    code = main(
        [
            "experiment",
            "table1",
            "--data",
            str(synthetic_root),
            "--models",
            "clvit-light",
            "--phases",
            "1",
            "--cases",
            "spain",
            "--size",
            "64x64",
            "--epochs",
            "1",
            "--batch",
            "8",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result == json.loads((out / "table1.json").read_text())
    (case,) = result["cases"]
    assert case["train_sites"] == ["florida", "mexico"] and case["test_site"] == "spain"
    entry = case["models"]["clvit-light"]
    assert entry["frames"] == 8 and entry["hand_labels"] + entry["weak_labels"] == 8  # all labelled in 1 phase
    (phase,) = entry["phases"]
    assert 0.0 <= phase["iou"] <= 1.0 and phase["remaining"] == 0
    # both from one set of pixel counts: F1 = 2 TP / (2 TP + FP + FN) = 2 IoU / (1 + IoU)
    assert phase["f1"] == pytest.approx(2 * phase["iou"] / (1 + phase["iou"]), abs=2e-4)
    # every frame of the test site is decided in the one phase, accepted or sent for a hand label
    assert phase["accepted"] + phase["rejected"] == 8 and phase["labelled"] == 8
    assert phase["good_share"] == pytest.approx(phase["accepted"] / 8, abs=1e-3)
    assert "| Florida + Mexico | Spain | 1 | IoU |" in (out / "table1.md").read_text()
