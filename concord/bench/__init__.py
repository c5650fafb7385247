"""``concord bench``: figures and JSON, not tests (docs/results.md)."""
