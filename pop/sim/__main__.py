import sys

from pop.sim.cli import main

sys.exit(main())
