"""``python -m sitl``: run the Hover SITL (see ``python -m sitl --help``)."""

import sys

from sitl.runner import main

if __name__ == "__main__":
    sys.exit(main())
