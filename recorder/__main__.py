"""``python -m recorder``: see :mod:`recorder.process`."""

from bus_config.node.proc import exit_process
from recorder.process import main

exit_process(main())
