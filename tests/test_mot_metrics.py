"""Tracking metrics through py-motmetrics: hand-counted figures, and NumPy 2 compatibility."""

from __future__ import annotations

import numpy as np
import pytest

from fedvru.perception.mot import clear_mot


def frame(*rows: tuple[float, int]) -> np.ndarray:
    """10 × 10 boxes at x = ``x`` (y = 0) carrying ``id``."""
    return np.array([[x, 0.0, x + 10.0, 10.0, float(track_id)] for x, track_id in rows]).reshape(-1, 5)


def test_switches_misses_false_positives_and_identity_scores() -> None:
    gt = {f: frame((0, 1)) for f in range(1, 6)}
    hyp = {
        1: frame((0, 7)),
        2: frame((1, 7), (0, 8)),  # the old pair is kept although 8 fits better
        3: frame((0, 8)),  # switch to 8
        4: frame((50, 8)),  # miss and false positive
        6: frame((0, 9)),  # false positive in a frame without ground truth
    }
    metrics = clear_mot(gt, hyp)
    assert (metrics.idsw, metrics.fp, metrics.fn, metrics.num_gt) == (1, 3, 2, 5)
    assert metrics.mota == pytest.approx(1.0 - 6 / 5)
    assert metrics.motp == pytest.approx((1.0 + 9 / 11 + 1.0) / 3)
    assert metrics.precision == pytest.approx(3 / 6)  # 3 matches of 6 hypotheses
    assert metrics.recall == pytest.approx(3 / 5)
    # Object 1 is best assigned to 7 (or 8): 2 frames together. IDTP 2, IDFP 6 - 2, IDFN 5 - 2.
    assert metrics.idf1 == pytest.approx(2 * 2 / (2 * 2 + 4 + 3))


def test_iou_threshold_decides_what_may_match() -> None:
    gt = {1: frame((0, 1))}
    hyp = {1: frame((4, 1))}  # IoU 6/14 = 0.43
    assert (clear_mot(gt, hyp).fp, clear_mot(gt, hyp).fn) == (1, 1)
    loose = clear_mot(gt, hyp, iou_threshold=0.4)
    assert (loose.fp, loose.fn, loose.mota, loose.idf1) == (0, 0, 1.0, 1.0)
    assert loose.motp == pytest.approx(6 / 14)


def test_perfect_tracking_with_empty_frames() -> None:
    gt = {1: frame((0, 1), (30, 2)), 2: np.empty((0, 5)), 3: frame((2, 1), (32, 2))}
    hyp = {1: frame((0, 5), (30, 6)), 3: frame((2, 5), (32, 6))}
    metrics = clear_mot(gt, hyp)
    assert (metrics.mota, metrics.idf1, metrics.idsw, metrics.precision, metrics.recall) == (1.0, 1.0, 0, 1.0, 1.0)


def test_runs_on_the_installed_numpy_without_a_global_shim() -> None:
    """py-motmetrics 1.4.0's one ``np.asfarray`` call is in code fedvru does not use."""
    clear_mot({1: frame((0, 1))}, {1: frame((0, 1))})
    assert int(np.__version__.split(".")[0]) < 2 or not hasattr(np, "asfarray")
