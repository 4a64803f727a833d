"""`python -m ppjax`: the command line, as the `ppjax` command runs it."""

import sys

from ._cli import main

sys.exit(main())
