"""`python -m ctbot.sweep`: see ctbot.sweep.cli."""

import sys

from .cli import main

sys.exit(main())
