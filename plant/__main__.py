import sys

from plant.process import main

sys.exit(main())
