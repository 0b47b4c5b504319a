"""Loading a vehicle's configuration, and its security, pays for no numerical library."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("cv2", "scipy", "torch")


def test_client_config_and_security_import_no_opencv_scipy_or_torch() -> None:
    probe = "import sys, fedvru.client.config, fedvru.client.security; print(sorted(m for m in {heavy} if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", probe.format(heavy=HEAVY)], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
