"""``python -m pop_cli ...``: the ``pop`` command."""

import sys

from pop_cli.main import main

if __name__ == "__main__":
    sys.exit(main())
