from concord.cli import entry

entry()
