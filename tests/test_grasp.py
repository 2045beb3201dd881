"""Grasp rectangles, training maps, decoding and the Jacquard index."""

import types

import numpy as np
import pytest

from groundgrasp.grasp import (
    GraspRectangle,
    angle_difference,
    decode_grasps,
    jacquard_hit,
    rectangle_corners,
    rectangle_iou,
    rectangles_from_corners,
    render_grasp_maps,
)
from groundgrasp.metrics import JacquardIndex


def test_corners_round_trip_and_release_convention():
    rng = np.random.default_rng(0)
    rects = np.stack([rng.uniform(50, 600, 40), rng.uniform(50, 400, 40), rng.uniform(-89.9, 90, 40),
                      rng.uniform(5, 120, 40), rng.uniform(5, 40, 40)], axis=1)
    back = rectangles_from_corners(rectangle_corners(rects))
    np.testing.assert_allclose(back, rects, atol=1e-9)
    # a horizontal grasp: p1 -> p4 along +x is angle 0, width 40, height 10
    corners = np.array([[[80, 95], [80, 105], [120, 105], [120, 95]]], float)
    np.testing.assert_allclose(rectangles_from_corners(corners)[0], [100, 100, 0, 40, 10])
    # p1 -> p4 pointing up-right on screen (y down) is counter-clockwise: +45
    g = GraspRectangle.from_corners([[0, 0], [0, 0], [10, -10], [10, -10]])
    assert g.angle == pytest.approx(45)
    # the same rectangle listed from the opposite corner folds to the same angle
    flipped = rectangles_from_corners(rectangle_corners(rects)[:, [2, 3, 0, 1]])
    np.testing.assert_allclose(flipped[:, 2], rects[:, 2], atol=1e-9)


def test_angle_difference_is_modulo_180():
    assert angle_difference(89, -89) == pytest.approx(2)
    assert angle_difference(20, -20) == pytest.approx(40)
    assert angle_difference(90, -90) == pytest.approx(0)
    assert angle_difference(0, 90) == pytest.approx(90)


def test_rectangle_iou_exact():
    a = np.array([100, 100, 0, 40, 20.0])
    assert rectangle_iou(a, a) == pytest.approx(1)
    shifted = np.array([110, 100, 0, 40, 20.0])  # overlap 30x20 of union 50x20
    assert rectangle_iou(a, shifted) == pytest.approx(30 / 50)
    turned = np.array([100, 100, 90, 40, 20.0])  # a cross: 20x20 in common
    assert rectangle_iou(a, turned) == pytest.approx(400 / (800 + 800 - 400))


def test_jacquard_hand_made_cases():
    gt = np.array([[300, 200, 20, 50, 20]], float)
    same_place = lambda angle: np.array([[300, 200, angle, 50, 20]], float)  # noqa: E731
    assert jacquard_hit(same_place(20), gt)
    assert jacquard_hit(same_place(45), gt)  # 25° off, IoU still high
    assert not jacquard_hit(same_place(-20), gt)  # 40° apart ...
    assert jacquard_hit(same_place(-20), gt, rules="release")  # ... which the release accepts
    near_90 = np.array([[300, 200, 89, 50, 20]], float)
    assert jacquard_hit(np.array([[300, 200, -88, 50, 20]], float), near_90)  # 3° apart across ±90
    # the release's |θp + θg| escape also accepts this pair (for the wrong reason: it is the rule
    # that lets +20/-20 through)
    assert jacquard_hit(np.array([[300, 200, -88, 50, 20]], float), near_90, rules="release")
    assert not jacquard_hit(np.array([[300, 200, -40, 50, 20]], float), near_90)  # 51° apart
    far = np.array([[500, 400, 20, 50, 20]], float)
    assert not jacquard_hit(far, gt)
    # the release's grid drops everything at x >= 480: a perfect grasp there scores 0
    right = np.array([[560, 200, 0, 50, 20]], float)
    assert jacquard_hit(right, right) and not jacquard_hit(right, right, rules="release")


