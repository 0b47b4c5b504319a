"""Configuration layers: defaults < TOML file < FEDVRU_* environment < flags, with clear errors."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from fedvru.client.config import ClientConfig
from fedvru.common.cli import COMMANDS, build_parser
from fedvru.common.config import ConfigError, add_config_arguments, load_config, read_config_file
from fedvru.server.config import ServerConfig


def test_layers_override_in_order(tmp_path: Path) -> None:
    config_file = tmp_path / "fedvru.toml"
    config_file.write_text('[server]\nround_timeout_s = 12.5\nnum_rounds = 3\nstrategy = "fedavg"\n')
    file_values = read_config_file(config_file, "server")
    config = load_config(
        ServerConfig,
        file_values=file_values,
        environ={"FEDVRU_NUM_ROUNDS": "7", "FEDVRU_SEED": "4", "FEDVRU_INSECURE": "true"},
        flag_values={"seed": "9", "state_dir": None},
    )
    assert config.round_timeout_s == 12.5  # file
    assert config.num_rounds == 7  # environment beats file
    assert config.seed == 9  # flag beats environment
    assert config.strategy == "fedavg"
    assert config.state_dir == Path("fedvru-state")  # an unset flag leaves the default


def test_errors_name_the_setting(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="round_timeout_s"):
        load_config(ServerConfig, environ={"FEDVRU_ROUND_TIMEOUT_S": "soon"})
    with pytest.raises(ConfigError, match="strategy"):
        load_config(ServerConfig, environ={}, flag_values={"strategy": "fedsgd"})
    with pytest.raises(ConfigError, match="unknown setting.*rounds"):
        load_config(ServerConfig, file_values={"rounds": 3}, environ={})
    with pytest.raises(ConfigError, match="fraction_fit"):
        load_config(ServerConfig, environ={}, flag_values={"fraction_fit": "1.5"})
    with pytest.raises(ConfigError, match="JSON"):
        load_config(ServerConfig, environ={}, flag_values={"model_hparams_json": "{oops"})
    with pytest.raises(ConfigError, match="does not exist"):
        read_config_file(tmp_path / "missing.toml", "server")
    broken = tmp_path / "broken.toml"
    broken.write_text("round_timeout_s = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        read_config_file(broken, "server")
    with pytest.raises(ConfigError, match="data_path"):
        load_config(ClientConfig, environ={}, flag_values={"dataset": "ethucy"})


def test_booleans_optionals_and_paths() -> None:
    plaintext = {"FEDVRU_INSECURE": "yes"}
    config = load_config(
        ClientConfig, environ={**plaintext, "FEDVRU_DATA_PATH": "/data/eth"}, flag_values={"dataset": "ethucy"}
    )
    assert config.data_path == Path("/data/eth") and config.insecure
    assert load_config(ClientConfig, environ={**plaintext, "FEDVRU_DATA_PATH": "none"}).data_path is None


def test_every_setting_has_a_documented_flag() -> None:
    for config_class in (ServerConfig, ClientConfig):
        parser = argparse.ArgumentParser()
        add_config_arguments(parser, config_class)
        text = parser.format_help()
        for name in config_class.__dataclass_fields__:
            assert "--" + name.replace("_", "-") in text
            assert config_class.__dataclass_fields__[name].metadata["help"]
    help_text = build_parser().format_help()
    for command in ("server", "client", "simulate"):
        assert command in help_text


def test_readme_documents_every_setting() -> None:
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    for config_class in (ServerConfig, ClientConfig):
        for name in config_class.__dataclass_fields__:
            assert f"| `{name}` |" in readme, f"README lacks setting {name}"


def test_top_level_help_imports_no_command_module() -> None:
    """``fedvru --help`` must not pay for torch, gRPC or OpenCV: only the command being run is imported."""
    probe = (
        "import sys; from fedvru.common.cli import COMMANDS, build_parser; build_parser().format_help(); "
        "heavy = sorted(m for m in ('torch', 'grpc', 'cv2', 'fedvru.server.app') if m in sys.modules); print(heavy)"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    assert result.stdout.strip() == "[]"


def test_each_command_summary_is_its_module_docstring() -> None:
    for name, (module_name, summary) in COMMANDS.items():
        module = importlib.import_module(module_name)
        assert (module.__doc__ or "").strip().splitlines()[0] == summary, name
        (commands,) = [action for action in build_parser(name)._actions if isinstance(action, argparse._SubParsersAction)]
        assert commands.choices[name].get_default("handler") is module.run
