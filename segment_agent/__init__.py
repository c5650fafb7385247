"""A segment agent: the consensus law of eq. 3-4 and the per-segment process."""
