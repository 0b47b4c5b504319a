"""benchmarks/perception_speed.py end to end on a few PETS09 frames: it must keep working, not be fast here."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT, datasets_root, models_root

pytestmark = pytest.mark.slow


@pytest.mark.timeout(300)
def test_perception_speed_runs_the_chain_per_configuration(tmp_path: Path) -> None:
    video = datasets_root() / "pets09_vtest" / "vtest.avi"
    models = models_root() / "yolo-fastest-1.1"
    if not video.is_file():
        pytest.skip(f"PETS09 video not found at {video} (set FEDVRU_DATASETS)")
    if not (models / "yolo-fastest-1.1_body.weights").is_file():
        pytest.skip(f"YOLO-Fastest models not found under {models} (set FEDVRU_MODELS)")
    command = [sys.executable, str(REPO_ROOT / "benchmarks" / "perception_speed.py"), "--data", str(video)]
    command += ["--models", str(models), "--frames", "3", "--repeats", "2", "--configs", "body-320", "hog"]
    command += ["--workers", "1", "2", "--opencv-threads", "1", str(2 * (os.cpu_count() or 1))]  # the last fits no machine
    result = subprocess.run(command + ["--out", str(tmp_path)], capture_output=True, text=True, timeout=290)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "perception_speed.json").read_text())
    workers = [w for w in (1, 2) if w <= (os.cpu_count() or 1)]
    backends = ["opencv", "onnxruntime"] if importlib.util.find_spec("onnxruntime") else ["opencv"]  # the default
    cases = [(row["config"], row["backend"], row["detector_workers"], row["opencv_threads"]) for row in report["results"]]
    assert cases == [
        (config, backend, w, 1)
        for config in ("body-320", "hog")
        for backend in backends
        if config != "hog" or backend == "opencv"  # HOG is OpenCV's own
        for w in workers
    ]
    for row in report["results"]:
        assert row["frames"] == 3 and len(row["chain_fps"]["runs"]) == 2 and row["chain_fps"]["mean"] > 0
        assert len(row["load_average_per_run"]) == 2
        assert set(row["stages_ms_per_frame"]) == {"read", "detect", "track", "trajectories"}
    assert report["goal_met"] is None, "xl-608 did not run, so the goal is not judged"
    assert report["machine"]["cpu_count"] >= 1 and report["machine"]["load_average_before"]
    assert "chain frames/s" in result.stdout and "goal xl-608" in result.stdout
