"""python -m tlnet == the tlnet command."""

import sys

from .cli import main

sys.exit(main())
