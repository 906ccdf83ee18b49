"""``python -m ssp_gym.cli ...``: the ``ssp-gym`` command without the console script."""

import sys

from ssp_gym.cli import main

sys.exit(main())
