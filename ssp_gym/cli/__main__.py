"""``python -m ssp_gym.cli ...``: the ``ssp-gym`` command without the console script."""

import sys

from ssp_gym.cli import main

if __name__ == "__main__":  # not when imported (the docs build imports every module)
    sys.exit(main())
