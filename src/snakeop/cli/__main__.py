"""``python -m snakeop.cli``: the same as the ``snakeop`` command."""

import sys

from snakeop.cli import main

sys.exit(main())
