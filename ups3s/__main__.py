"""``python -m ups3s ...`` is ``ups3s ...``."""

import sys

from . import run

sys.exit(run())
