"""``python -m torchpref``: the command line."""

import sys

from torchpref.cli import main

sys.exit(main())
