"""`python -m evade.cli`."""

import sys

from evade.cli import main

sys.exit(main())
