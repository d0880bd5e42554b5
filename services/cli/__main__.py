"""``python -m services.cli``: the `groove` command, for a checkout that is not installed
(the experiments run a training tree's own code this way)."""

import sys

from services.cli import main

sys.exit(main())
