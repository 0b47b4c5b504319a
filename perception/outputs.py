"""A run's files: tracks.csv, trajectories.txt (ETH/UCY layout), summary.json and the preview."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from fedvru.common.data.ethucy import write_ethucy_file
from fedvru.common.files import atomic_write
from fedvru.perception.chain import PerceptionConfig, PerceptionResult, run_perception
from fedvru.perception.inputs import PerceptionInput
from fedvru.perception.preview import PreviewMode, PreviewWriter
from fedvru.perception.sources import source_fps

TRACKS_FILE = "tracks.csv"
TRAJECTORIES_FILE = "trajectories.txt"
SUMMARY_FILE = "summary.json"
TRACKS_CSV_HEADER = ("frame", "track_id", "x1", "y1", "x2", "y2", "score", "label")


def format_tracks_csv(result: PerceptionResult) -> str:
    """``frame,track_id,x1,y1,x2,y2,score,label`` with a header, boxes in pixels to 2 decimals."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TRACKS_CSV_HEADER)
    for box in result.boxes:
        corners = (f"{value:.2f}" for value in (box.x1, box.y1, box.x2, box.y2))
        writer.writerow((box.frame, box.track_id, *corners, f"{box.score:.4f}", result.labels_by_track[box.track_id]))
    return buffer.getvalue()


def write_perception_files(directory: Path, result: PerceptionResult) -> dict[str, Path]:
    """tracks.csv, trajectories.txt (ETH/UCY layout, in ``result.units``) and summary.json."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = {name: directory / name for name in (TRACKS_FILE, TRAJECTORIES_FILE, SUMMARY_FILE)}
    atomic_write(paths[TRACKS_FILE], format_tracks_csv(result).encode())
    write_ethucy_file(paths[TRAJECTORIES_FILE], result.trajectory_rows)
    atomic_write(paths[SUMMARY_FILE], (json.dumps(result.summary(), indent=2) + "\n").encode())
    return paths


def perceive_to_directory(
    perceived: PerceptionInput,
    out_dir: Path,
    config: PerceptionConfig = PerceptionConfig(),
    preview: PreviewMode = "video",
    progress: bool = True,
) -> tuple[PerceptionResult, dict[str, Path]]:
    """One run written to ``out_dir``: the perception files and the preview (preview.mp4 or preview/)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    source = perceived.source
    writer = None
    if preview != "none":
        writer = PreviewWriter(out_dir / ("preview.mp4" if preview == "video" else "preview"), preview, source_fps(source))
    try:
        result = run_perception(source, perceived.calibration, config, perceived.detector, writer, progress)
    finally:
        if writer is not None:
            writer.close()
    paths = write_perception_files(out_dir, result)
    if writer is not None and writer.frames_written:
        paths["preview"] = writer.path
    return result, paths
