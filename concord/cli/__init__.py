"""The ``concord`` command line: parsing, the commands, their output, bad input as one line and exit 2."""
