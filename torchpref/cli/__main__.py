"""``python -m torchpref.cli``: the ``torchpref`` command."""

import sys

from . import main

sys.exit(main())
