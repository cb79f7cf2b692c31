"""``python -m ups3s ...`` is ``ups3s ...``."""

import sys

try:
    from .cli import main
except KeyboardInterrupt:            # Ctrl-C while Python imports the command line
    sys.stderr.write("\nups3s: interrupted\n")
    sys.exit(130)

sys.exit(main())
