"""``python -m vinejax`` is the ``vinejax`` command."""

import sys

from vinejax.cli import main

sys.exit(main())
