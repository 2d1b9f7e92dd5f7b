"""Top-K view selection and multi-level crop boxes on hand-made cases."""

import numpy as np

from sgprep.geometry.camera import upright_boxes
from sgprep.products.views import crop_boxes, top_k


def test_top_k_orders_by_pixels_then_frame_and_filters():
    obj = np.array([5, 5, 5, 5, 8, 8])
    frame = np.array([3, 1, 2, 4, 0, 1])
    px = np.array([50, 80, 80, 2, 10, 10])
    vis = np.array([1.0, 0.5, 0.9, 1.0, 0.05, 0.5])
    best = top_k(obj, frame, px, vis, k=3)
    assert frame[best[5]].tolist() == [1, 2, 3]  # 80 (frame 1) ties 80 (frame 2): earlier frame first
    assert frame[best[8]].tolist() == [0, 1]
    best = top_k(obj, frame, px, vis, k=10, min_pixels=5, min_visibility=0.1)
    assert frame[best[5]].tolist() == [1, 2, 3] and frame[best[8]].tolist() == [1]
    assert top_k(obj, frame, px, vis, k=2, min_pixels=1000) == {}


def test_crop_levels_expand_by_int_fraction_and_clamp():
    boxes = crop_boxes(np.array([100, 50, 200, 90]), 960, 540, levels=3, expansion=0.2)
    # w = 100 → 20 px per level; h = 40 → 8 px per level
    assert boxes.tolist() == [[100, 50, 200, 90], [80, 42, 220, 98], [60, 34, 240, 106]]
    edge = crop_boxes(np.array([0, 500, 50, 540]), 960, 540)
    assert edge.tolist() == [[0, 500, 50, 540], [0, 492, 60, 540], [0, 484, 70, 540]]


def test_upright_boxes_match_rotating_the_mask():
    h, w = 54, 96
    mask = np.zeros((h, w), bool)
    mask[10:20, 30:71] = True
    up = np.rot90(mask, -1)  # 90° clockwise, as Frame.upright()
    ys, xs = np.nonzero(up)
    assert upright_boxes(np.array([30, 10, 71, 20]), h).tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    # expanding then rotating = rotating then expanding (upright w, h are raw h, w)
    raw = crop_boxes(np.array([30, 10, 71, 20]), w, h)
    direct = crop_boxes(upright_boxes(np.array([30, 10, 71, 20]), h), h, w)
    assert (upright_boxes(raw, h) == direct).all()
