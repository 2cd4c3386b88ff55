"""``python -m armd.teleop``: the same as ``armd-teleop``."""

import sys

from armd.teleop import main

sys.exit(main())
