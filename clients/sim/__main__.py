import sys

from clients.sim.cli import main

sys.exit(main())
