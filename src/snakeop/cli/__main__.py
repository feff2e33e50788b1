"""``python -m snakeop.cli``."""

import sys

from snakeop.cli import main

sys.exit(main())
