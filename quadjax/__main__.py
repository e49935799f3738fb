"""``python -m quadjax``: the command line (:mod:`quadjax.cli`)."""

import sys

from quadjax.cli import main

sys.exit(main())
