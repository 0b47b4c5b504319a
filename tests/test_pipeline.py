"""The perception chain end to end: every source kind, `fedvru perceive`, and the client's provider."""

from __future__ import annotations

import csv
import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import datasets_root, models_root

from fedvru.client.cli import dataset_provider, perception_config, perception_detector
from fedvru.client.config import ClientConfig
from fedvru.common.cli import main
from fedvru.common.config import ConfigError, load_config
from fedvru.common.data.ethucy import read_ethucy_file, windows_from_rows
from fedvru.common.data.synthetic import simulate_crowd
from fedvru.common.data.windows import SEQ_LEN
from fedvru.perception.detection import COCO_BICYCLE, COCO_PERSON, CYCLIST, PEDESTRIAN, Detections
from fedvru.perception.emulation import EmulatorConfig, emulate_from_boxes
from fedvru.perception.calibration import PIXELS, load_calibration
from fedvru.perception.chain import DEFAULT_DETECTOR_WORKERS, PerceptionConfig, run_perception
from fedvru.perception.inputs import detector_spec
from fedvru.perception.outputs import TRACKS_CSV_HEADER
from fedvru.perception.providers import ContinuousPerceptionProvider
from fedvru.perception.sources import EmulatedSource, SourceFrame, emulated_world_source
from fedvru.perception.trajectories import fit_homography, image_to_world, read_homography

PETS09_VIDEO = datasets_root() / "pets09_vtest" / "vtest.avi"
YOLO_FASTEST = models_root() / "yolo-fastest-1.1"
PETS09_FRAMES = 120  # 12 s at 10 frames/s: long enough for windows (8 s), short enough for a ~10 s test
IMAGE_FRAMES = 12
WORKERS_FRAMES = 40
TOP_DOWN_40_PX_PER_M = np.array([[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 1.0]])


def darknet_flags() -> list[str]:
    cfg, weights = YOLO_FASTEST / "yolo-fastest-1.1-xl.cfg", YOLO_FASTEST / "yolo-fastest-1.1-xl.weights"
    if not (cfg.is_file() and weights.is_file() and PETS09_VIDEO.is_file()):
        pytest.skip(f"PETS09 video ({PETS09_VIDEO}) or YOLO-Fastest XL ({cfg}) absent: set FEDVRU_DATASETS/MODELS")
    # the counts below were measured with SORT
    return ["--model", str(cfg), "--weights", str(weights), "--tracker", "sort"]


def read_tracks_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames or ()) == TRACKS_CSV_HEADER
        return list(reader)


