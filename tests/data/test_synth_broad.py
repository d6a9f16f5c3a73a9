"""The broad renderer: every factor drawn per frame and recorded, pinned factors honoured (width and
colour read back from the rendered mask and image), families held out, the same seed the same bytes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from clvit.cli import main
from clvit.data.synth import (
    FAMILIES,
    LINE_COLOURS,
    SCENES,
    BroadSpace,
    Look,
    frame_rng,
    line_contrast,
    render_frame,
    sample_look,
    write_dataset,
)
from clvit.data.synth.geometry import polyline_band
from clvit.errors import ClvitError

SIZE = (320, 180)
# a frame with one plain line and nothing in front of it, so what the mask holds is the rope alone
PLAIN = dict(
    line_wear="new",
    water="neutral",
    line_layout="single",
    loop=False,
    knots=0,
    markers=0,
    reel=False,
    silt_cloud=False,
    distractors=(),
    distortion_k1=0.0,
    rolling_shutter_px=0.0,
    interlaced=False,
    turbidity=0.0,
    white_balance=(1.0, 1.0, 1.0),
    vignetting=0.0,
    exposure=1.5,
    tie_off=False,
    motion_blur_px=0.0,
    video_blocks=False,
    jpeg_quality=95,
)


def _distance_to_polyline(points, shape) -> np.ndarray:
    canvas = np.full(shape, 255, np.uint8)
    cv2.polylines(canvas, [np.round(np.asarray(points)).astype(np.int32).reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8)
    return cv2.distanceTransform(canvas, cv2.DIST_L2, 5)


def _plain_frames(width_px, colour, count=3):
    """Frames whose line is long and not hidden in part (rock in front is drawn by chance)."""
    found = []
    for index in range(40):
        image, mask, meta = render_frame(
            "broad", frame_rng(0, "plain", index), SIZE, line_width_px=width_px, line_colour=colour, **PLAIN
        )
        length = float(np.linalg.norm(np.diff(np.asarray(meta["points"]), axis=0), axis=1).sum())
        if not meta["occluded"] and length > 150:
            found.append((image, mask, meta, length))
        if len(found) == count:
            return found
    raise AssertionError("too few plain frames")


@pytest.mark.parametrize("width_px", [1.0, 3.0, 6.0])
def test_asked_width_is_the_masks_width(width_px):
    for _, mask, meta, length in _plain_frames(width_px, "white"):
        assert meta["width_px"] == width_px and meta["look"]["line_width_px"] == width_px
        # a band of width w along a line of length L covers about w * L pixel centres
        assert mask.sum() / length == pytest.approx(width_px, rel=0.12)
        dist = _distance_to_polyline(meta["points"], mask.shape)
        assert dist[mask > 0].max() <= width_px / 2 + 1.0


def test_sub_pixel_line_has_a_one_pixel_mask():
    for _, mask, meta, length in _plain_frames(0.6, "white"):
        assert meta["width_px"] == 0.6
        assert mask.sum() / length == pytest.approx(1.0, rel=0.15)


@pytest.mark.parametrize(
    "colour, check",
    [
        ("white", lambda d: d.min() > 20 and d.min() / d.max() > 0.6),  # brighter, and in all channels alike
        ("green", lambda d: d[1] > 30 and d[1] - max(d[0], d[2]) > 30),  # brighter in green than in red or blue
        ("orange", lambda d: d[0] > 30 and d[0] - d[2] > 30),
    ],
)
def test_asked_colour_is_the_lines_colour(colour, check):
    for image, mask, meta, _ in _plain_frames(4.0, colour):
        assert meta["look"]["line_colour"] == colour
        assert meta["line_rgb"] == [int(round(v * 255)) for v in LINE_COLOURS[colour]]
        dist = _distance_to_polyline(meta["points"], mask.shape)
        ring = (dist > 5) & (dist < 9)
        difference = image[mask > 0].astype(float).mean(0) - image[ring].astype(float).mean(0)
        assert check(difference), difference


def test_thinner_line_is_fainter_at_the_same_place():
    thin = render_frame("broad", frame_rng(0, "plain", 3), SIZE, line_width_px=0.5, line_colour="white", **PLAIN)
    thick = render_frame("broad", frame_rng(0, "plain", 3), SIZE, line_width_px=2.0, line_colour="white", **PLAIN)
    on = (thin[1] > 0) & (thick[1] > 0)
    assert on.sum() > 50
    assert thick[0][on].astype(float).mean() > thin[0][on].astype(float).mean() + 10


def test_a_frame_without_its_lines_differs_only_around_them():
    from clvit.data.synth.frame import render

    _, image, mask, _ = render("broad", frame_rng(0, "plain", 5), SIZE, fixed=dict(PLAIN, line_colour="white"))
    _, bare, bare_mask, _ = render(
        "broad", frame_rng(0, "plain", 5), SIZE, fixed=dict(PLAIN, line_colour="white"), lines=False
    )
    assert (bare_mask == mask).all() and mask.sum() > 50  # every draw as usual: the same line, the same mask
    # blur and JPEG blocks spread the rope a little; further out nothing may change
    near = cv2.distanceTransform((mask == 0).astype(np.uint8), cv2.DIST_L2, 5) < 20
    assert (image[~near] == bare[~near]).all()
    assert np.abs(image[mask > 0].astype(int) - bare[mask > 0].astype(int)).max() > 50


def test_line_contrast_ranks_a_bright_line_over_a_dark_one_in_dark_water():
    bright = dict(PLAIN, line_colour="white", line_width_px=3.0)
    dark = dict(PLAIN, line_colour="black", line_width_px=0.5, water="tannic", exposure=0.5)
    rng = frame_rng(0, "plain", 5)
    high = line_contrast("broad", rng, SIZE, **bright)
    low = line_contrast("broad", rng, SIZE, **dark)
    assert high > 60 > 8 > low  # sRGB levels; a white rope under a lamp against near-black water
    assert line_contrast("broad", rng, SIZE, **bright) == high  # the rng is copied, not consumed


def test_every_factor_lands_in_lines_jsonl_and_stays_in_range(tmp_path):
    write_dataset(tmp_path, ["broad"], per_site=12, size=(128, 72), seed=3, progress=False)
    records = [json.loads(line) for line in (tmp_path / "broad/lines.jsonl").read_text().splitlines()]
    assert len(records) == 12
    space = BroadSpace()
    fields = set(Look.__dataclass_fields__)
    for r in records:
        look = r["look"]
        assert set(look) == fields and r["style"] == "broad"
        assert space.line_width_px_at_960[0] <= look["line_width_px_at_960"] <= space.line_width_px_at_960[1]
        assert look["line_width_px"] == pytest.approx(max(look["line_width_px_at_960"] * 128 / 960, 0.5), abs=1e-3)
        assert look["water"] in space.water and look["scene"] in space.scenes
        assert look["line_colour"] in space.line_colours and 20 <= look["jpeg_quality"] <= 95
        assert 0 <= look["turbidity"] <= 1 and look["lights"] in (1, 2)
        assert len(r["lines"]) >= 1 and r["lines"][0]["points"] == r["points"]
    # the factors vary from frame to frame
    assert len({r["look"]["scene"] for r in records}) >= 3 and len({r["look"]["water"] for r in records}) >= 2


def test_same_seed_same_bytes(tmp_path):
    for run in ("a", "b"):
        write_dataset(tmp_path / run, ["broad"], per_site=3, size=(96, 64), seed=5, progress=False)
    write_dataset(tmp_path / "c", ["broad"], per_site=3, size=(96, 64), seed=6, progress=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 7
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    assert (tmp_path / "a/broad/images/broad_00000.jpg").read_bytes() != (
        tmp_path / "c/broad/images/broad_00000.jpg"
    ).read_bytes()


def test_held_out_family_is_never_drawn_for_training_and_always_for_testing():
    space = BroadSpace()
    for name, family in FAMILIES.items():
        train, test = space.without(family), space.only(family)
        for i in range(40):
            assert not family.contains(sample_look(np.random.default_rng(i), train, (960, 540))), name
            assert family.contains(sample_look(np.random.default_rng(i), test, (960, 540))), name
    thin = sample_look(np.random.default_rng(0), space.only(FAMILIES["thin_white"]), (480, 270))
    assert thin.line_colour == "white" and 0.5 <= thin.line_width_px_at_960 <= 2.0
    assert thin.line_width_px == pytest.approx(max(thin.line_width_px_at_960 / 2, 0.5))
    tiny = sample_look(np.random.default_rng(0), space, (96, 54), line_width_px_at_960=1.0)
    assert tiny.line_width_px == 0.5  # 0.1 px would be invisible at 96 wide


def test_named_spaces_render_into_their_own_folders(tmp_path):
    family = FAMILIES["open_water"]
    write_dataset(
        tmp_path,
        [],
        per_site=4,
        size=(96, 64),
        seed=0,
        progress=False,
        spaces={"train": BroadSpace().without(family), "open_water": BroadSpace().only(family)},
    )
    scenes = {
        site: {json.loads(line)["look"]["scene"] for line in (tmp_path / site / "lines.jsonl").read_text().split()}
        for site in ("train", "open_water")
    }
    assert scenes["open_water"] == {"open_water"} and "open_water" not in scenes["train"]
    with pytest.raises(ClvitError, match="plain folder name"):
        write_dataset(tmp_path, [], per_site=1, size=(96, 64), spaces={"mexico": BroadSpace()}, progress=False)


def test_mask_is_only_rope_and_markers_distractors_hide_it():
    """With markers, knots off, distractors on: every mask pixel lies on one of the recorded lines."""
    checked = 0
    for index in range(12):
        _, mask, meta = render_frame(
            "broad",
            frame_rng(1, "busy", index),
            SIZE,
            knots=0,
            distortion_k1=0.0,
            rolling_shutter_px=0.0,
            interlaced=False,
            markers=3,
            distractors=("diver", "hose", "bubbles"),
        )
        assert mask.any()
        near = np.zeros(mask.shape, bool)
        for line in meta["lines"]:
            near |= _distance_to_polyline(line["points"], mask.shape) <= max(line["width_px"], 1) / 2 + 1.0
        assert not (mask.astype(bool) & ~near).any()
        for marker in meta["markers"]:
            x, y = min(int(round(marker["x"])), SIZE[0] - 1), min(int(round(marker["y"])), SIZE[1] - 1)
            assert mask[y, x] == 0
            checked += 1
    assert checked >= 20


def test_every_scene_and_odd_sizes_render():
    for i, scene in enumerate(SCENES):
        image, mask, meta = render_frame("broad", frame_rng(2, scene, i), (97, 61), scene=scene)
        assert image.shape == (61, 97, 3) and mask.shape == (61, 97) and meta["look"]["scene"] == scene


def test_polyline_band_hand_worked():
    ys, xs, across, along = polyline_band(np.array([[0, 0], [10, 0]], np.float32), 3.0, (12, 14))
    at = {(int(y), int(x)): (a, s) for y, x, a, s in zip(ys, xs, across, along)}
    assert abs(at[(3, 5)][0]) == pytest.approx(3.0) and at[(3, 5)][1] == pytest.approx(5.0)
    assert at[(0, 7)] == (pytest.approx(0.0), pytest.approx(7.0))
    assert (4, 5) not in at  # 4 px away: outside the 3 px band
    # past the end the distance is to the end point: (2, 12) is hypot(2, 2) from (10, 0)
    assert abs(at[(2, 12)][0]) == pytest.approx(np.hypot(2, 2), abs=1e-5) and at[(2, 12)][1] == pytest.approx(10.0)


def test_bad_look_factors_are_user_errors():
    with pytest.raises(ClvitError, match="unknown look factors"):
        render_frame("broad", np.random.default_rng(0), SIZE, line_thickness=3)
    with pytest.raises(ClvitError, match="broad space only"):
        render_frame("mexico", np.random.default_rng(0), SIZE, line_colour="white")


def test_cli_renders_broad(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "d"), "--sites", "broad", "--per-site", "2", "--size", "64x48", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["counts"] == {"broad": 2}
    assert len(list((tmp_path / "d/broad/masks").glob("*.png"))) == 2


def test_seen_truth_keeps_a_bright_rope_and_drops_a_rope_lost_in_dark_water():
    """truth "seen": the same image as the rope truth (the same draws), a mask inside the rope's,
    nearly all of a bright white rope kept and most of a thin black rope in tannic water dropped."""
    bright = dict(PLAIN, line_colour="white", line_width_px=3.0)
    dark = dict(PLAIN, line_colour="black", line_width_px=0.5, water="tannic", exposure=0.5)
    for look, kept in ((bright, lambda share: share > 0.9), (dark, lambda share: share < 0.5)):
        image, rope, meta = render_frame("broad", frame_rng(0, "plain", 5), SIZE, **look)
        seen_image, seen, seen_meta = render_frame("broad", frame_rng(0, "plain", 5), SIZE, truth="seen", **look)
        assert np.array_equal(image, seen_image) and "truth" not in meta
        assert seen.dtype == np.uint8 and not (seen & (1 - rope)).any()
        assert seen_meta["truth"] == "seen" and seen_meta["seen_share"] == pytest.approx(seen.sum() / rope.sum(), 1e-2)
        assert kept(seen.sum() / rope.sum()), seen_meta["seen_share"]
        # the seen render's own two renders give the line contrast that line_contrast renders afresh
        assert seen_meta["line_contrast"] == line_contrast("broad", frame_rng(0, "plain", 5), SIZE, **look)
    with pytest.raises(ClvitError, match="truth 'all'"):
        render_frame("broad", frame_rng(0, "plain", 5), SIZE, truth="all")


def test_seen_mask_drops_runs_shorter_than_its_window():
    """A 1 px rope, 300 px long at 320 wide (window 7 px, so a pixel is seen when at least 2 of
    the 7 in its window are bright: 40 j / 7 >= 9): a bright run of 40 px is seen 2 px beyond
    each end (44 px); a bright run of 2 px gives 6 seen pixels, a run shorter than the window,
    dropped; the dark rest is dropped."""
    from clvit.data.synth.frame import seen_mask

    mask = np.zeros((20, 320), np.uint8)
    mask[10, 10:310] = 1
    difference = np.zeros((20, 320), np.float32)
    difference[10, 50:90] = 40.0
    difference[10, 200:202] = 40.0
    seen = seen_mask(mask, difference, 1.0)
    assert seen[10, 48:92].all() and not seen[10, :47].any() and not seen[10, 93:].any()
    assert int(seen.sum()) == 44


def test_seen_truth_dataset_writes_ropes_and_a_rope_rerun_removes_them(tmp_path):
    assert (
        main(["synth", str(tmp_path), "--sites", "broad", "--per-site", "3", "--size", "96x64", "--truth", "seen"]) == 0
    )
    site = tmp_path / "broad"
    records = [json.loads(line) for line in (site / "lines.jsonl").read_text().splitlines()]
    for r in records:
        seen = cv2.imread(str(site / r["mask"]), cv2.IMREAD_GRAYSCALE) > 0
        rope = cv2.imread(str(site / "ropes" / f"{r['name']}.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert r["truth"] == "seen" and r["rope"] == f"ropes/{r['name']}.png" and not (seen & ~rope).any()
    assert main(["synth", str(tmp_path), "--sites", "broad", "--per-site", "3", "--size", "96x64"]) == 0
    assert not (site / "ropes").exists()  # no stale rope beside a mask of the whole rope


def test_seen_mask_keeps_an_interlaced_rope():
    """An interlaced frame shifts its odd rows (one field) 3 px: a slanted 1 px rope then has no
    two pixels that touch (even rows at x = y + 10, odd rows at x = y + 7), yet all of it is
    bright and 200 px long, so a person sees all of it - and 8-connected runs saw none of it.
    A run steps over a gap of 2 px, not 3: two bright 5 px dashes (the run must be 7 px, the
    window at 320 wide) are one seen run 2 px apart and two dropped ones 3 px apart."""
    from clvit.data.synth.frame import seen_mask

    mask = np.zeros((200, 320), np.uint8)
    rows = np.arange(200)
    mask[rows, rows + 10 - 3 * (rows % 2)] = 1
    assert int(seen_mask(mask, 30.0 * mask.astype(np.float32), 1.0).sum()) == 200
    for gap, seen_px in ((2, 10), (3, 0)):
        dashes = np.zeros((20, 320), np.uint8)
        dashes[10, 100:105] = dashes[10, 105 + gap : 110 + gap] = 1
        # (length_share 0: the dashes are far shorter than a frame's noticeable stretch)
        assert int(seen_mask(dashes, 30.0 * dashes.astype(np.float32), 1.0, length_share=0.0).sum()) == seen_px, gap


@pytest.mark.parametrize("bright_px, seen_px", [(30, 0), (34, 38)])
def test_a_frame_whose_seen_rope_is_too_short_to_notice_shows_none(bright_px, seen_px):
    """At 320 wide a frame must show 11 % of its width, 35.2 px, of rope (the whole-frame raters'
    half point): a bright 1 px stretch is seen 2 px beyond each end (see above), so 30 bright
    px give 34 seen, too few, and 34 give 38, kept whole."""
    from clvit.data.synth.frame import seen_mask

    mask = np.zeros((20, 320), np.uint8)
    mask[10, 10:310] = 1
    difference = np.zeros((20, 320), np.float32)
    difference[10, 100 : 100 + bright_px] = 40.0
    assert int(seen_mask(mask, difference, 1.0).sum()) == seen_px


def test_seen_truth_needs_the_rope_at_the_sensor_not_only_after_compression(monkeypatch):
    """A faint rope in a dark, heavily compressed frame shifts whole compression blocks: the
    stored frame then differs from the frame without the rope by more than the rope itself
    differed at the sensor. A bright 20-level difference after compression over a 2-level one
    before it is no rope anyone can trace: nothing seen; 20 levels at both is all seen."""
    from clvit.data.synth import frame

    rope = np.zeros((40, 320), np.uint8)
    rope[20, 10:310] = 1
    for sensed_levels, seen_px in ((2.0, 0), (20.0, 300)):
        shown, sensed = 20.0 * rope.astype(np.float32), sensed_levels * rope.astype(np.float32)
        image = np.zeros((40, 320, 3), np.uint8)
        made = frame.Twin(b"", image, rope, {"width_px": 1.0}, shown, sensed, image)
        monkeypatch.setattr(frame, "render_twin", lambda *args, made=made: made)
        assert int(frame.render_seen("broad", None, (320, 40))[3].sum()) == seen_px, sensed_levels


def test_the_sensor_difference_is_the_stored_one_without_compression():
    """`render_twin`'s two differences: the same where the frame is stored losslessly
    enough (JPEG quality 100, no video pass), far apart under a video codec's coarse blocks."""
    from clvit.data.synth.frame import render_twin

    gap = {}
    for quality, blocks in ((100, False), (10, True)):
        look = dict(PLAIN, line_colour="white", line_width_px=3.0, jpeg_quality=quality, video_blocks=blocks)
        twin = render_twin("broad", frame_rng(0, "plain", 5), SIZE, fixed=look)
        rope, shown, sensed = twin.rope, twin.shown, twin.sensed
        on = rope > 0
        assert np.median(sensed[on]) > 40  # a bright rope at the sensor
        gap[quality] = float(np.mean(np.abs(shown - sensed)[on]))
    assert gap[100] < 3 < 10 < gap[10], gap
