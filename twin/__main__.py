"""``python -m twin``: the command line entry point (a shim; the core never imports the CLI)."""

import sys

from twin.cli import main

sys.exit(main())
