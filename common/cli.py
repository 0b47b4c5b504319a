"""The ``fedvru`` command: one sub-command per role, each defined next to the code it runs."""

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
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError) as error:
        logging.getLogger("fedvru").error("%s", error)
        return 2


if __name__ == "__main__":
    sys.exit(main())
