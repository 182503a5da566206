"""`python -m deeprig_lite ...` is the `deeprig-lite` command line."""

import sys

from .cli import main

sys.exit(main())
