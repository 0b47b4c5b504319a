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
