import os
import sys

from plant.process import main

code = main()
# The session is closed and the figures are out: leave without the interpreter's teardown,
# which can abort in the zenoh binding's native threads and hide the exit code.
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)
