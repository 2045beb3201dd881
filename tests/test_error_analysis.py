"""benchmarks/etog_error_analysis.py's bookkeeping, without a model: which object a predicted mask
is charged to, and the per-kind summary built from those charges."""

from importlib import util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def analysis():
    spec = util.spec_from_file_location("etog_error_analysis", ROOT / "benchmarks/etog_error_analysis.py")
    module = util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _scene():
    """Three objects on a 10x10 image: two mugs (annotations 1, 2) and a bowl (3)."""
    masks = {k: np.zeros((10, 10), bool) for k in (1, 2, 3)}
    masks[1][0:3, 0:3] = True
    masks[2][0:3, 7:10] = True
    masks[3][7:10, 4:7] = True
    return masks, {1: 5, 2: 5, 3: 9}, {5: "mug", 9: "bowl"}


@pytest.mark.parametrize("rows, cols, expected", [
    ((0, 3), (0, 4), "target"),            # the target and a little background
    ((0, 3), (6, 10), "same_category"),    # the other mug
    ((7, 10), (4, 7), "landmark"),         # the bowl, which the sentence names
    ((5, 6), (0, 10), "nothing"),          # a stripe on no object
])
def test_a_mask_is_charged_to_the_object_it_covers_most(analysis, rows, cols, expected):
    masks, category, names = _scene()
    pred = np.zeros((10, 10), bool)
    pred[rows[0]:rows[1], cols[0]:cols[1]] = True
    assert analysis.assign(pred, 1, masks, category, names, "the mug to the left of the bowl") == expected


def test_an_object_the_sentence_does_not_name_is_another_category(analysis):
    masks, category, names = _scene()
    assert analysis.assign(masks[3], 1, masks, category, names, "the mug on the left") == "other_category"
    assert analysis.assign(np.zeros((10, 10), bool), 1, masks, category, names, "the mug") == "nothing"


def test_the_summary_counts_shares_and_the_on_target_miou(analysis):
    records = [{"kind": "absolute", "iou": 0.8, "assigned": "target"},
               {"kind": "absolute", "iou": 0.6, "assigned": "target"},
               {"kind": "relative", "iou": 0.1, "assigned": "same_category"},
               {"kind": "relative", "iou": 0.0, "assigned": "nothing"}]
    s = analysis.summarise(records)
    assert s["sentences"] == 4 and s["mIoU"] == pytest.approx(37.5) and s["Prec@0.5"] == 50.0
    assert s["share"] == {"target": 50.0, "same_category": 25.0, "landmark": 0.0, "other_category": 0.0, "nothing": 25.0}
    assert s["mIoU_where_on_target"] == pytest.approx(70.0)
    assert analysis.summarise(records[2:])["mIoU_where_on_target"] is None
