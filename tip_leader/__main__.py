import sys

from tip_leader.process import main

sys.exit(main())
