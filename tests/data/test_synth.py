"""The synthetic cave renderer and `clvit synth`: determinism, layout, masks that match the line."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from clvit.cli import main
from clvit.data.synth import CHALLENGE_CONDITIONS, SITES, frame_rng, render_frame, write_dataset
from clvit.errors import ClvitError
from clvit.io import read_image, read_mask

SMALL = (160, 96)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _records(root: Path, site: str) -> list[dict]:
    return [json.loads(line) for line in (root / site / "lines.jsonl").read_text().splitlines()]


def _distance_to_polyline(points, shape) -> np.ndarray:
    """Distance in px from every pixel to the polyline (drawn 1 px thin)."""
    canvas = np.full(shape, 255, np.uint8)
    pts = np.round(np.asarray(points)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(canvas, [pts], False, 0, 1, cv2.LINE_8)
    return cv2.distanceTransform(canvas, cv2.DIST_L2, 5)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    summary = write_dataset(out, SITES, per_site=3, challenge=5, size=SMALL, seed=7, preview=True, progress=False)
    return out, summary


def test_layout_and_lines_jsonl(dataset):
    out, summary = dataset
    assert summary["counts"] == {"florida": 3, "mexico": 3, "spain": 3, "challenge": 5}
    assert summary["frames"] == 14 and summary["size"] == [160, 96] and summary["seed"] == 7
    assert summary["frames_per_second"] > 0
    for site, n in summary["counts"].items():
        records = _records(out, site)
        assert [r["name"] for r in records] == [f"{site}_{i:05d}" for i in range(n)]
        for r in records:
            image = read_image(out / site / r["image"])
            mask = read_mask(out / site / r["mask"])
            assert image.shape == (96, 160, 3) and mask.shape == (96, 160)
            assert mask.any()
            assert r["width_px"] >= 2
            assert len(r["points"]) >= 2 and all(0 <= x <= 159 and 0 <= y <= 95 for x, y in r["points"])
            assert {"markers", "condition", "style", "occluded"} <= r.keys()
            if site == "challenge":
                assert r["condition"] in CHALLENGE_CONDITIONS and r["style"] in SITES
            else:
                assert r["condition"] is None and r["style"] == site
    # masks on disk are 0/255 only, as the layout promises
    raw = cv2.imread(str(out / "spain" / "masks" / "spain_00000.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(raw)) <= {0, 255}
    sheet = read_image(summary["preview"])
    assert sheet.shape[0] > 4 * 40 and sheet.shape[1] > 6 * 100


def test_same_seed_same_bytes_other_seed_other_bytes(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    write_dataset(again, SITES, per_site=3, challenge=5, size=SMALL, seed=7, preview=True, progress=False)
    assert _files(again) == _files(out)
    other = tmp_path / "other"
    write_dataset(other, ["mexico"], per_site=3, size=SMALL, seed=8, progress=False)
    for name in ("mexico/images/mexico_00000.jpg", "mexico/masks/mexico_00000.png"):
        assert (other / name).read_bytes() != (out / name).read_bytes()


def test_frames_do_not_depend_on_frame_count(dataset, tmp_path):
    out, _ = dataset
    write_dataset(tmp_path / "one", ["florida"], per_site=1, size=SMALL, seed=7, progress=False)
    assert (tmp_path / "one/florida/images/florida_00000.jpg").read_bytes() == (
        out / "florida/images/florida_00000.jpg"
    ).read_bytes()


def test_rerun_with_fewer_frames_removes_the_extra_ones(tmp_path):
    write_dataset(tmp_path, ["spain"], per_site=3, size=SMALL, seed=1, progress=False)
    write_dataset(tmp_path, ["spain"], per_site=1, size=SMALL, seed=1, progress=False)
    assert sorted(p.name for p in (tmp_path / "spain/images").iterdir()) == ["spain_00000.jpg"]
    assert sorted(p.name for p in (tmp_path / "spain/masks").iterdir()) == ["spain_00000.png"]
    assert len(_records(tmp_path, "spain")) == 1


def test_no_two_frames_alike(dataset):
    out, _ = dataset
    images = [read_image(p).astype(np.int16) for p in sorted(out.glob("*/images/*.jpg"))]
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            assert np.abs(images[i] - images[j]).mean() > 3


@pytest.mark.parametrize("style", SITES + ("challenge",))
def test_mask_is_the_line_and_markers_are_not(style):
    for index in range(6):
        image, mask, meta = render_frame(style, frame_rng(3, style, index), size=(320, 180))
        assert image.dtype == np.uint8 and image.shape == (180, 320, 3)
        assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 1}
        dist = _distance_to_polyline(meta["points"], mask.shape)
        # every caveline pixel lies on the line (within half its width plus rasterisation slack) ...
        assert dist[mask > 0].max() <= meta["width_px"] / 2 + 1.5
        # ... and most of the line is in the mask (markers and rock in front take only a little)
        on_line = dist < 0.5
        assert mask[on_line].mean() > (0.3 if meta["occluded"] else 0.7)
        for marker in meta["markers"]:
            x, y = int(round(marker["x"])), int(round(marker["y"]))
            assert mask[min(y, 179), min(x, 319)] == 0, marker


def test_shadow_is_not_caveline():
    rendered = 0
    for index in range(4):
        _, mask, meta = render_frame("challenge", frame_rng(5, "challenge", index), (320, 180), condition="shadow")
        assert meta["condition"] == "shadow" and meta["shadow_offset_px"] is not None
        shadow_points = np.asarray(meta["points"]) + np.asarray(meta["shadow_offset_px"])
        dist_line = _distance_to_polyline(meta["points"], mask.shape)
        dist_shadow = _distance_to_polyline(shadow_points, mask.shape)
        clear = (dist_shadow < 0.5) & (dist_line > meta["width_px"] + 2)
        if clear.any():
            rendered += 1
            assert mask[clear].max() == 0
    assert rendered >= 2


def test_florida_lines_are_thinner():
    widths = {
        site: [render_frame(site, frame_rng(0, site, i), (960, 540))[2]["width_px"] for i in range(5)] for site in SITES
    }
    assert max(widths["florida"]) <= 4 and min(widths["florida"]) >= 2
    assert max(widths["florida"]) < min(widths["mexico"]) and max(widths["florida"]) < min(widths["spain"])
    # the width scales with the frame, but never below 2 px
    _, mask, meta = render_frame("florida", frame_rng(0, "florida", 0), (64, 36))
    assert meta["width_px"] == 2 and mask.any()


def test_challenge_covers_every_condition(tmp_path):
    write_dataset(tmp_path, [], per_site=1, challenge=10, size=(64, 48), seed=2, progress=False)
    conditions = [r["condition"] for r in _records(tmp_path, "challenge")]
    assert sorted(set(conditions)) == sorted(CHALLENGE_CONDITIONS)
    assert not (tmp_path / "florida").exists()


def test_odd_and_tiny_sizes_render():
    for size in ((16, 16), (97, 61), (61, 97)):
        image, mask, meta = render_frame("spain", np.random.default_rng(0), size)
        assert image.shape == (size[1], size[0], 3) and mask.shape == (size[1], size[0]) and mask.any()


def test_python_api_rejects_bad_input(tmp_path):
    with pytest.raises(ClvitError, match="unknown"):
        write_dataset(tmp_path, ["atlantis"], per_site=1, size=SMALL, progress=False)
    with pytest.raises(ClvitError, match="at least 1"):
        write_dataset(tmp_path, ["spain"], per_site=0, size=SMALL, progress=False)
    with pytest.raises(ClvitError, match="between 16"):
        write_dataset(tmp_path, ["spain"], per_site=1, size=(8, 8), progress=False)
    with pytest.raises(ClvitError, match="unknown"):
        render_frame("atlantis", np.random.default_rng(0), SMALL)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--size", "big"], "size"),
        (["--size", "960x0"], "size"),
        (["--sites", "florida,atlantis"], "atlantis"),
        (["--per-site", "0"], "per-site"),
        (["--challenge", "-1"], "challenge"),
    ],
)
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, args, needle):
    assert main(["synth", str(tmp_path / "out"), "--per-site", "1", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and needle in err
    assert not (tmp_path / "out").exists()


def test_cli_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("keep me")
    assert main(["synth", str(target), "--per-site", "1", "--size", "64x48"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and "not a folder" in err
    assert target.read_text() == "keep me"


def test_cli_json_summary(tmp_path, capsys):
    assert (
        main(
            [
                "synth",
                str(tmp_path / "d"),
                "--sites",
                "mexico",
                "--per-site",
                "2",
                "--size",
                "64x48",
                "--seed",
                "4",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["counts"] == {"mexico": 2} and summary["size"] == [64, 48] and summary["seed"] == 4
    assert {"sites", "frames", "seconds", "frames_per_second", "preview"} <= summary.keys()
    assert len(list((tmp_path / "d/mexico/images").glob("*.jpg"))) == 2


def test_a_synth_run_killed_part_way_is_refused_by_datasets_until_rendered_again(tmp_path, monkeypatch):
    """A killed `clvit synth` left a site without lines.jsonl that training used without a word."""
    import clvit.data.synth.writer as writer
    from clvit.data.dataset import find_samples
    from clvit.errors import ClvitError

    real_render, calls = writer.render, []

    def killed_after_two_frames(*args, **kwargs):
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real_render(*args, **kwargs)

    monkeypatch.setattr(writer, "render", killed_after_two_frames)
    with pytest.raises(KeyboardInterrupt):
        writer.write_dataset(tmp_path, ["florida"], per_site=4, size=(64, 36), progress=False)
    assert len(list((tmp_path / "florida" / "images").iterdir())) == 2  # two frames and their masks ...
    with pytest.raises(ClvitError, match="unfinished 'clvit synth' run"):  # ... that no dataset reads
        find_samples(tmp_path, ["florida"])
    monkeypatch.setattr(writer, "render", real_render)
    writer.write_dataset(tmp_path, ["florida"], per_site=4, size=(64, 36), progress=False)
    assert len(find_samples(tmp_path, ["florida"])) == 4
    assert not (tmp_path / "florida" / writer.INCOMPLETE_MARKER).exists()
