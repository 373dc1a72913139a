"""Modbus robot tests: the Han's arm property checks (tests/hans/arm_properties.py) importable here."""
from __future__ import annotations

import sys
from pathlib import Path

HANS_TESTS = str(Path(__file__).resolve().parents[1] / "hans")
if HANS_TESTS not in sys.path:
    sys.path.insert(0, HANS_TESTS)
