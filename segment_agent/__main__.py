import sys

from segment_agent.process import main

sys.exit(main())
