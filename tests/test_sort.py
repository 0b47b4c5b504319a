"""SORT (Bewley et al. 2016) checked against the reference implementation's MOT15 outputs and MOTA."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, datasets_root

from fedvru.common.cli import main
from fedvru.perception.mot import (
    TrackRow,
    clear_mot,
    format_mot_tracks,
    read_mot_detections,
    read_mot_tracks,
    track_sequence,
    tracks_by_frame,
    write_mot_tracks,
)
from fedvru.perception.sort import (
    BoxKalmanBank,
    SortConfig,
    SortTracker,
    boxes_to_measurements,
    iou_matrix,
    states_to_boxes,
)
from fedvru.perception.tracking import TrackerConfig

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
from reference_sort import Sort, reference_filter  # noqa: E402  (the filterpy reference, benchmarks/)
from filterpy.kalman import KalmanFilter  # noqa: E402

MOT15_SEQUENCES = [
    "ADL-Rundle-6",
    "ADL-Rundle-8",
    "ETH-Bahnhof",
    "ETH-Pedcross2",
    "ETH-Sunnyday",
    "KITTI-13",
    "KITTI-17",
    "PETS09-S2L1",
    "TUD-Campus",
    "TUD-Stadtmitte",
    "Venice-2",
]
# MOTA (%) of the reference SORT output against gt.txt at IoU >= 0.5 (datasets/README.md).
REFERENCE_MOTA = {"TUD-Campus": 62.7, "TUD-Stadtmitte": 71.7}
SORT = TrackerConfig(kind="sort")
EMPTY = np.empty((0, 5))


def mot15_dir(sequence: str) -> Path:
    directory = datasets_root() / "mot15" / sequence
    if not (directory / "det.txt").exists():
        pytest.skip(f"MOT15 sequence {sequence} not found under {datasets_root()} (set FEDVRU_DATASETS)")
    return directory


def box(x1: float, y1: float, width: float, height: float) -> list[float]:
    return [x1, y1, x1 + width, y1 + height, 1.0]


def run_frames(tracker: SortTracker, frames: list[list[list[float]]]) -> list[np.ndarray]:
    return [tracker.update(np.array(frame, dtype=float).reshape(-1, 5)) for frame in frames]


@pytest.mark.parametrize("sequence", MOT15_SEQUENCES)
def test_reproduces_reference_output(sequence: str) -> None:
    """``--tracker sort`` (through make_tracker) writes the reference's file to the byte."""
    directory = mot15_dir(sequence)
    rows = track_sequence(read_mot_detections(directory / "det.txt"), SORT)
    assert format_mot_tracks(rows) == (directory / "sort_reference.txt").read_text()


def test_filterpy_reference_reproduces_its_output() -> None:
    """The per-track filterpy SORT that benchmarks/tracking_speed.py times is the reference."""
    directory = mot15_dir("TUD-Campus")
    detections = read_mot_detections(directory / "det.txt")
    tracker = Sort()
    rows = [TrackRow(frame, int(track_id), x1, y1, x2 - x1, y2 - y1)
            for frame in range(1, max(detections) + 1)
            for x1, y1, x2, y2, track_id in tracker.update(detections.get(frame, EMPTY)).tolist()]
    assert format_mot_tracks(rows) == (directory / "sort_reference.txt").read_text()


@pytest.mark.parametrize("sequence", sorted(REFERENCE_MOTA))
def test_mota_on_ground_truth(sequence: str) -> None:
    """The published MOTA of the reference output, through py-motmetrics at IoU >= 0.5."""
    directory = mot15_dir(sequence)
    gt = read_mot_tracks(directory / "gt.txt")
    ours = clear_mot(gt, tracks_by_frame(track_sequence(read_mot_detections(directory / "det.txt"), SORT)))
    reference = clear_mot(gt, read_mot_tracks(directory / "sort_reference.txt"))
    assert round(100 * ours.mota, 1) == REFERENCE_MOTA[sequence]
    assert (ours.idsw, ours.fp, ours.fn, ours.num_gt) == (reference.idsw, reference.fp, reference.fn, reference.num_gt)
    assert 0.5 <= ours.motp <= 1.0


