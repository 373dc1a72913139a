"""Helpers shared by the e2e tests (not fixtures)."""
import pytest

from cellctl.simcell import ur_ports_free


def ensure_free_ur_host(host: str) -> None:
    """Skip when another process holds the fixed UR ports on this loopback address."""
    if not ur_ports_free(host):
        pytest.skip(f"UR ports on {host} are taken by another process")
