"""``python -m paintlab.cli``: the same as the ``paintlab`` command."""

import sys

from paintlab.cli import main

sys.exit(main())
