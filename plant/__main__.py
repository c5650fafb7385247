"""``python -m plant``: see :mod:`plant.process`."""

from bus_config.node.proc import exit_process
from plant.process import main

exit_process(main())