def test_noise_matrices_are_the_papers() -> None:
    reference = reference_filter(np.array([10.0, 20.0, 30.0, 60.0]))
    np.testing.assert_array_equal(BoxKalmanBank.MEASUREMENT_NOISE, reference.R)
    np.testing.assert_array_equal(BoxKalmanBank.INITIAL_COVARIANCE, reference.P)
    np.testing.assert_array_equal(BoxKalmanBank.PROCESS_NOISE, reference.Q)
    np.testing.assert_array_equal(np.diag(BoxKalmanBank.PROCESS_NOISE), [1.0] * 4 + [0.01, 0.01, 0.01 * 0.01])
    bank = BoxKalmanBank()
    bank.add(np.array([[10.0, 20.0, 30.0, 60.0]]))
    np.testing.assert_array_equal(bank.x[0], [20.0, 40.0, 800.0, 0.5, 0.0, 0.0, 0.0])


def test_bank_equals_one_filterpy_filter_per_track() -> None:
    """Random walkers: tracks start, are updated in random subsets, and stop, as in SORT."""
    rng = np.random.default_rng(7)
    bank = BoxKalmanBank()
    references: list[KalmanFilter] = []
    for step in range(60):
        bank.predict()
        for kf in references:
            if kf.x[2, 0] + kf.x[6, 0] <= 0.0:
                kf.x[6, 0] = 0.0
            kf.predict()
        if references:
            rows = np.flatnonzero(rng.random(len(references)) < 0.7)
            centres = bank.x[rows, :2] + rng.normal(0.0, 3.0, (len(rows), 2))
            sizes = rng.uniform(20.0, 80.0, (len(rows), 2))
            boxes = np.hstack((centres - sizes / 2, centres + sizes / 2))
            bank.update(rows, boxes)
            for row, box in zip(rows, boxes):
                references[row].update(boxes_to_measurements(box[None]).reshape(4, 1))
        if step % 7 == 0:
            new = rng.uniform(0.0, 500.0, (2, 2))
            boxes = np.hstack((new, new + rng.uniform(20.0, 80.0, (2, 2))))
            bank.add(boxes)
            references.extend(reference_filter(box) for box in boxes)
        if step % 11 == 10:
            keep = np.ones(len(references), dtype=bool)
            keep[0] = False
            bank.keep(keep)
            references = references[1:]
        assert len(bank) == len(references)
        for row, kf in enumerate(references):
            np.testing.assert_allclose(bank.x[row], kf.x[:, 0], rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(bank.P[row], kf.P, rtol=1e-12, atol=1e-9)


def test_box_and_measurement_round_trip() -> None:
    detections = np.array([[-5.5, 3.25, 40.0, 100.5], [0.0, 0.0, 1.0, 2.0]])
    np.testing.assert_allclose(states_to_boxes(boxes_to_measurements(detections)), detections, rtol=1e-12)
    assert not np.isfinite(states_to_boxes(np.array([[1.0, 1.0, -4.0, 1.0]]))).all()


def test_negative_area_velocity_is_zeroed_before_predict() -> None:
    bank = BoxKalmanBank()
    bank.add(np.array([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]]))
    bank.x[:, 6] = [-150.0, -50.0]  # the first would drive the area (100) negative
    bank.predict()
    np.testing.assert_array_equal(bank.x[:, 2], [100.0, 50.0])
    np.testing.assert_array_equal(bank.x[:, 6], [0.0, -50.0])


def test_diverged_track_is_dropped() -> None:
    tracker = SortTracker()
    tracker.update(np.array([box(0, 0, 10, 10), box(100, 0, 10, 10)]))
    tracker.filters.x[0, 3] = -1.0  # negative aspect ratio: the predicted box is NaN
    tracker.update(EMPTY)
    assert tracker.track_ids.tolist() == [2]
    assert len(tracker.filters) == 1


