"""`python -m drc` runs the `drc` command line (for environments without the console script)."""

import sys

from drc.cli import main

sys.exit(main())
