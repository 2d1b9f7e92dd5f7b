"""Patch label rules against a brute-force reference, per-object stats, patch geometry."""

import numpy as np
import pytest

from sgprep.products.patches import frame_stats, patch_index


def brute(ids, rows, cols, rule, th=0.2):
    h, w = ids.shape
    rb = [round(r * h / rows) for r in range(rows + 1)]
    cb = [round(c * w / cols) for c in range(cols + 1)]
    out = np.zeros((rows, cols), int)
    cov = np.zeros((rows, cols))
    for r in range(rows):
        for c in range(cols):
            p = ids[rb[r]:rb[r + 1], cb[c]:cb[c + 1]]
            u, n = np.unique(p, return_counts=True)  # ascending ids
            if rule == "sgprep":
                n = np.where(u == 0, -1, n)
            k = int(np.argmax(n))  # first maximum: smallest id
            if n[k] > th * p.size:
                out[r, c], cov[r, c] = u[k], n[k] / p.size
            else:
                cov[r, c] = (p == 0).mean()
    return out, cov


@pytest.mark.parametrize("rule", ["vlsg", "sgprep"])
@pytest.mark.parametrize("seed", range(6))
def test_rules_match_brute_force_with_ties_and_large_ids(rule, seed):
    rng = np.random.default_rng(seed)
    h, w, rows, cols = [(54, 96, 9, 16), (48, 64, 4, 5), (30, 31, 3, 7)][seed % 3]
    palette = np.array([0, 3, 7, 256, 300, 4000, 65535])[: 3 + seed % 5]
    ids = palette[rng.integers(0, len(palette), (h // 3, w // 3))].repeat(3, 0).repeat(3, 1)
    ids = np.pad(ids, ((0, h - ids.shape[0]), (0, w - ids.shape[1])))
    if seed % 2:  # exact ties: half/half patches
        ids[: h // 2, :] = palette[1]
        ids[h // 2:, :] = palette[-1]
    ids = ids.astype(np.uint16)
    st = frame_stats(ids, rows, cols, rule)
    want, cov = brute(ids, rows, cols, rule)
    np.testing.assert_array_equal(st.labels.reshape(rows, cols), want)
    np.testing.assert_allclose(st.coverage.reshape(rows, cols), cov, rtol=1e-6)


def test_tie_goes_to_the_smallest_id_and_background_wins_in_vlsg():
    ids = np.zeros((10, 10), np.uint16)
    ids[:, 5:] = 9  # 50 % background, 50 % object 9
    assert frame_stats(ids, 1, 1, "vlsg").labels.tolist() == [0]
    assert frame_stats(ids, 1, 1, "sgprep").labels.tolist() == [9]
    ids[:, :5] = 4  # 4 vs 9 tie → 4
    assert frame_stats(ids, 1, 1, "vlsg").labels.tolist() == [4]


def test_threshold_is_strict():
    ids = np.zeros((10, 10), np.uint16)
    ids[:2, :] = 5  # exactly 20 %
    assert frame_stats(ids, 1, 1, "sgprep").labels.tolist() == [0]
    ids[2, 0] = 5
    assert frame_stats(ids, 1, 1, "sgprep").labels.tolist() == [5]


def test_patch_index_makes_60px_patches_on_960x540():
    p = patch_index(540, 960, 9, 16)
    assert (np.bincount(p.ravel()) == 3600).all()
    assert p[0, 59] == 0 and p[0, 60] == 1 and p[60, 0] == 16 and p[539, 959] == 143


def test_object_stats():
    ids = np.zeros((20, 30), np.uint16)
    ids[2:5, 3:9] = 7
    ids[10, 29] = 300
    st = frame_stats(ids, 2, 3)
    assert st.object_ids.tolist() == [7, 300]
    assert st.pixels.tolist() == [18, 1]
    assert st.boxes.tolist() == [[3, 2, 9, 5], [29, 10, 30, 11]]


def test_a_label_map_gives_the_stats_of_its_id_map():
    # what the projector passes (labels into a sorted id table) must equal the stats of the ids themselves
    rng = np.random.default_rng(5)
    ids_table = np.array([0, 3, 7, 300, 65535], np.uint16)
    labels = rng.integers(0, len(ids_table), (30, 31)).repeat(2, 0).astype(np.int32)
    labels[:, :5] = 2  # a tall strip of one object
    a = frame_stats(ids_table[labels], 3, 7, "sgprep")
    b = frame_stats(labels, 3, 7, "sgprep", values=ids_table)
    for key in ("labels", "coverage", "object_ids", "pixels", "boxes"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert b.object_ids.tolist() == [3, 7, 300, 65535]