def test_crossing_objects_keep_their_ids() -> None:
    """Two walkers crossing in opposite directions, overlapping for several frames."""
    steps = 30
    frames = [[box(10.0 * t, 100.0, 40.0, 80.0), box(300.0 - 10.0 * t, 110.0, 40.0, 80.0)] for t in range(steps)]
    tracker = SortTracker()
    identity: dict[int, int] = {}  # track id -> walker
    for frame in frames:
        result = tracker.step(np.array(frame))
        for track_id, walker in zip(result.track_ids.tolist(), result.detection_indices.tolist()):
            assert identity.setdefault(track_id, walker) == walker
    assert sorted(identity.values()) == [0, 1]
    assert len(result.track_ids) == 2  # both still reported after the crossing
    overlaps = [iou_matrix(np.array(frame[:1]), np.array(frame[1:]))[0, 0] for frame in frames]
    assert max(overlaps) > 0.7  # they really cross


def test_min_hits_delays_reporting() -> None:
    # After the first min_hits frames a new track needs min_hits matches after its creation.
    reported = run_frames(SortTracker(), [[]] * 4 + [[box(0, 0, 10, 20)]] * 5)
    assert [len(out) for out in reported] == [0, 0, 0, 0, 0, 0, 0, 1, 1]
    # While frame_count <= min_hits every updated track is reported at once.
    early = run_frames(SortTracker(), [[box(0, 0, 10, 20)]] * 2)
    assert [len(out) for out in early] == [1, 1]
    immediate = run_frames(SortTracker(SortConfig(min_hits=0)), [[]] * 4 + [[box(0, 0, 10, 20)]])
    assert len(immediate[-1]) == 1


@pytest.mark.parametrize(("max_age", "gap", "same_id"), [(1, 1, True), (1, 2, False), (3, 3, True), (3, 4, False)])
def test_max_age_deletes_lost_tracks(max_age: int, gap: int, same_id: bool) -> None:
    seen = [box(50, 50, 20, 40)]
    frames = [seen] * 5 + [[]] * gap + [seen] * 4
    reported = run_frames(SortTracker(SortConfig(max_age=max_age)), frames)
    first_id, last_id = reported[4][0, 4], reported[-1][0, 4]
    assert bool(first_id == last_id) is same_id
    assert all(len(out) == 0 for out in reported[5 : 5 + gap])  # coasting tracks are never reported


def test_ids_count_tracks_that_were_never_reported() -> None:
    # A one-frame false detection after the early frames still consumes id 2.
    obj = box(0, 0, 10, 20)
    frames = [[obj]] * 4 + [[obj, box(500, 500, 10, 20)]] + [[obj, box(200, 200, 10, 20)]] * 4
    reported = run_frames(SortTracker(), frames)
    assert sorted(reported[-1][:, 4].tolist()) == [1.0, 3.0]


def test_reports_kalman_posterior_not_raw_detection() -> None:
    frames = [[box(3.0 * t + (-1.0) ** t, 0, 30, 60)] for t in range(6)]  # jittered motion
    reported = run_frames(SortTracker(), frames)
    error = np.abs(reported[-1][0, :4] - frames[-1][0][:4])
    assert 0.05 < error.max() < 2.0


def test_empty_frames() -> None:
    tracker = SortTracker()
    assert tracker.update(EMPTY).shape == (0, 5)
    assert tracker.update(np.empty((0, 4))).shape == (0, 5)
    result = tracker.step(EMPTY)
    assert (result.boxes.shape, result.track_ids.shape, result.detection_indices.shape) == ((0, 4), (0,), (0,))
    assert tracker.frame_count == 3


def test_four_and_five_columns_agree() -> None:
    frames = [[box(5.0 * t, 0, 10, 20), box(100, 3.0 * t, 30, 30)] for t in range(8)]
    with_scores = run_frames(SortTracker(), frames)
    tracker = SortTracker()
    without = [tracker.update(np.array(frame)[:, :4]) for frame in frames]
    for a, b in zip(with_scores, without):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("detections", "message"),
    [
        (np.zeros(5), r"shape \(N, 5\) or \(N, 4\)"),
        (np.zeros((2, 3)), r"shape \(N, 5\) or \(N, 4\)"),
        (np.zeros((2, 6)), r"shape \(N, 5\) or \(N, 4\)"),
        (np.array([[0.0, 0.0, np.nan, 1.0, 1.0]]), "NaN or infinite"),
        (np.array([[0.0, 0.0, np.inf, 1.0]]), "NaN or infinite"),
        (np.array([[0.0, 0.0, 1.0, 1.0], [5.0, 0.0, 5.0, 1.0]]), r"detection 1 has x2 <= x1"),
    ],
)
def test_bad_detections_raise(detections: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SortTracker().update(detections)


@pytest.mark.parametrize(
    "settings", [{"max_age": -1}, {"min_hits": -2}, {"iou_threshold": 1.5}, {"iou_threshold": -0.1}]
)
def test_bad_config_raises(settings: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(settings))):
        SortConfig(**settings)


