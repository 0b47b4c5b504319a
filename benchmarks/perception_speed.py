"""Frames per second of the whole perception chain on the PETS09 video, per detector configuration.

Why: a vehicle runs decode → detect → track → trajectories on every camera frame; issue 14's goal
is YOLO-Fastest-XL at 608 px at ≥ 25 frames/s on a 2-core computer. Each configuration runs as
``python -m fedvru.common.cli perceive`` in its own process, the product's own code path, and the
figures are the ones that command writes to ``summary.json``: ``chain_fps`` (frames over the wall
time of the frame loop, model loading and imports excluded) and, where the chain reports them,
``stages[stage]["ms_per_frame"]`` for read, detect, track and trajectories (``n/a`` otherwise).
A stage's time is summed over its workers, so ``detect`` is the time one frame spends in a
detector, whatever the number of workers (W of them pass a frame every detect / W ms).

Every detector configuration runs on every runtime given (``--backends``: OpenCV DNN, and
onnxruntime, on which a Darknet model runs as an ONNX graph built in memory; HOG has OpenCV only)
at every parallelism of the detect stage given: W detector workers (``--workers``) × threads
(``--opencv-threads``: OpenCV's one pool that the workers share, or each worker's onnxruntime
session), except those with W × threads above the core count, which only contend for the cores.
Each runs ``--repeats`` times, round robin over all of them: mean ± sample std. The machine may be shared,
so the load average is recorded before and after every run; compare figures taken at similar
load, and read the goal as met only at a load below the core count.

    python benchmarks/perception_speed.py [--frames 100] [--repeats 3] [--configs xl-608 hog]
        [--backends opencv onnxruntime] [--workers 1 2] [--opencv-threads 1 2] [--out DIR]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DATA = Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))
DEFAULT_MODELS = Path(os.environ.get("FEDVRU_MODELS", REPO_ROOT.parent / "shared" / "models")) / "yolo-fastest-1.1"
RESULT_FILE = "perception_speed.json"
STAGES = ("read", "detect", "track", "trajectories")
GOAL_CONFIG = "xl-608"
GOAL_FPS = 25.0
RUN_TIMEOUT_S = 3600.0
BACKENDS = ("opencv", "onnxruntime")
DEFAULT_BACKENDS = list(BACKENDS) if importlib.util.find_spec("onnxruntime") is not None else ["opencv"]


@dataclass(frozen=True)
class Config:
    """One detector setting: a YOLO-Fastest Darknet model at an input side, or HOG at its defaults."""

    name: str
    model: str | None  # the .cfg/.weights stem under --models; None: HOG
    input_size_px: int | None = None

    def detector_args(self, models: Path, backend: str) -> list[str]:
        if self.model is None:
            return ["--detector", "hog"]
        cfg, weights = models / f"{self.model}.cfg", models / f"{self.model}.weights"
        return ["--model", str(cfg), "--weights", str(weights), "--input-size", str(self.input_size_px), "--backend", backend]

    def runs_on(self, backend: str) -> bool:
        return self.model is not None or backend == "opencv"  # HOG is OpenCV's own

    def missing_files(self, models: Path) -> list[Path]:
        if self.model is None:
            return []
        return [path for path in (models / f"{self.model}.cfg", models / f"{self.model}.weights") if not path.is_file()]


CONFIGS: dict[str, Config] = {
    config.name: config
    for config in (
        Config("xl-608", "yolo-fastest-1.1-xl", 608),
        Config("xl-416", "yolo-fastest-1.1-xl", 416),
        Config("xl-320", "yolo-fastest-1.1-xl", 320),
        Config("body-416", "yolo-fastest-1.1_body", 416),
        Config("body-320", "yolo-fastest-1.1_body", 320),
        Config("hog", None),
    )
}


@dataclass(frozen=True)
class Parallelism:
    """How the detect stage runs: W detector workers, each with its own network, and OpenCV's threads."""

    detector_workers: int
    opencv_threads: int

    def args(self) -> list[str]:
        return ["--detector-workers", str(self.detector_workers), "--opencv-threads", str(self.opencv_threads)]


