"""``python -m pop.cli ...``: the ``pop`` command."""

import sys

from pop.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
