from concord.cli.entry import entry

entry()
