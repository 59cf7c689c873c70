"""``python -m betop_planner`` is the ``betop`` command."""

import sys

from betop_planner.app.cli import main

sys.exit(main())
