"""``python -m fedvru.server`` is ``fedvru server``."""

import sys

from fedvru.common.cli import main

sys.exit(main(["server", *sys.argv[1:]]))
