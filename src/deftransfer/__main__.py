"""``python -m deftransfer``: the command line, as the ``deftransfer`` script (see :mod:`deftransfer.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":  # not when imported (e.g. by pytest's doctest collection)
    sys.exit(main())
