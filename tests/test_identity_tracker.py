"""The ocbyte tracker (ByteTrack + OC-SORT rules): each rule checked on a case where it decides."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import datasets_root

from fedvru.perception.mot import clear_mot, read_mot_detections, read_mot_tracks, track_sequence, tracks_by_frame
from fedvru.perception.ocbyte import OcByteConfig, OcByteTracker
from fedvru.perception.sort import BoxKalmanBank, SortConfig, SortTracker
from fedvru.perception import cli as perception_cli
from fedvru.perception import mot
from fedvru.perception.tracking import TRACKER_KINDS, TrackerConfig, configure_tracker, make_tracker, tracker_from_args

EMPTY = np.empty((0, 5))


def walker(frame: int, speed_px: float = 5.0, score: float = 0.9, size_px: float = 100.0) -> list[float]:
    """A box moving right at ``speed_px`` per frame."""
    x = 10.0 + speed_px * frame
    return [x, 50.0, x + size_px, 50.0 + size_px, score]


def ids_by_frame(tracker: OcByteTracker | SortTracker, frames: list[list[list[float]]]) -> list[list[int]]:
    return [tracker.step(np.array(rows).reshape(-1, 5)).track_ids.tolist() for rows in frames]


@pytest.mark.parametrize("gap", [2, 5])
def test_identity_survives_an_occlusion_that_sort_splits(gap: int) -> None:
    frames = [[walker(f)] if not 10 <= f < 10 + gap else [] for f in range(25)]
    ours = ids_by_frame(OcByteTracker(), frames)
    sort = ids_by_frame(SortTracker(SortConfig(max_age=1)), frames)
    assert {i for ids in ours for i in ids} == {1}
    assert ours[10 + gap] == [1]  # reported again in the first frame it is seen
    assert len({i for ids in sort for i in ids}) == 2


def test_low_score_detection_continues_a_track_but_starts_none() -> None:
    tracker = OcByteTracker()
    for f in range(6):
        tracker.step(np.array([walker(f)]))
    stray = [600.0, 50.0, 650.0, 150.0, 0.3]  # low score, far from any track
    uncertain = [300.0, 400.0, 350.0, 500.0, 0.55]  # high, but below new_track_score
    for f in range(6, 12):
        result = tracker.step(np.array([stray, uncertain, walker(f, score=0.3)]))
        assert result.track_ids.tolist() == [1]
        assert result.detection_indices.tolist() == [2]
    assert len(tracker.tracks) == 1  # neither the stray nor the uncertain one became a track
    # The same detections without a track to continue give nothing, however long they last.
    fresh = OcByteTracker()
    assert all(len(fresh.step(np.array([stray, uncertain])).track_ids) == 0 for _ in range(10))
    assert len(fresh.tracks) == 0


def test_low_score_stage_needs_a_track_tracked_in_the_previous_frame() -> None:
    tracker = OcByteTracker()
    for f in range(6):
        tracker.step(np.array([walker(f)]))
    tracker.step(EMPTY)  # missed once: lost, so only a high detection may take it back
    assert len(tracker.step(np.array([walker(7, score=0.3)])).track_ids) == 0
    assert tracker.step(np.array([walker(8)])).track_ids.tolist() == [1]


def test_reupdate_replays_the_filter_along_the_virtual_path() -> None:
    """ORU: after frames 6-8 are missed, matching frame 9 leaves the filter exactly as if the walker had
    been observed at the linear interpolation between its frame-5 and frame-9 boxes."""
    seen = [walker(f) for f in range(6)]
    back = np.array(walker(9, size_px=100.0))
    back[[0, 2]] += 12.0  # it sped up while hidden
    tracker = OcByteTracker()
    for box in seen:
        tracker.step(np.array([box]))
    for _ in range(3):
        tracker.step(EMPTY)
    assert tracker.step(back[None]).track_ids.tolist() == [1]

    replayed, plain = BoxKalmanBank(), BoxKalmanBank()
    for bank in (replayed, plain):
        bank.add(np.array(seen[:1])[:, :4])
        for box in seen[1:]:
            bank.predict()
            bank.update(np.array([0]), np.array([box[:4]]))
    last = np.array(seen[-1][:4])
    for step in range(1, 5):
        replayed.predict()
        replayed.update(np.array([0]), (last + (back[:4] - last) * step / 4)[None])
        plain.predict()
    plain.update(np.array([0]), back[None, :4])
    np.testing.assert_allclose(tracker.filters.x[0], replayed.x[0], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(tracker.filters.P[0], replayed.P[0], rtol=1e-12, atol=1e-9)
    # A plain update after coasting trusts the new box alone; the replay has been "observed" all along.
    assert tracker.filters.P[0, 0, 0] < 0.8 * plain.P[0, 0, 0]
    assert not np.allclose(tracker.filters.x[0], plain.x[0], rtol=0.0, atol=1e-3)


def test_momentum_penalises_a_match_against_the_observed_direction() -> None:
    """OCM: of two detections near the prediction, the one behind the track's observations fits a
    little better by IoU but is not taken: the one ahead continues the direction of motion."""
    ahead = walker(12)
    ahead[0] += 23.0
    ahead[2] += 23.0
    behind = walker(12)
    behind[0] -= 20.0
    behind[2] -= 20.0
    frames = [[walker(f)] for f in range(12)] + [[behind, ahead]]
    taken = {}
    for weight in (0.0, OcByteConfig().momentum_weight):
        tracker = OcByteTracker(OcByteConfig(momentum_weight=weight))
        for rows in frames:
            result = tracker.step(np.array(rows))
        taken[weight] = result.detection_indices[result.track_ids == 1].tolist()
    assert taken == {0.0: [0], OcByteConfig().momentum_weight: [1]}


def test_recovery_matches_the_last_observation_when_the_prediction_has_drifted() -> None:
    """OCR: a walker that stops dead during an occlusion is far from its coasted prediction but
    still overlaps its last observation."""
    frames = [[walker(f, speed_px=12.0, size_px=40.0)] for f in range(16)]
    stopped = walker(15, speed_px=12.0, size_px=40.0)
    stopped[0] += 4.0
    stopped[2] += 4.0
    frames += [[]] * 5 + [[stopped]]
    tracker = OcByteTracker()
    results = [tracker.step(np.array(rows).reshape(-1, 5)) for rows in frames]
    assert results[-1].track_ids.tolist() == [1]
    no_recovery = OcByteTracker(OcByteConfig(recovery_iou=1.0))  # the last observation is 4 px off
    results = [no_recovery.step(np.array(rows).reshape(-1, 5)) for rows in frames]
    assert results[-1].track_ids.tolist() != [1]


def test_new_tracks_wait_for_min_hits_and_ids_count_confirmed_tracks() -> None:
    tracker = OcByteTracker()
    frames = [[walker(f)] for f in range(4)]
    frames[1].append([400.0, 400.0, 450.0, 500.0, 0.9])  # a one-frame false positive, born in the start-up window
    ids = ids_by_frame(tracker, frames + [[walker(4), [700.0, 0.0, 750.0, 100.0, 0.9]]] * 4)
    assert ids[:3] == [[1], [1, 2], [1]]  # start-up frames confirm at once (SORT's rule)
    assert ids[4:] == [[1], [1], [1, 3], [1, 3]]  # later, on the third frame in a row


def test_four_column_detections_count_as_confident() -> None:
    frames = [[walker(f)] for f in range(8)]
    with_scores = ids_by_frame(OcByteTracker(), frames)
    tracker = OcByteTracker()
    assert [tracker.step(np.array(rows)[:, :4]).track_ids.tolist() for rows in frames] == with_scores


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"low_score": 0.6}, "low_score <= high_score"),
        ({"high_score": 0.7}, "high_score <= new_track_score"),
        ({"low_score": -0.1}, "0 <= low_score"),
        ({"match_iou": 0.0}, "match_iou"),
        ({"low_match_iou": 1.5}, "low_match_iou"),
        ({"recovery_iou": -1.0}, "recovery_iou"),
        ({"momentum_weight": -0.2}, "momentum_weight"),
        ({"momentum_frames": 0}, "momentum_frames"),
        ({"max_age": -1}, "max_age"),
        ({"min_hits": 0}, "min_hits"),
    ],
)
def test_bad_config_raises(settings: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        OcByteConfig(**settings)


def test_tracker_config_defaults_to_ocbyte_and_asks_for_low_scores() -> None:
    assert TRACKER_KINDS == ("ocbyte", "sort")
    default = TrackerConfig()
    assert default.kind == "ocbyte" and isinstance(make_tracker(default), OcByteTracker)
    assert default.detection_score_floor == 0.1
    sort = TrackerConfig(kind="sort")
    assert isinstance(make_tracker(sort), SortTracker) and sort.detection_score_floor is None
    with pytest.raises(ValueError, match="unknown tracker 'deepsort'"):
        TrackerConfig(kind="deepsort")  # type: ignore[arg-type]


def test_configure_tracker_sets_the_kinds_own_fields() -> None:
    assert configure_tracker("sort", max_age=30).sort == SortConfig(max_age=30)
    tuned = configure_tracker("ocbyte", min_hits=2, iou_threshold=0.25)
    assert tuned.ocbyte == dataclasses.replace(OcByteConfig(), min_hits=2, match_iou=0.25)
    assert configure_tracker("ocbyte") == TrackerConfig()
    perception = TrackerConfig(kind="sort", sort=SortConfig(max_age=30))  # a base with its own defaults
    assert configure_tracker("sort", perception, min_hits=1).sort == SortConfig(max_age=30, min_hits=1)
    assert configure_tracker("ocbyte", perception).kind == "ocbyte"


@pytest.mark.parametrize("command", [["track", "--det", "d.txt", "--out", "o.txt"], ["perceive", "--det", "d.txt", "--out", "o"]])
def test_both_commands_take_the_track_management_flags_for_either_tracker(command: list[str]) -> None:
    parser = argparse.ArgumentParser()
    module = {"track": mot, "perceive": perception_cli}[command[0]]
    module.add_arguments(parser)
    args = parser.parse_args([*command[1:], "--tracker", "ocbyte", "--max-age", "7", "--iou-threshold", "0.4"])
    config = tracker_from_args(args, TrackerConfig())
    assert (config.kind, config.ocbyte.max_age, config.ocbyte.match_iou) == ("ocbyte", 7, 0.4)
    sort = tracker_from_args(parser.parse_args([*command[1:], "--tracker", "sort", "--min-hits", "5"]), TrackerConfig())
    assert (sort.kind, sort.sort.min_hits, sort.sort.max_age) == ("sort", 5, SortConfig().max_age)


def mot15_dir(sequence: str) -> Path:
    directory = datasets_root() / "mot15" / sequence
    if not (directory / "gt.txt").exists():
        pytest.skip(f"MOT15 {sequence} with gt.txt not found under {datasets_root()} (set FEDVRU_DATASETS)")
    return directory


@pytest.mark.parametrize("sequence", ["TUD-Campus", "TUD-Stadtmitte"])
def test_keeps_identities_better_than_sort_at_no_cost_in_mota(sequence: str) -> None:
    """Measured by benchmarks/tracker_accuracy.py; this guards what it reports (IDF1 +0.10 / +0.08)."""
    directory = mot15_dir(sequence)
    detections = read_mot_detections(directory / "det.txt")
    gt = read_mot_tracks(directory / "gt.txt")
    ours = clear_mot(gt, tracks_by_frame(track_sequence(detections, TrackerConfig())))
    sort = clear_mot(gt, tracks_by_frame(track_sequence(detections, TrackerConfig(kind="sort"))))
    assert ours.mota >= sort.mota
    assert ours.idf1 >= sort.idf1 + 0.075
