"""``python -m segment_agent``: see :mod:`segment_agent.process`."""

from bus_config.node.proc import exit_process
from segment_agent.process import main

exit_process(main())
