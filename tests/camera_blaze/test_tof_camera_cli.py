"""Bad input to the simulated camera's command line: exit 2 with a clear message, nothing served."""
from __future__ import annotations

import pytest

from cellctl.drivers.sim.tof_camera import main


def test_world_that_is_neither_file_nor_address(capsys, world_config):
    assert main(["--host", "127.0.0.1", "--serial", "X1", "--config", str(world_config),
                 "--world", "no-such-file-or-port"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_config_with_unknown_key(capsys, tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("sim:\n  camera:\n    widht: 320\n")
    assert main(["--config", str(p)]) == 2
    assert "widht" in capsys.readouterr().err


def test_address_not_on_any_interface(capsys, world_config):
    pytest.importorskip("gi")
    assert main(["--host", "192.0.2.77", "--serial", "X1", "--config", str(world_config)]) == 2
    assert "not assigned" in capsys.readouterr().err


def test_address_already_serving_a_camera(capsys, shared_fake, world_config):
    assert main(["--host", "127.0.0.31", "--serial", "X1", "--config", str(world_config)]) == 2
    assert "in use" in capsys.readouterr().err


def test_serial_too_long(capsys, world_config):
    assert main(["--serial", "A" * 16, "--config", str(world_config)]) == 2
    assert "serial" in capsys.readouterr().err
