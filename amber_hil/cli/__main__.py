"""`python -m amber_hil.cli` is `amber-hil`."""

import sys

from amber_hil.cli import main

sys.exit(main())
