"""The committed protocol modules are exactly what ``fedvru.proto.codegen`` makes of the .proto files.

Catches a .proto edited without regenerating, a hand-edited generated module, and a generated
module left behind after its .proto was removed.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import fedvru.proto
from fedvru.proto import codegen

pytest.importorskip("grpc_tools", reason="grpcio-tools (the dev extra) is needed to regenerate the protocol modules")

COMMITTED_DIR = Path(fedvru.proto.__file__).resolve().parent


def _committed() -> dict[str, Path]:
    return {path.name: path for path in COMMITTED_DIR.glob("*_pb2*.py*")}


def test_committed_modules_exist() -> None:
    names = set(_committed())
    assert {"tensor_pb2.py", "tensor_pb2.pyi", "tensor_pb2_grpc.py"} <= names


def test_generated_file_names_match_the_committed_ones(tmp_path: Path) -> None:
    generated = codegen.generate(tmp_path)
    assert sorted(path.name for path in generated) == sorted(_committed())
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted(_committed())


def test_generated_modules_are_byte_identical_to_the_committed_ones(tmp_path: Path) -> None:
    committed = _committed()
    stale = [
        path.name
        for path in codegen.generate(tmp_path)
        if path.name not in committed or path.read_bytes() != committed[path.name].read_bytes()
    ]
    assert not stale, f"regenerate with `python -m fedvru.proto.codegen`: {stale} differ from the .proto sources"
