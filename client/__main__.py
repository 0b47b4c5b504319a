"""``python -m fedvru.client`` is ``fedvru client``."""

import sys

from fedvru.common.cli import main

sys.exit(main(["client", *sys.argv[1:]]))