@pytest.fixture(scope="module")
def pets09_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`fedvru perceive` on the first PETS09 frames with the real Darknet model, once for the module."""
    flags = darknet_flags()
    out = tmp_path_factory.mktemp("pets09")
    argv = ["perceive", "--video", str(PETS09_VIDEO), *flags, "--max-frames", str(PETS09_FRAMES), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    return out


def test_perceive_on_the_pets09_video_writes_tracks_trajectories_and_preview(pets09_run: Path) -> None:
    tracks = read_tracks_csv(pets09_run / "tracks.csv")
    assert max(int(row["frame"]) for row in tracks) == PETS09_FRAMES
    assert {row["label"] for row in tracks} <= {PEDESTRIAN, CYCLIST}
    assert all(float(row["x2"]) > float(row["x1"]) and float(row["y2"]) > float(row["y1"]) for row in tracks)
    assert all(float(row["score"]) > 0.4 for row in tracks)  # the detector's threshold
    rows = read_ethucy_file(pets09_run / "trajectories.txt")
    assert (rows[:, 0] % 10 == 0).all()  # ETH/UCY numbering: 2.5 Hz instants as frames 10 apart
    assert len(windows_from_rows(rows, "vtest")) > 0
    summary = json.loads((pets09_run / "summary.json").read_text())
    assert summary["units"] == "pixels" and summary["frames"] == PETS09_FRAMES and summary["windows"] > 0
    stages = summary["stages"]
    assert set(stages) == {"read", "detect", "track", "trajectories", "output"} and summary["chain_fps"] > 0
    assert stages["detect"]["workers"] == DEFAULT_DETECTOR_WORKERS and stages["track"]["workers"] == 1
    assert max(stages, key=lambda name: stages[name]["ms_per_frame"]) == "detect"  # the cost the other stages overlap
    assert stages["detect"]["busy_s"] == pytest.approx(stages["detect"]["ms_per_frame"] * PETS09_FRAMES / 1000, rel=0.01)
    # Measured with YOLO-Fastest-1.1-XL and opencv-python-headless 4.14 on these 120 frames: 16 tracks,
    # 4 of them lasting 58-98 frames (the walkers crossing the square), 11 trajectories, 6 windows,
    # a median of 4 reported boxes per frame. The ranges allow another OpenCV build's rounding.
    assert 12 <= summary["tracks"] <= 20 and 8 <= summary["trajectories"] <= 14 and 4 <= summary["windows"] <= 9
    frames_by_track = Counter(row["track_id"] for row in tracks)
    assert 3 <= sum(1 for count in frames_by_track.values() if count >= 50) <= 6  # stable tracks of the walkers
    assert 3 <= np.median(list(Counter(row["frame"] for row in tracks).values())) <= 5
    preview = cv2.VideoCapture(str(pets09_run / "preview.mp4"))
    assert preview.isOpened() and int(preview.get(cv2.CAP_PROP_FRAME_COUNT)) == PETS09_FRAMES
    preview.release()


def test_image_folder_gives_the_same_tracks_as_the_video(pets09_run: Path, tmp_path: Path) -> None:
    """PNG is lossless, so the folder holds the decoded video frames and SORT, being online, must
    report the video run's boxes frame for frame."""
    flags = darknet_flags()
    images = tmp_path / "frames"
    images.mkdir()
    capture = cv2.VideoCapture(str(PETS09_VIDEO))
    for index in range(1, IMAGE_FRAMES + 1):
        ok, image = capture.read()
        assert ok and cv2.imwrite(str(images / f"{index:04d}.png"), image)
    capture.release()
    out = tmp_path / "out"
    argv = ["perceive", "--images", str(images), *flags, "--fps", "10", "--preview", "frames", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    from_images = read_tracks_csv(out / "tracks.csv")
    from_video = [row for row in read_tracks_csv(pets09_run / "tracks.csv") if int(row["frame"]) <= IMAGE_FRAMES]
    assert len(from_images) > 0
    assert [{**row, "label": ""} for row in from_images] == [{**row, "label": ""} for row in from_video]
    assert sorted(path.name for path in (out / "preview").iterdir())[0] == "000001.png"
    assert len(list((out / "preview").iterdir())) == IMAGE_FRAMES


def test_detector_workers_give_the_tracks_of_one_detector(tmp_path: Path) -> None:
    """Frames dealt to several detectors are put back in order before tracking: the same files as one detector."""
    flags = darknet_flags()
    outputs = {}
    for workers in (1, 3):
        out = tmp_path / f"workers-{workers}"
        argv = ["perceive", "--video", str(PETS09_VIDEO), *flags, "--max-frames", str(WORKERS_FRAMES), "--out", str(out)]
        assert main([*argv, "--preview", "none", "--detector-workers", str(workers), "--no-progress"]) == 0
        assert json.loads((out / "summary.json").read_text())["stages"]["detect"]["workers"] == workers
        outputs[workers] = [(out / name).read_text() for name in ("tracks.csv", "trajectories.txt")]
    assert outputs[1][0].count("\n") > WORKERS_FRAMES  # a few walkers a frame
    assert outputs[3] == outputs[1]


class BlobDetector:
    """Person boxes around the bright blobs of a synthetic frame, slower on some frames than others so
    that detector workers finish out of order; each replica records the threads it ran in."""

    def __init__(self) -> None:
        self.threads: set[int] = set()
        self.replicas: list[BlobDetector] = []

    def detect(self, frame_bgr: np.ndarray) -> Detections:
        self.threads.add(threading.get_ident())
        time.sleep(0.01 * int(frame_bgr[0, 0, 0]))
        count, _, stats, _ = cv2.connectedComponentsWithStats((frame_bgr[:, :, 1] > 0).astype(np.uint8))
        x, y, width, height = stats[1:, :4].T.astype(np.float64)
        return Detections(np.column_stack((x, y, x + width, y + height)), np.full(count - 1, 0.9), np.zeros(count - 1))

    def replica(self) -> BlobDetector:
        made = BlobDetector()
        self.replicas.append(made)
        return made


class WalkerVideo:
    """Synthetic frames: three walkers, bright rectangles, crossing a dark picture."""

    name, fps, frame_count, live = "walkers", 10.0, 80, False

    def frames(self) -> Iterator[SourceFrame]:
        for frame in range(1, self.frame_count + 1):
            image = np.zeros((240, 400, 3), np.uint8)
            image[0, 0, 0] = frame % 3  # the detector's delay: 0, 10 or 20 ms
            for walker in range(3):
                x, y = 10 + 2 * frame + 90 * walker, 30 + 70 * walker
                image[y : y + 50, x : x + 20, 1] = 255
            yield SourceFrame(frame, image_bgr=image)


def test_detector_workers_on_synthetic_frames_track_as_one_detector() -> None:
    results, detectors = {}, {}
    for workers in (1, 3):
        detectors[workers] = BlobDetector()
        config = PerceptionConfig(detector_workers=workers)
        results[workers] = run_perception(WalkerVideo(), PIXELS, config, detectors[workers], progress=False)
    one, three = results[1], results[3]
    assert len(one.labels_by_track) == 3 and len(one.boxes) > 200
    assert three.boxes == one.boxes and three.labels_by_track == one.labels_by_track
    np.testing.assert_array_equal(three.trajectory_rows, one.trajectory_rows)
    workers = [detectors[3], *detectors[3].replicas]
    assert len(workers) == 3 and all(len(worker.threads) == 1 for worker in workers)  # one network, one thread
    assert len(set().union(*(worker.threads for worker in workers))) == 3
    assert three.run.stages["detect"].workers == 3 and one.run.stages["detect"].workers == 1


def test_mot_replay_with_a_fitted_homography_lands_on_the_world_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sequence = datasets_root() / "mot15" / "TUD-Stadtmitte"
    if not (sequence / "det.txt").is_file() or not (sequence / "gt.txt").is_file():
        pytest.skip(f"MOT15 TUD-Stadtmitte not found at {sequence} (set FEDVRU_DATASETS)")
    gt = np.loadtxt(sequence / "gt.txt", delimiter=",")
    bottom_centres_px = np.column_stack((gt[:, 2] + gt[:, 4] / 2, gt[:, 3] + gt[:, 5]))
    homography_path = tmp_path / "H.txt"
    np.savetxt(homography_path, fit_homography(bottom_centres_px, gt[:, 7:9]))
    out = tmp_path / "out"
    argv = ["perceive", "--det", str(sequence / "det.txt"), "--fps", "25", "--homography", str(homography_path)]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    assert "positions in metres" in capsys.readouterr().out
    assert not (out / "preview.mp4").exists()  # a det.txt has no pixels to draw on
    rows = read_ethucy_file(out / "trajectories.txt")
    assert len(np.unique(rows[:, 1])) >= 5  # TUD-Stadtmitte: 10 people, 7 s
    # At 25 frames/s the trajectory frame 10 k (t = 0.4 k s) is camera frame 10 k, so gt frame 10 k.
    errors_m = [
        np.hypot(*(gt[gt[:, 0] == frame, 7:9] - xy).T).min() for frame, _, *xy in rows if (gt[:, 0] == frame).any()
    ]
    # The homography reproduces the annotation to ~6 cm, but Faster R-CNN's box bottoms sit ~7 px
    # from the annotated ones, ~0.6 m at this grazing view; a unit, axis or time slip costs metres.
    assert np.median(errors_m) < 0.8


def ethucy_scene(name: str, homography: str, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``num_frames`` video frames of one ETH/UCY recording and its homography."""
    root = datasets_root() / "eth_ucy"
    path, homography_path = root / "raw" / "all_data" / f"{name}.txt", root / "homography" / f"{homography}_H.txt"
    if not (path.is_file() and homography_path.is_file()):
        pytest.skip(f"ETH/UCY {name} or its homography not found under {root} (set FEDVRU_DATASETS)")
    rows = read_ethucy_file(path)
    return rows[rows[:, 0] < rows[:, 0].min() + num_frames], read_homography(homography_path)


def test_emulated_ethucy_shard_runs_the_chain_into_windows() -> None:
    """What a simulated vehicle does with its shard: annotations → detections → SORT → trajectories."""
    rows, world_from_image = ethucy_scene("crowds_zara01", "zara01", num_frames=1500)  # 60 s
    source, calibration = emulated_world_source(rows, world_from_image, "zara01")
    result = run_perception(source, calibration, progress=False)
    truth = windows_from_rows(rows, "zara01")
    windows = result.windows()
    assert len(windows) >= 0.8 * len(truth)
    assert all(window.agent_labels == (PEDESTRIAN,) * window.num_agents for window in windows)
    trajectory_rows = result.trajectory_rows
    errors_m = [np.hypot(*(rows[rows[:, 0] == frame, 2:4] - xy).T).min() for frame, _, *xy in trajectory_rows]
    assert np.median(errors_m) < 0.1  # 2 px of emulated noise at ~42 px/m, then smoothed


def test_a_chain_without_a_detector_runs_in_the_callers_thread() -> None:
    """Fed detections, every stage is Python holding the GIL: threads would only hand frames over."""
    rows = simulate_crowd("plaza", 20.0, seed=3)
    source, calibration = emulated_world_source(rows, TOP_DOWN_40_PX_PER_M, "plaza")
    stage_threads: set[str] = set()

    def on_frame(_: object) -> None:
        stage_threads.update(thread.name for thread in threading.enumerate() if thread.name.startswith("fedvru-"))

    result = run_perception(source, calibration, on_frame=on_frame, progress=False)
    assert result.num_frames > 0 and stage_threads == set()
    assert set(result.stages) == {"read", "track", "trajectories", "output"}


def crowd_det_txt(tmp_path: Path) -> tuple[Path, Path]:
    """A det.txt of a simulated 60 s plaza crowd seen by a 10 frames/s camera, and its H.txt."""
    rows = simulate_crowd("plaza", 60.0, seed=3)
    rows[:, 0] *= 0.4  # 2.5 Hz frames 10 apart → 10 frames/s frames 4 apart
    source, calibration = emulated_world_source(rows, TOP_DOWN_40_PX_PER_M, "plaza", camera_fps=10.0)
    lines = [
        f"{item.frame + 1},-1,{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{score:.3f},-1,-1,-1\n"  # 1-based frames
        for item in source.frames()
        for (x1, y1, x2, y2), score in zip(item.detections.boxes_xyxy.tolist(), item.detections.scores.tolist())
    ]
    det_path, homography_path = tmp_path / "plaza" / "det.txt", tmp_path / "H.txt"
    det_path.parent.mkdir()
    det_path.write_text("".join(lines))
    np.savetxt(homography_path, calibration.world_from_image)
    return det_path, homography_path


def test_client_dataset_provider_trains_on_what_the_camera_saw(tmp_path: Path) -> None:
    det_path, homography_path = crowd_det_txt(tmp_path)
    settings = {
        "dataset": "perception",
        "perception_source_kind": "det",
        "perception_source": str(det_path),
        "perception_fps": "10",
        "perception_homography": str(homography_path),
        "perception_keep_files": True,
        "state_dir": str(tmp_path / "vehicle"),
        "insecure": True,  # no server is contacted here
    }
    config = load_config(ClientConfig, environ={}, flag_values=settings)
    provider = dataset_provider(config)
    assert isinstance(provider, ContinuousPerceptionProvider) and provider.domain == "plaza"
    assert provider.train_windows() == []  # nothing seen before the camera starts
    with provider:
        assert provider.wait(timeout_s=120)
    train, test = provider.train_windows(), provider.test_windows()
    assert len(train) > len(test) > 0
    assert max(w.start_frame for w in train) < min(w.start_frame for w in test)  # split by time, train first
    assert all(w.positions_m.shape[1] == SEQ_LEN and w.agent_labels is not None for w in train + test)
    assert list((tmp_path / "vehicle" / "perception-store").glob("*.json"))  # kept on the vehicle's disk
    assert provider.train_windows() is train  # cut again only when the store changes


def test_client_refuses_uncalibrated_perception_and_lets_a_camera_run() -> None:
    base = {"dataset": "perception", "perception_source": "0", "insecure": True}
    with pytest.raises(ConfigError, match="perception_homography or perception_metres_per_pixel"):
        load_config(ClientConfig, environ={}, flag_values=base)
    camera = {**base, "perception_source_kind": "camera", "perception_metres_per_pixel": "0.05"}
    assert load_config(ClientConfig, environ={}, flag_values=camera).perception_max_frames is None  # runs as long as the client
    chosen = load_config(ClientConfig, environ={}, flag_values={**camera, "perception_tracker": "sort"})
    assert perception_config(chosen).tracker.kind == "sort"
    assert perception_config(chosen).detector_workers == PerceptionConfig().detector_workers  # None: the chain's default
    workers = load_config(ClientConfig, environ={}, flag_values={**camera, "perception_detector_workers": "1"})
    assert perception_config(workers).detector_workers == 1
    darknet = {**camera, "perception_model": "m.cfg", "perception_weights": "m.weights"}
    default = load_config(ClientConfig, environ={}, flag_values=darknet)
    spec = perception_detector(default, perception_config(default))
    assert spec is not None and (spec.kind, spec.backend, spec.threads) == ("darknet", "opencv", PerceptionConfig().opencv_threads)
    runtime = load_config(ClientConfig, environ={}, flag_values={
        **darknet, "perception_backend": "onnxruntime", "perception_opencv_threads": "2",
    })
    spec = perception_detector(runtime, perception_config(runtime))
    assert spec is not None and (spec.kind, spec.backend, spec.threads) == ("darknet", "onnxruntime", 2)
    with pytest.raises(ConfigError, match="'perception_backend' is 'tensorrt'; choose one of opencv, onnxruntime"):
        load_config(ClientConfig, environ={}, flag_values={**camera, "perception_backend": "tensorrt"})
    with pytest.raises(ConfigError, match="'perception_tracker' is 'nope'; choose one of ocbyte, sort"):
        load_config(ClientConfig, environ={}, flag_values={**camera, "perception_tracker": "nope"})
    for name, value in (("perception_store_max_bytes", "0"), ("perception_store_max_age_s", "-1"), ("perception_detector_workers", "0")):
        with pytest.raises(ConfigError, match=name):
            load_config(ClientConfig, environ={}, flag_values={**camera, name: value})


def rider_and_walker_boxes(num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(frame, agent, x1, y1, x2, y2) rows: agent 1 rides bicycle 2, agent 3 walks alone."""
    rows = []
    for frame in range(num_frames):
        x = 4.0 * frame
        rows += [(frame, 1, 110 + x, 40, 150 + x, 140), (frame, 2, 100 + x, 100, 180 + x, 160)]
        rows += [(frame, 3, 500 - x, 150, 530 - x, 230)]
    return np.array(rows, dtype=np.float64), np.tile([COCO_PERSON, COCO_BICYCLE, COCO_PERSON], num_frames)


def test_cyclists_are_voted_per_track_and_classes_filter_them(tmp_path: Path) -> None:
    rows, class_ids = rider_and_walker_boxes(num_frames=60)
    emulated = emulate_from_boxes(rows, 640, 480, EmulatorConfig(false_positives_per_frame=0.0), class_ids=class_ids)
    source = EmulatedSource(emulated, fps=10.0, name="street")
    both = run_perception(source, PIXELS, progress=False)
    assert sorted(both.labels_by_track.values()) == [CYCLIST, PEDESTRIAN]  # the bicycle is no track of its own
    cyclists = run_perception(source, PIXELS, PerceptionConfig(classes=(CYCLIST,)), progress=False)
    assert list(cyclists.labels_by_track.values()) == [CYCLIST]
    assert {box.track_id for box in cyclists.boxes} == set(cyclists.labels_by_track)
    assert set(cyclists.trajectory_labels.values()) == {CYCLIST} and cyclists.trajectory_labels
    with pytest.raises(ValueError, match="consecutive"):
        EmulatedSource({0: emulated[0], 2: emulated[2]}, fps=10.0, name="gappy")


class InterruptedCamera:
    """A live source whose user presses Ctrl-C after ``frames_before`` frames of one walker."""

    name, fps, frame_count, live = "camera0", 10.0, None, True

    def __init__(self, frames_before: int) -> None:
        self.frames_before = frames_before

    def frames(self) -> Iterator[SourceFrame]:
        for frame in range(1, self.frames_before + 1):
            box = [[100.0 + 2 * frame, 100.0, 130.0 + 2 * frame, 180.0]]
            yield SourceFrame(frame, Detections(box, [0.9], [COCO_PERSON]))
        raise KeyboardInterrupt


def test_interrupting_a_camera_keeps_what_it_saw() -> None:
    result = run_perception(InterruptedCamera(frames_before=30), PIXELS, progress=False)
    assert result.run.interrupted and result.num_frames == 30 and len(result.labels_by_track) == 1
    assert len(result.trajectory_rows) > 0


def test_missing_files_and_missing_settings_are_clear_errors(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = str(tmp_path / "out")
    video = tmp_path / "clip.avi"
    video.write_bytes(b"")
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "0001.png"), np.zeros((48, 64, 3), np.uint8))
    cases = [
        (["--video", str(video), "--model", str(tmp_path / "absent.cfg"), "--weights", str(tmp_path / "absent.weights")],
         "Darknet cfg not found"),
        (["--video", str(tmp_path / "absent.avi"), "--detector", "hog"], "video file not found"),
        (["--video", str(video), "--detector", "hog"], "cannot open video"),
        (["--video", str(video)], "needs a detector"),
        (["--det", str(tmp_path / "det.txt"), "--fps", "10"], "detection file not found"),
        (["--images", str(tmp_path), "--detector", "hog"], "no images"),
        (["--images", str(images), "--detector", "hog"], "has no frame rate of its own"),
        (["--det", str(tmp_path / "det.txt"), "--fps", "10", "--max-age", "-3"], "max_age must be"),
    ]
    for flags, message in cases:
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(["perceive", *flags, "--out", out, "--no-progress"]) == 2
        assert message in caplog.text, flags


def test_detector_and_calibration_are_named_the_way_the_cli_takes_them(tmp_path: Path) -> None:
    assert detector_spec(None) is None  # a det.txt replay
    assert detector_spec(tmp_path / "yolo11n.onnx").kind == "onnx"
    darknet = detector_spec(tmp_path / "x.cfg", tmp_path / "x.weights", input_size_px=416)
    assert darknet is not None and darknet.kind == "darknet" and darknet.input_size_px == 416
    assert (darknet.config_path, darknet.model_path) == (tmp_path / "x.cfg", tmp_path / "x.weights")
    assert darknet.confidence_threshold == 0.4
    # a tracker that continues tracks on weak detections must get them; a higher floor changes nothing
    assert detector_spec(tmp_path / "x.onnx", score_floor=0.1).confidence_threshold == 0.1
    assert detector_spec(tmp_path / "x.onnx", score_floor=0.6).confidence_threshold == 0.4
    with pytest.raises(ValueError, match="needs its .weights"):
        detector_spec(tmp_path / "model.cfg")
    with pytest.raises(ValueError, match="cannot tell the detector"):
        detector_spec(tmp_path / "model.pt")
    top_down = load_calibration(None, 0.05)
    assert top_down.units == "m"
    np.testing.assert_allclose(image_to_world(np.array([[20.0, 40.0]]), top_down.world_from_image), [[1.0, -2.0]])
    assert load_calibration(None, None) is PIXELS
    with pytest.raises(ValueError, match="not both"):
        load_calibration(tmp_path / "H.txt", 0.05)
