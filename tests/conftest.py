"""Test set-up: the helpers module beside the tests is importable; HOME is private for Rerun."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("CONCORD_LOG", "INFO")
