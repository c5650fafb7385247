from concord.entry import entry

entry()
