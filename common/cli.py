"""The ``fedvru`` command: one sub-command per role, each defined next to the code it runs.

An operator's mistake - a setting, an input file, a busy port - is raised on purpose as one of
``OPERATOR_ERRORS`` (``ConfigError`` is a ``ValueError``) and reported here as one line, worded
like argparse's own errors, with exit status 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

# sub-command -> module defining ``add_arguments(parser)`` and ``run(args) -> int``
COMMANDS = {
    "server": "fedvru.server.cli",
    "client": "fedvru.client.cli",
    "simulate": "fedvru.server.simulation",
    "benchmark": "fedvru.server.trajectory_benchmark",
    "track": "fedvru.perception.mot",
    "perceive": "fedvru.perception.cli",
    "fleet": "fedvru.client.fleet",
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fedvru", description="Federated trajectory prediction for vehicle fleets.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging level")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        summary = (module.__doc__ or "").strip().splitlines()[0]
        sub = commands.add_parser(name, help=summary, description=summary)
        module.add_arguments(sub)
        sub.set_defaults(handler=module.run)
    return parser


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = logging.StreamHandler()
    handler.setFormatter(_LogFormatter(LOG_FORMAT))
    logging.basicConfig(level=args.log_level, handlers=[handler])
    signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130
    except OPERATOR_ERRORS as error:
        log.error("fedvru %s: error: %s", args.command, " ".join(str(error).split()))
        return 2


if __name__ == "__main__":
    sys.exit(main())