def test_mot_files_round_trip(tmp_path: Path) -> None:
    rows = [TrackRow(1, 2, -3.004, 4.5, 10.0, 20.126), TrackRow(3, 1, 0.0, 0.0, 1.0, 1.0)]
    path = tmp_path / "tracks.txt"
    write_mot_tracks(path, rows)
    assert path.read_text() == "1,2,-3.00,4.50,10.00,20.13,1,-1,-1,-1\n3,1,0.00,0.00,1.00,1.00,1,-1,-1,-1\n"
    tracks = read_mot_tracks(path)
    assert sorted(tracks) == [1, 3]
    np.testing.assert_array_equal(tracks[1], [[-3.0, 4.5, 7.0, 24.63, 2.0]])


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("1,-1,10,10,5", "expected at least 7"),
        ("1,-1,10,ten,5,5,0.9,-1,-1,-1", "non-numeric"),
        ("1.5,-1,10,10,5,5,0.9,-1,-1,-1", "positive integer"),
        ("0,-1,10,10,5,5,0.9,-1,-1,-1", "positive integer"),
        ("1,-1,10,10,0,5,0.9,-1,-1,-1", "width and height must be positive"),
        ("1,-1,10,10,nan,5,0.9,-1,-1,-1", "non-finite"),
    ],
)
def test_malformed_mot_lines_name_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "det.txt"
    path.write_text(f"1,-1,10,10,5,5,0.9,-1,-1,-1\n\n{line}\n")
    with pytest.raises(ValueError, match=rf"det\.txt:3: .*{message}"):
        read_mot_detections(path)


def test_track_sequence_feeds_frames_from_one() -> None:
    # Detections from frame 5 on: frames 1-4 still count, so the early-reporting window is over.
    rows = track_sequence({frame: np.array([box(0, 0, 10, 20)]) for frame in range(5, 10)}, SORT)
    assert [row.frame for row in rows] == [8, 9]
    assert track_sequence({}) == []
    with pytest.raises(ValueError, match="1-based"):
        track_sequence({0: np.array([box(0, 0, 10, 20)])})


@pytest.mark.parametrize("tracker", [[], ["--tracker", "sort"], ["--tracker", "ocbyte"]])
def test_track_command_writes_tracks(tmp_path: Path, tracker: list[str]) -> None:
    det = tmp_path / "det.txt"
    det.write_text("".join(f"{f},-1,{10 + 2 * f},20,30,60,0.9,-1,-1,-1\n" for f in range(1, 7)))
    out = tmp_path / "tracks.txt"
    assert main(["track", "--det", str(det), "--out", str(out), "--max-age", "5", "--min-hits", "1", *tracker]) == 0
    lines = out.read_text().splitlines()
    assert [line.split(",")[:2] for line in lines] == [[str(f), "1"] for f in range(1, 7)]
    assert lines[0] == "1,1,12.00,20.00,30.00,60.00,1,-1,-1,-1"


def test_track_command_rejects_bad_input(tmp_path: Path) -> None:
    det = tmp_path / "det.txt"
    det.write_text("1,-1,10,10\n")
    assert main(["track", "--det", str(det), "--out", str(tmp_path / "out.txt")]) == 2
    assert main(["track", "--det", str(det), "--out", str(tmp_path / "out.txt"), "--iou-threshold", "2"]) == 2
    good = tmp_path / "good.txt"
    good.write_text("1,-1,10,10,5,5,0.9,-1,-1,-1\n")
    for tracker in ("sort", "ocbyte"):
        assert main(["track", "--det", str(good), "--out", str(tmp_path / "out.txt"), "--tracker", tracker,
                     "--max-age", "-1"]) == 2
    assert not (tmp_path / "out.txt").exists()