def test_jacquard_metric_j1_and_any():
    m = JacquardIndex(any_of=5)
    gt = np.array([[300, 200, 0, 50, 20]], float)
    wrong = [400, 100, 0, 50, 20]
    m.update([np.array([gt[0]]), np.array([wrong, gt[0]]), np.zeros((0, 5))], [gt, gt, gt])
    r = m.compute()
    assert r["J@1"].item() == pytest.approx(1 / 3)
    assert r["J@Any"].item() == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="rules"):
        JacquardIndex(rules="loose")


def test_rendered_maps_decode_to_the_ground_truth():
    rects = np.array([[200, 150, 30, 60, 20], [420, 300, -75, 40, 25], [100, 380, 89, 50, 20]], float)
    maps = render_grasp_maps(rects, 480, 640)
    assert maps.shape == (4, 480, 640) and maps.dtype == np.float32
    assert maps[2, 0, 0] == 1 and maps[1, 0, 0] == 0  # background angle: cos 1, sin 0
    assert 0.9 < maps[0, 150, 200] <= 1 and maps[0, 0, 0] == 0
    grasps = decode_grasps(*maps, top_n=5)
    assert len(grasps) == 3
    for r in rects:
        best = min(grasps, key=lambda g: np.hypot(g.x - r[0], g.y - r[1]))
        assert np.hypot(best.x - r[0], best.y - r[1]) <= 1.5
        assert angle_difference(best.angle, r[2]) < 1.0
        assert best.width == pytest.approx(r[3], rel=0.1)
        assert best.height == 20
    m = JacquardIndex()
    for r in rects:  # each object's map alone decodes to a J@1 hit on that object
        m.update([decode_grasps(*render_grasp_maps(r[None], 480, 640), top_n=5)], [r[None]])
    assert m.compute()["J@1"].item() == 1.0


def test_empty_maps_decode_to_nothing():
    maps = render_grasp_maps(np.zeros((0, 5)), 60, 80)
    assert decode_grasps(*maps) == []


def test_release_raster_matches_scikit_image():
    """The release rasterises with skimage.draw.polygon; ours reproduces it pixel for pixel
    (run where scikit-image is installed; it is not a dependency)."""
    draw = pytest.importorskip("skimage.draw")
    from groundgrasp.grasp import _release_box, _release_raster

    rng = np.random.default_rng(0)
    for _ in range(300):
        box = _release_box(rng.uniform(-20, 660), rng.uniform(-20, 500), rng.uniform(1, 150), rng.uniform(1, 40),
                           rng.choice([rng.uniform(-90, 90), 0.0, 90.0, 45.0]))
        rr, cc = draw.polygon(box[:, 0], box[:, 1], (480, 640))
        keep = (rr < 640) & (cc < 480)
        assert {(int(a), int(b)) for a, b in zip(rr[keep], cc[keep])} == {tuple(p) for p in _release_raster(box).tolist()}


def test_find_peaks_equals_a_maximum_filter_reference():
    """The dilation-based peak test gives scipy's maximum_filter(mode="nearest") result exactly,
    plateaus and borders included."""
    from scipy import ndimage

    from groundgrasp.grasp import find_peaks

    rng = np.random.default_rng(3)
    for trial in range(40):
        h, w = (int(v) for v in rng.integers(8, 70, 2))
        q = rng.random((h, w)).astype(np.float32)
        if trial % 2:
            q = np.round(q * 4) / 4  # plateaus: equal neighbours are all "maxima"
        for min_distance in (0, 1, 2, 3):
            size = 2 * min_distance + 1
            ref = (q == ndimage.maximum_filter(q.astype(np.float64), size=size, mode="nearest")) & (q > 0.4)
            if min_distance:
                ref[:min_distance], ref[-min_distance:] = False, False
                ref[:, :min_distance], ref[:, -min_distance:] = False, False
            got = find_peaks(q, top_n=h * w, min_distance=min_distance)
            assert {tuple(p) for p in got} <= {tuple(p) for p in np.argwhere(ref)}
            if min_distance == 0:  # no spacing rule: every reference peak is kept
                assert len(got) == ref.sum()


