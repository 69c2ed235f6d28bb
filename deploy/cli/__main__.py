"""``python -m deploy.cli``: the ``triseek`` command."""

import sys

from deploy.cli import main

sys.exit(main())
