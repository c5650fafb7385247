"""``python -m recorder``: see :mod:`recorder.process`."""

import sys

from recorder.process import main

sys.exit(main())