@pytest.mark.parametrize("hw", [(480, 640), (300, 500), (640, 480)])
def test_decoding_letterboxed_maps_equals_decoding_the_warped_back_maps(hw):
    import torch

    from groundgrasp.data.letterbox import letterbox_matrix, unletterbox_maps
    from groundgrasp.grasp import decode_grasps_letterboxed

    h, w = hw
    _, inverse = letterbox_matrix(h, w, 416)
    rng = np.random.default_rng(0)
    rects = np.stack([rng.uniform(60, 356, 6), rng.uniform(60, 356, 6), rng.uniform(-89, 90, 6),
                      rng.uniform(20, 80, 6), np.full(6, 20.0)], axis=1)
    maps = render_grasp_maps(rects, 416, 416)
    maps[0] += rng.random((416, 416)).astype(np.float32) * 0.05  # ties broken, spurious peaks
    full = unletterbox_maps(torch.from_numpy(maps)[None], torch.from_numpy(inverse)[None], [hw])[0]
    gate = (rng.random((h, w)) > 0.3).astype(np.float32)
    for factor in (None, gate):
        ref = decode_grasps(full[0] * (1 if factor is None else factor), *full[1:], top_n=5)
        got = decode_grasps_letterboxed(maps, inverse, hw, top_n=5, quality_factor=factor)
        assert len(ref) == len(got) == 5
        for a, b in zip(ref, got):
            assert (a.x, a.y, a.height) == (b.x, b.y, b.height)  # the same peaks
            assert a.score == pytest.approx(b.score, abs=1e-6)
            assert angle_difference(a.angle, b.angle) < 0.01 and abs(a.width - b.width) < 0.01


def _two_object_scene():
    """Letterboxed (4, 64, 64) grasp maps with a better grasp on object A (left) than on B (right);
    the mask logits say B is the referred object; the ground truth says A."""
    import torch

    from groundgrasp.data.letterbox import letterbox_matrix

    _, inverse = letterbox_matrix(64, 64, 64)
    rects = np.array([[16.0, 32.0, 0.0, 20.0, 10.0], [48.0, 32.0, 45.0, 20.0, 10.0]])
    maps = render_grasp_maps(rects, 64, 64)
    maps[0, :, 32:] *= 0.8  # B's grasp is the weaker one
    logits = torch.full((1, 1, 64, 64), -6.0)
    logits[..., 36:60] = 6.0  # the model grounds B
    gt = np.zeros((64, 64), np.uint8)
    gt[:, 4:28] = 1
    out = types.SimpleNamespace(logits=logits, grasp=torch.from_numpy(maps)[None])
    batch = {"inverse_affine": torch.from_numpy(inverse)[None].float(), "orig_mask": [torch.from_numpy(gt)]}
    return batch, out


@pytest.mark.parametrize("options, x", [((), 16.0), (("grasps_on_predicted_mask",), 48.0), (("grasps_within_gt_mask",), 16.0),
                                        (("grasps_on_predicted_mask", "grasps_within_gt_mask"), 16.0)])  # the diagnostic wins
def test_the_top_grasp_follows_the_mask_the_decoding_is_asked_to_weigh(options, x):
    from groundgrasp.training.module import GroundingTask

    batch, out = _two_object_scene()
    task = types.SimpleNamespace(metrics_cfg=dict.fromkeys(options, True),
                                 decode_cfg={"threshold": 0.4, "min_distance": 2, "grasp_height": 20.0})
    (grasps,) = GroundingTask.predicted_grasps(task, batch, out, top_n=1)
    assert len(grasps) == 1 and grasps[0].x == pytest.approx(x, abs=1.0)
    if options == ("grasps_on_predicted_mask",):
        assert abs(angle_difference(grasps[0].angle, 45.0)) < 5  # B's own grasp, not A's read at B
