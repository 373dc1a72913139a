"""Checks of a loaded config that need driver-side parsers (register maps, calibration files):
run by `cellctl check-config` and `cellctl run` before any device is touched."""
from __future__ import annotations

from cellctl.config import Config, ConfigError


def preflight(cfg: Config, source: str = "config") -> None:
    """Raise ConfigError listing every referenced file whose content is invalid."""
    problems: list[str] = []
    if cfg.robot is not None and cfg.robot.type == "modbus":
        from cellctl.drivers.robot.modbus import load_register_map
        try:
            load_register_map(cfg.resolve(cfg.robot.register_map))
        except ConfigError as e:
            problems += [f"{source}: robot.register_map: {m}" for m in e.messages]
        except (OSError, ValueError) as e:
            problems.append(f"{source}: robot.register_map: {e}")
    for i, c in enumerate(cfg.calibration):
        if c.file:
            try:
                from cellctl.calibration.store import load_calibration
                load_calibration(cfg.resolve(c.file))
            except ImportError:
                pass
            except Exception as e:
                problems.append(f"{source}: calibration[{i}].file: {e}")
    if problems:
        raise ConfigError(problems)
