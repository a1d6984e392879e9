"""``python -m optcal`` is the ``optcal`` command."""

import sys

from .cli import main

sys.exit(main())
