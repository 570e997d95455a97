"""``python -m jaxplan.cli``: what the ``jaxplan`` console script runs."""

import sys

from jaxplan.cli import main

sys.exit(main())
