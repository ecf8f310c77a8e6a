"""``python -m flows.grid``: see :mod:`flows.grid.cli`."""

import sys

from flows.grid.cli import main

sys.exit(main())
