"""``python -m sim3fit.cli``: the same as the ``sim3fit`` command."""

import sys

from . import main

sys.exit(main())
