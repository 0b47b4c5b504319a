"""Start-up pays only for what it uses: a vehicle's configuration and security load no numerical library, a
server without DP no privacy accountant."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("cv2", "scipy", "torch")


def test_client_config_and_security_import_no_opencv_scipy_or_torch() -> None:
    probe = "import sys, fedvru.client.config, fedvru.client.security; print(sorted(m for m in {heavy} if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", probe.format(heavy=HEAVY)], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_a_server_without_dp_loads_no_privacy_accountant_scipy_or_opencv() -> None:
    """dp-accounting (with SciPy's signal and stats packages) is over a second of the server's start-up."""
    probe = "import sys, fedvru.server.app; print(sorted(m for m in ('dp_accounting', 'scipy', 'cv2') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_the_cli_and_a_detector_import_no_onnx_or_onnxruntime() -> None:
    """onnx and onnxruntime load only when a model runs on onnxruntime: not for --help, not for OpenCV's detectors."""
    probe = (
        "import sys, fedvru.common.cli, fedvru.perception.cli, fedvru.perception.detection, fedvru.server.app; "
        "print(sorted(m for m in ('onnx', 'onnxruntime') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_a_commands_modules_are_imported_without_collections_and_then_frozen() -> None:
    """The objects torch's import builds are never garbage: no full collection walks them, during the import or
    after (importing the server's modules otherwise runs 3 full and 32 middle-generation collections)."""
    probe = (
        "import gc, sys; from fedvru.common.cli import build_parser; before = [s['collections'] for s in gc.get_stats()]; "
        "build_parser('server'); after = [s['collections'] for s in gc.get_stats()]; "
        "print('torch' in sys.modules, after[1:] == before[1:], gc.isenabled(), gc.get_freeze_count() > 100_000)"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["True"] * 4
