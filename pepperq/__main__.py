"""``python -m pepperq``: the same command line as the ``pepperq`` script."""

import sys

from pepperq.cli import main

sys.exit(main())
