"""ETH/UCY trajectory text files (the Social GAN layout) and their cutting into windows.

One observation a line, whitespace separated: ``frame ped_id x y`` with ``x, y`` in world metres.
The annotated frames step by 10 (0.4 s, 2.5 Hz). Frames and ids are often written as floats
("780.0"), so every column is read as float64.

Windows follow Social GAN (Gupta et al. 2018) with stride one frame: every start frame opens a
window of ``SEQ_LEN`` frames spaced by the scene's frame step, and every agent present at all of
them is kept. Unlike Social GAN's index-based cut, a window never bridges a gap in the
recording, and single-agent windows are kept (the published constant-velocity figures count
every fully present agent).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fedvru.common.data.windows import SEQ_LEN, SceneWindow

NUM_COLUMNS = 4
_COORD_DECIMALS = 6  # micrometres: far below the ~centimetre annotation noise of ETH/UCY
_GRID_TOLERANCE = 1e-6  # frames off the step grid by more than this fraction of a step are rejected


class TrajectoryFileError(ValueError):
    """A trajectory file (or row array) that does not follow the ``frame ped_id x y`` format."""


def read_ethucy_file(path: str | Path) -> np.ndarray:
    """Read one ETH/UCY file as an ``(N, 4)`` float64 array; blank lines are ignored.

    Line-by-line parsing (not ``np.loadtxt``) so a bad line is reported with its number.
    """
    file_path = Path(path)
    if not file_path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {file_path}")
    rows: list[list[float]] = []
    with file_path.open(encoding="utf-8") as handle:
        for line_number, line in enumerate(handle, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != NUM_COLUMNS:
                raise TrajectoryFileError(
                    f"{file_path}:{line_number}: expected {NUM_COLUMNS} columns "
                    f"(frame ped_id x y), got {len(fields)}: {line.strip()!r}"
                )
            try:
                values = [float(field) for field in fields]
            except ValueError:
                raise TrajectoryFileError(
                    f"{file_path}:{line_number}: non-numeric value in {line.strip()!r}"
                ) from None
            if not all(np.isfinite(values)):
                raise TrajectoryFileError(
                    f"{file_path}:{line_number}: NaN or infinite value in {line.strip()!r}"
                )
            rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, NUM_COLUMNS)


def _check_rows(rows: np.ndarray) -> np.ndarray:
    array = np.asarray(rows, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != NUM_COLUMNS:
        raise TrajectoryFileError(f"rows must have shape (N, {NUM_COLUMNS}), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise TrajectoryFileError("rows contain NaN or infinite values")
    return array


def write_ethucy_file(path: str | Path, rows: np.ndarray) -> None:
    """Write rows in the ETH/UCY layout, tab separated.

    Frames and ids are written with Python's shortest exact float repr ("780.0", as in the
    originals); coordinates with 6 decimals, so a round trip through :func:`read_ethucy_file`
    is exact for frames and ids and within 5e-7 m for positions.
    """
    array = _check_rows(rows)
    lines = [
        f"{frame!r}\t{ped_id!r}\t{x:.{_COORD_DECIMALS}f}\t{y:.{_COORD_DECIMALS}f}\n"
        for frame, ped_id, x, y in array.tolist()
    ]
    file_path = Path(path)
    file_path.parent.mkdir(parents=True, exist_ok=True)
    file_path.write_text("".join(lines), encoding="utf-8")


def infer_frame_step(frames: np.ndarray) -> float:
    """The most common difference between consecutive distinct frames (robust to gaps)."""
    unique_frames = np.unique(np.asarray(frames, dtype=np.float64))
    if unique_frames.size < 2:
        raise TrajectoryFileError("at least two distinct frames are needed to infer the frame step")
    steps, counts = np.unique(np.diff(unique_frames), return_counts=True)
    return float(steps[np.argmax(counts)])


def windows_from_rows(rows: np.ndarray, scene: str) -> list[SceneWindow]:
    """Cut a scene's rows into windows of every agent fully present at ``SEQ_LEN`` frames.

    Vectorised: after sorting by (agent, frame), row ``i`` starts a full track iff row
    ``i + SEQ_LEN - 1`` belongs to the same agent and lies exactly ``SEQ_LEN - 1`` steps later.
    """
    array = _check_rows(rows)
    if np.unique(array[:, 0]).size < SEQ_LEN:
        return []
    step = infer_frame_step(array[:, 0])
    origin = float(array[:, 0].min())
    grid_float = (array[:, 0] - origin) / step
    grid = np.rint(grid_float).astype(np.int64)
    if np.any(np.abs(grid_float - grid) > _GRID_TOLERANCE):
        raise TrajectoryFileError(f"scene {scene!r}: frames are not on a grid of step {step}")
    agent = array[:, 1]
    if np.any(agent != np.rint(agent)):
        raise TrajectoryFileError(f"scene {scene!r}: agent ids must be integers")
    order = np.lexsort((grid, agent))
    grid, agent, xy = grid[order], agent[order], array[order, 2:]
    same_key = (np.diff(grid) == 0) & (np.diff(agent) == 0)
    if np.any(same_key):
        duplicate = int(np.flatnonzero(same_key)[0])
        raise TrajectoryFileError(
            f"scene {scene!r}: agent {agent[duplicate]:g} appears twice at frame "
            f"{origin + grid[duplicate] * step:g}"
        )
    last = SEQ_LEN - 1
    starts = np.flatnonzero((agent[:-last] == agent[last:]) & (grid[last:] - grid[:-last] == last))
    if starts.size == 0:
        return []
    starts = starts[np.lexsort((agent[starts], grid[starts]))]
    tracks = xy[starts[:, None] + np.arange(SEQ_LEN)].astype(np.float32)
    start_grid = grid[starts]
    boundaries = np.flatnonzero(np.diff(start_grid)) + 1
    return [
        SceneWindow(
            scene=scene,
            start_frame=origin + float(start_grid[first]) * step,
            agent_ids=agent[starts[first:stop]].astype(np.int64),
            positions_m=tracks[first:stop],
        )
        for first, stop in zip(
            np.concatenate(([0], boundaries)).tolist(),
            np.concatenate((boundaries, [starts.size])).tolist(),
            strict=True,
        )
    ]


def ethucy_files(path: str | Path) -> list[Path]:
    """The sorted ``*.txt`` files of a folder; an error if the folder is missing or has none."""
    folder = Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"trajectory folder not found: {folder}")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"no *.txt trajectory files in {folder}")
    return files


def load_ethucy_files(files: Sequence[Path]) -> list[SceneWindow]:
    """Windows of several files, in file order; each file is its own scene named by its stem."""
    return [
        window
        for file_path in files
        for window in windows_from_rows(read_ethucy_file(file_path), scene=file_path.stem)
    ]


def load_ethucy_dir(path: str | Path) -> list[SceneWindow]:
    """Windows of every ``*.txt`` file of a folder (sorted by name), scene = file stem."""
    return load_ethucy_files(ethucy_files(path))
