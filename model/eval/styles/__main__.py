"""``python -m model.eval.styles``: ``styles.cli.main``."""

import sys

from model.eval.styles.cli import main

sys.exit(main())
