import sys

from server.serving.cli import main

sys.exit(main())
