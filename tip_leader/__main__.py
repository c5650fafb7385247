"""``python -m tip_leader``: see :mod:`tip_leader.process`."""

from bus_config.node.proc import exit_process
from tip_leader.process import main

exit_process(main())
