"""``python -m services COMMAND ...`` is the ``tubempc`` command."""

import sys

from .cli import main

sys.exit(main())
