"""``python -m liverfsm`` is the ``liverfsm`` command."""

import sys

from liverfsm.cli import main

sys.exit(main())