def parallelisms(workers: list[int], threads: list[int], cores: int) -> list[Parallelism]:
    """Every W × threads that fits the cores: more busy threads than cores only contend."""
    return [Parallelism(w, t) for w in workers for t in threads if w * t <= cores]


def perceive_summary(
    video: Path, config: Config, backend: str, parallelism: Parallelism, models: Path, frames: int | None
) -> dict[str, object]:
    """One run of ``fedvru perceive`` in a fresh process; its summary.json."""
    with tempfile.TemporaryDirectory(prefix="perception-speed-") as out:
        command = [sys.executable, "-m", "fedvru.common.cli", "perceive", "--video", str(video), "--out", out]
        command += ["--no-progress", "--preview", "none", *config.detector_args(models, backend), *parallelism.args()]
        command += [] if frames is None else ["--max-frames", str(frames)]
        result = subprocess.run(command, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=REPO_ROOT)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stdout}{result.stderr}")
        return json.loads((Path(out) / "summary.json").read_text())


def spread(values: list[float]) -> dict[str, object]:
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "runs": values,
    }


@dataclass(frozen=True)
class Run:
    summary: dict[str, object]
    load_before: list[float]  # 1, 5, 15 min
    load_after: list[float]


def package_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def load_average() -> list[float]:
    return [round(value, 2) for value in os.getloadavg()]


