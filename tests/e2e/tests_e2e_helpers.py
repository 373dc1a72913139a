"""Helpers shared by the e2e tests (not fixtures)."""
import socket

import pytest


def ensure_free_ur_host(host: str) -> None:
    """Skip when another process holds the fixed UR ports on this loopback address."""
    for port in (30004, 29999, 30003):
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
            except OSError:
                pytest.skip(f"UR ports on {host} are taken by another process")
