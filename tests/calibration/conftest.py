"""Shared fixtures for the calibration tests: small synthetic datasets rendered with the sim board."""
from __future__ import annotations

import pytest

from cellctl.calibration.synthetic import make_synthetic_dataset
from cellctl.frame import Intrinsics

SMALL_INTR = Intrinsics(640, 480, 575.0, 574.0, 322.0, 239.0, (-0.12, 0.09, 0.0006, -0.0004, -0.02))


@pytest.fixture(scope="session")
def eih_dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("eih")
    truth = make_synthetic_dataset(d, "eye-in-hand", n=12, seed=3, intr=SMALL_INTR, write_intrinsics_file=True)
    return d, truth


@pytest.fixture(scope="session")
def eth_dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("eth")
    truth = make_synthetic_dataset(d, "eye-to-hand", n=14, seed=4, intr=SMALL_INTR, write_intrinsics_file=False)
    return d, truth
