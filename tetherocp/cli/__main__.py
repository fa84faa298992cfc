"""``python -m tetherocp.cli``: the ``tetherocp`` command (:func:`tetherocp.cli.main`)."""

import sys

from tetherocp.cli import main

if __name__ == "__main__":
    sys.exit(main())
