"""Calibration result store: one YAML file per camera calibration, and the loader the daemon uses.

File content (metres, row-major 4x4)::

    mode: eye-to-hand | eye-in-hand
    T_base_camera: 4x4        (eye-to-hand)  or  T_tool_camera: 4x4  (eye-in-hand)
    T_tool_target / T_base_target: 4x4
    method, residuals, uncertainty, date (ISO 8601 UTC), camera_serial, robot, samples_used,
    intrinsics {width, height, fx, fy, cx, cy, dist}
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from cellctl.geometry import T_from_json, T_to_json

FORMAT_VERSION = 1


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable or invalid."""


@dataclass
class CalibrationResult:
    """A stored hand-eye calibration. ``T`` is T_base_camera (eye-to-hand) or T_tool_camera
    (eye-in-hand), 4x4 metres; ``T_target`` the board transform solved with it."""

    mode: str
    T: np.ndarray
    T_target: np.ndarray | None = None
    method: str = ""
    residuals: dict = field(default_factory=dict)
    uncertainty: dict = field(default_factory=dict)
    date: str = ""
    camera_serial: str | None = None
    robot: str | None = None
    samples_used: int = 0
    intrinsics: dict | None = None
    path: Path | None = None

    @property
    def T_name(self) -> str:
        return "T_tool_camera" if self.mode == "eye-in-hand" else "T_base_camera"

    @property
    def T_target_name(self) -> str:
        return "T_base_target" if self.mode == "eye-in-hand" else "T_tool_target"

    def is_valid_for(self, camera_serial: str | None = None, *, mode: str | None = None, min_samples: int = 3,
                     max_translation_mm_rms: float | None = None) -> bool:
        """True when this calibration may be used for the camera: serial matches (when both are
        known), mode matches (when given), enough samples, residual within the limit (when given)."""
        return not self.problems(camera_serial, mode=mode, min_samples=min_samples,
                                 max_translation_mm_rms=max_translation_mm_rms)

    def problems(self, camera_serial: str | None = None, *, mode: str | None = None, min_samples: int = 3,
                 max_translation_mm_rms: float | None = None) -> list[str]:
        """Why this calibration may not be used (empty list = valid)."""
        out = []
        if camera_serial and self.camera_serial and str(camera_serial) != str(self.camera_serial):
            out.append(f"calibration is for camera {self.camera_serial!r}, not {camera_serial!r}")
        if mode and mode != self.mode:
            out.append(f"calibration mode is {self.mode}, expected {mode}")
        if self.samples_used < min_samples:
            out.append(f"only {self.samples_used} samples (need {min_samples})")
        tr = self.residuals.get("translation_mm_rms")
        if max_translation_mm_rms is not None and tr is not None and tr > max_translation_mm_rms:
            out.append(f"translation residual {tr:.2f} mm rms above {max_translation_mm_rms} mm")
        return out

    def to_dict(self) -> dict:
        d = {"format": FORMAT_VERSION, "mode": self.mode, self.T_name: T_to_json(self.T)}
        if self.T_target is not None:
            d[self.T_target_name] = T_to_json(self.T_target)
        d.update(method=self.method, residuals=self.residuals, uncertainty=self.uncertainty,
                 date=self.date or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                 camera_serial=self.camera_serial, robot=self.robot, samples_used=int(self.samples_used))
        if self.intrinsics is not None:
            d["intrinsics"] = self.intrinsics
        return d


def _plain(o):
    """numpy scalars/arrays -> plain Python for YAML."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    return o


def save_calibration(result: CalibrationResult, path: str | Path) -> Path:
    """Write the result YAML (atomically: temp file + rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(yaml.safe_dump(_plain(result.to_dict()), sort_keys=False, default_flow_style=None))
    tmp.replace(p)
    return p


def load_calibration(path: str | Path) -> CalibrationResult:
    """Read and validate a calibration YAML. Raises CalibrationFileError naming the problem."""
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise CalibrationFileError(f"{p}: calibration file not found") from None
    except (OSError, yaml.YAMLError) as e:
        raise CalibrationFileError(f"{p}: cannot read calibration: {e}") from None
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{p}: calibration file must hold a mapping")
    mode = d.get("mode")
    if mode not in ("eye-in-hand", "eye-to-hand"):
        raise CalibrationFileError(f"{p}: mode must be eye-in-hand or eye-to-hand, got {mode!r}")
    key = "T_tool_camera" if mode == "eye-in-hand" else "T_base_camera"
    tkey = "T_base_target" if mode == "eye-in-hand" else "T_tool_target"
    if key not in d:
        raise CalibrationFileError(f"{p}: {mode} calibration needs {key}")
    try:
        T = T_from_json(d[key])
        Tt = T_from_json(d[tkey]) if d.get(tkey) is not None else None
    except (ValueError, TypeError) as e:
        raise CalibrationFileError(f"{p}: {key}: {e}") from None
    try:
        n = int(d.get("samples_used", 0))
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{p}: samples_used must be an integer") from None
    serial = d.get("camera_serial")
    return CalibrationResult(mode=mode, T=T, T_target=Tt, method=str(d.get("method", "")),
                             residuals=dict(d.get("residuals") or {}), uncertainty=dict(d.get("uncertainty") or {}),
                             date=str(d.get("date", "")), camera_serial=None if serial is None else str(serial),
                             robot=d.get("robot"), samples_used=n, intrinsics=d.get("intrinsics"), path=p)


def result_from_handeye(he, *, camera_serial: str | None = None, robot: str | None = None) -> CalibrationResult:
    """CalibrationResult from a calibration.handeye.HandEyeResult."""
    return CalibrationResult(mode=he.mode, T=he.X, T_target=he.Y, method=he.method, residuals=he.residuals,
                             uncertainty={k: v for k, v in he.uncertainty.items()},
                             date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                             camera_serial=camera_serial, robot=robot, samples_used=he.samples_used,
                             intrinsics=he.intrinsics.to_json())
