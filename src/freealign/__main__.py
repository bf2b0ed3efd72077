"""``python -m freealign``: the command line."""

import sys

from freealign.cli import main

sys.exit(main())
