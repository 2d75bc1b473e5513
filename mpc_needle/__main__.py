"""``python -m mpc_needle`` is the same as the ``mpc-needle`` command."""

import sys

from .cli import main

sys.exit(main())
