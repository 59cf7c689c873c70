"""``python -m betop_planner`` is the ``betop`` command."""

import sys

from betop_planner.cli import main

sys.exit(main())
