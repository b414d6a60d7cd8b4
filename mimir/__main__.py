"""`python -m mimir`: the same as the `mimir` command."""

import sys

from mimir.cli import main

sys.exit(main())
