"""``python -m mpc_needle`` is the same as the ``mpc-needle`` command."""

import sys

from .cli import main

if __name__ == "__main__":  # importing the module (the API reference does) runs nothing
    sys.exit(main())
