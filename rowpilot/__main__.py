"""``python -m rowpilot`` is ``rowpilot``."""

import sys

from rowpilot.cli import main

sys.exit(main())
