"""``python -m ups3s ...`` is ``ups3s ...``."""

import sys

from .cli import main

sys.exit(main())
