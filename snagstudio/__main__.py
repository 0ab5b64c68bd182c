"""``python -m snagstudio``: the same as the ``snagstudio`` command."""

import sys

from snagstudio.cli import main

sys.exit(main())
