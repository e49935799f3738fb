"""``python -m quadjax``: the command line (:mod:`quadjax.app.cli`)."""

import sys

from quadjax.app.cli import main

sys.exit(main())
