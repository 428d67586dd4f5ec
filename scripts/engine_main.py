"""The standalone executable's entry point (scripts/build-executable.sh): the console script's."""

import sys

from server.serving.cli import main

if __name__ == "__main__":
    sys.exit(main())
