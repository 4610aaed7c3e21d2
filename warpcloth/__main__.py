"""``python -m warpcloth``: the command line, as the ``warpcloth`` script."""

import sys

from .apps.cli import main

sys.exit(main())
