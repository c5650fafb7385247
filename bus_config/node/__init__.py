"""The node runtime every process shares: flags, logging, files, guards, the sans-IO core contract."""
