"""``python -m tcmrl``: the same command line as ``tcmrl``."""

import sys

from tcmrl.cli import main

sys.exit(main())
