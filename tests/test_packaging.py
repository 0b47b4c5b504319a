"""The distribution installs one top-level package, ``fedvru``, with its protocol sources."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import REPO_ROOT


@pytest.mark.timeout(300)
def test_wheel_holds_only_the_fedvru_namespace(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(REPO_ROOT)],
        check=True, capture_output=True, timeout=240,
    )
    (wheel,) = tmp_path.glob("fedvru-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {name.split("/")[0] for name in names if not name.startswith("fedvru-")}
    assert top_level == {"fedvru"}
    for module in ("proto/federation_pb2.py", "proto/fedvru/v1/federation.proto", "server/service.py",
                   "client/agent.py", "common/codec.py", "common/data/windows.py", "common/models/social_lstm.py",
                   "common/training/local.py", "perception/__init__.py"):
        assert f"fedvru/{module}" in names
    assert not any("/tests/" in name or name.startswith("tests/") for name in names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "fedvru = fedvru.common.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
