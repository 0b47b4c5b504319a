"""Run the aggregation server (FedAvg / FedProx rounds over gRPC)."""

from __future__ import annotations

import argparse

from fedvru.common.cli import add_config_file_argument
from fedvru.common.config import add_config_arguments, config_from_args
from fedvru.server.app import serve
from fedvru.server.config import ServerConfig

CONFIG_SECTION = "server"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_file_argument(parser)
    add_config_arguments(parser, ServerConfig)


def run(args: argparse.Namespace) -> int:
    return serve(config_from_args(ServerConfig, args, CONFIG_SECTION))
