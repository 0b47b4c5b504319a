"""The ``fedvru`` command: one sub-command per role, each defined next to the code it runs.

An operator's mistake - a setting, an input file, a busy port - is raised on purpose as one of
``OPERATOR_ERRORS`` (``ConfigError`` is a ``ValueError``) and reported here as one line, worded
like argparse's own errors, with exit status 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

# sub-command -> module defining ``add_arguments(parser)`` and ``run(args) -> int``, and the
# first line of that module's docstring (a test keeps them equal). Only the command being run
# is imported: torch, gRPC and OpenCV cost seconds, and ``fedvru --help`` needs none of them.
COMMANDS = {
    "server": ("fedvru.server.cli", "Run the aggregation server (FedAvg / FedProx rounds over gRPC)."),
    "client": ("fedvru.client.cli", "Run a vehicle client that trains on its own data and sends only model updates."),
    "simulate": (
        "fedvru.server.simulation",
        "Simulate a fleet on this machine: one server and N vehicle processes over real gRPC on loopback.",
    ),
    "benchmark": (
        "fedvru.server.trajectory_benchmark",
        "Benchmark forecasters: ETH/UCY leave-one-scene-out, or clients across ETH/UCY, SDD and nuScenes.",
    ),
    "track": ("fedvru.perception.mot", "Track MOTChallenge detections (ocbyte or the reference SORT) and write MOTChallenge tracks."),
    "perceive": (
        "fedvru.perception.cli",
        "Detect, track and turn into trajectories what a camera saw (video, camera, images, det.txt, or emulated).",
    ),
    "fleet": (
        "fedvru.client.fleet",
        "Fleet drills on a Docker engine: start vehicle containers against a running server, kill and restart them.",
    ),
}
OPERATOR_ERRORS = (ValueError, FileNotFoundError)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger("fedvru.cli")


class _LogFormatter(logging.Formatter):
    """Log lines carry time, level and logger; the operator error stands alone, as argparse prints its own."""

    def format(self, record: logging.LogRecord) -> str:
        return record.getMessage() if record.name == log.name else super().format(record)


def add_config_file_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="TOML file of settings (lowest precedence after defaults)")


def _import_without_collecting(module_name: str) -> ModuleType:
    """Import a command's module with the cycle collector paused, then freeze what the import built.

    Importing torch creates hundreds of thousands of objects, none of them garbage, and each full
    collection that allocation triggers during the imports walks them all again: 15 % of the CPU
    of importing the server (1.88 against 2.14 s, median of 7 alternating runs). Frozen
    (``gc.freeze``), the modules stay out of every later collection of the process too.
    """
    gc.disable()
    try:
        return importlib.import_module(module_name)
    finally:
        gc.freeze()
        gc.enable()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; only ``command``'s module is imported (and its options known)."""
    parser = argparse.ArgumentParser(prog="fedvru", description="Federated trajectory prediction for vehicle fleets.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging level")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, summary) in COMMANDS.items():
        sub = commands.add_parser(name, help=summary, description=summary)
        if name == command:
            module = _import_without_collecting(module_name)
            module.add_arguments(sub)
            sub.set_defaults(handler=module.run)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command named on the command line: its first word that is one (top-level options take no command names)."""
    return next((word for word in argv if word in COMMANDS), None)


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(_command_of(words)).parse_args(words)
    handler = logging.StreamHandler()
    handler.setFormatter(_LogFormatter(LOG_FORMAT))
    logging.basicConfig(level=args.log_level, handlers=[handler])
    signal.signal(signal.SIGTERM, _terminate)
    # A command started in the background of a script (``cmd &``) inherits SIGINT ignored; a vehicle
    # or server told to stop with SIGINT must stop wherever it was started.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130
    except OPERATOR_ERRORS as error:
        log.error("fedvru %s: error: %s", args.command, " ".join(str(error).split()))
        return 2


if __name__ == "__main__":
    sys.exit(main())
