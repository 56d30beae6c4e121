"""``python -m dlojax``: the command line."""

import sys

from dlojax.cli import main

sys.exit(main())
