"""``python -m mde``: the same CLI as the ``mde`` command."""

import sys

from mde.cli import main

sys.exit(main())