def cpu_model() -> str:
    """The CPU's marketing name on Linux (platform.processor() is empty there), else the architecture."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.is_file() else []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor() or platform.machine()


def result_row(config: Config, backend: str, parallelism: Parallelism, runs: list[Run]) -> dict[str, object]:
    summaries = [run.summary for run in runs]
    stages: dict[str, object] = {}
    for stage in STAGES:
        values = [s.get("stages", {}).get(stage, {}).get("ms_per_frame") for s in summaries]
        stages[stage] = spread([float(v) for v in values]) if all(v is not None for v in values) else None
    return {
        "config": config.name,
        "model": config.model or "hog",
        "input_size_px": config.input_size_px,
        "backend": backend,
        "detector_workers": parallelism.detector_workers,
        "opencv_threads": parallelism.opencv_threads,
        "frames": summaries[0]["frames"],
        "chain_fps": spread([float(s["chain_fps"]) for s in summaries]),
        "stages_ms_per_frame": stages,
        "tracks": summaries[0]["tracks"],
        "trajectories": summaries[0]["trajectories"],
        "load_average_per_run": [{"before": run.load_before, "after": run.load_after} for run in runs],
    }


def cell(figure: dict[str, object] | None, digits: int) -> str:
    return "n/a" if figure is None else f"{figure['mean']:.{digits}f} ± {figure['std']:.{digits}f}"


TABLE_HEADER = (
    f"{'config':<9} {'backend':<11} {'W':>2} {'threads':>7} {'frames':>6} {'chain frames/s':>16} "
    + " ".join(f"{s + ' ms':>15}" for s in STAGES)
    + f" {'tracks':>6}  load (1 min) over its runs"
)


def table_row(row: dict[str, object]) -> str:
    stages = " ".join(f"{cell(row['stages_ms_per_frame'][s], 2):>15}" for s in STAGES)
    loads = [load[moment][0] for load in row["load_average_per_run"] for moment in ("before", "after")]
    return (
        f"{row['config']:<9} {row['backend']:<11} {row['detector_workers']:>2} {row['opencv_threads']:>7} {row['frames']:>6} "
        f"{cell(row['chain_fps'], 2):>16} {stages} {row['tracks']:>6}  {min(loads):.2f}–{max(loads):.2f}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=DEFAULT_DATA / "pets09_vtest" / "vtest.avi", help="the PETS09 video (vtest.avi)"
    )
    parser.add_argument("--models", type=Path, default=DEFAULT_MODELS, help="folder of the YOLO-Fastest .cfg/.weights")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "benchmarks" / "results", help="JSON output folder")
    parser.add_argument("--frames", type=int, help="frames per run (default: the whole video)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per configuration (default: %(default)s)")
    parser.add_argument(
        "--configs", nargs="+", choices=list(CONFIGS), default=list(CONFIGS), help="configurations (default: all)"
    )
    parser.add_argument(
        "--backends",
        nargs="+",
        choices=BACKENDS,
        default=DEFAULT_BACKENDS,
        help="detector runtimes (default: %(default)s; onnxruntime when installed); HOG runs on opencv only",
    )
    parser.add_argument(
        "--workers", nargs="+", type=int, default=[1, 2], help="detector workers to run each at (default: %(default)s)"
    )
    parser.add_argument(
        "--opencv-threads",
        nargs="+",
        type=int,
        default=[1, 2],
        help="OpenCV threads (onnxruntime: each session's) to run each at (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    if not args.data.is_file():
        parser.error(f"no video at {args.data}")
    if args.repeats < 1 or (args.frames is not None and args.frames < 1) or min(args.workers + args.opencv_threads) < 1:
        parser.error("--repeats, --frames, --workers and --opencv-threads must be positive")
    cores = os.cpu_count() or 1
    settings = parallelisms(args.workers, args.opencv_threads, cores)
    if not settings:
        parser.error(f"no --workers × --opencv-threads fits the {cores} cores")
    print("W × threads (those within the cores): " + ", ".join(
        f"{setting.detector_workers} × {setting.opencv_threads}" for setting in settings
    ))
    configs = [CONFIGS[name] for name in args.configs]
    missing = [path for config in configs for path in config.missing_files(args.models)]
    if missing:
        parser.error(f"model files not found: {', '.join(map(str, missing))}")
    load_before = load_average()
    cases = [
        (config, backend, parallelism)
        for config in configs
        for backend in args.backends
        if config.runs_on(backend)
        for parallelism in settings
    ]
    if not cases:
        parser.error("no configuration runs on the backends given (HOG runs on opencv only)")
    runs: dict[tuple[str, str, Parallelism], list[Run]] = {(c.name, b, p): [] for c, b, p in cases}
    for repeat in range(args.repeats):  # round robin, so that a change of the machine's load hits every case
        for config, backend, parallelism in cases:
            before = load_average()
            summary = perceive_summary(args.data, config, backend, parallelism, args.models, args.frames)
            runs[config.name, backend, parallelism].append(Run(summary, before, load_average()))
            print(
                f"run {repeat + 1}/{args.repeats} {config.name} {backend} W={parallelism.detector_workers} "
                f"threads={parallelism.opencv_threads}: {summary['chain_fps']} frames/s",
                flush=True,
            )
    rows = [result_row(c, b, p, runs[c.name, b, p]) for c, b, p in cases]
    print("\n" + TABLE_HEADER)
    for row in rows:
        print(table_row(row))
    goal_rows = [row for row in rows if row["config"] == GOAL_CONFIG]
    goal_row = max(goal_rows, key=lambda row: row["chain_fps"]["mean"], default=None)  # its fastest parallelism
    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "processor": cpu_model(),
            "python": platform.python_version(),
            "opencv": cv2.__version__,
            "onnxruntime": package_version("onnxruntime"),
            "load_average_before": load_before,
            "load_average_after": load_average(),
        },
        "video": str(args.data),
        "repeats": args.repeats,
        "results": rows,
        "goal": f"{GOAL_CONFIG} at ≥ {GOAL_FPS:g} frames/s through the chain",
        "goal_met": None if goal_row is None else goal_row["chain_fps"]["mean"] >= GOAL_FPS,
        "goal_best": None if goal_row is None else {
            key: goal_row[key] for key in ("backend", "detector_workers", "opencv_threads")
        },
    }
    load_after = report["machine"]["load_average_after"]
    print(f"load average (1, 5, 15 min): {load_before} before, {load_after} after, on {os.cpu_count()} CPUs")
    measured = "not measured" if goal_row is None else (
        f"{goal_row['chain_fps']['mean']:.2f} frames/s at best "
        f"({goal_row['backend']}, W={goal_row['detector_workers']}, threads={goal_row['opencv_threads']})"
    )
    verdict = "" if goal_row is None else (" (met)" if report["goal_met"] else " (not met)")
    print(f"goal {report['goal']}: {measured}{verdict}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / RESULT_FILE).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
