"""``python -m pijepa_trl``: the ``pijepa`` console script (see :mod:`pijepa_trl.cli`)."""

import sys

from pijepa_trl.cli import main

if __name__ == "__main__":
    sys.exit(main())
