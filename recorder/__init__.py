"""The recorder: every bus message to MCAP, Rerun streaming, replay and figures."""

import importlib.util

RERUN_MISSING = "the Rerun SDK is not installed: pip install 'concord[viz]' (or the dev extra; an image: EXTRAS=viz)"


def rerun_missing() -> bool:
    """Whether the ``viz`` extra (rerun-sdk), which live streaming and replay need, is absent."""
    return importlib.util.find_spec("rerun") is None
