"""``python -m cli``: the ``quaketag`` command."""

import sys

from cli.main import main

sys.exit(main())
