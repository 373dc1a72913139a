"""Hand-eye datasets on disk: the project's layout (written by ``cellctl calibrate collect``) and
the franka-handeye capture layout, read as is.

Project layout::

    DIR/board.yaml             {type: charuco, squares_x, squares_y, square_length, marker_length, dictionary}
    DIR/intrinsics.json        optional {"width","height","fx","fy","cx","cy","dist":[k1,k2,p1,p2,k3]}
    DIR/samples/<name>/image.png
    DIR/samples/<name>/pose.json   {"T_base_tool": 4x4 row-major, metres}

franka-handeye layout::

    DIR/config/calibration_board_parameters.yaml   {board_size: [x, y], square_length, marker_length}
    DIR/captured-data/pose_XX/image.png
    DIR/captured-data/pose_XX/data.json  {"O_T_EE": 16 numbers row-major, "camera_intrinsics": 3x3,
                                          "dist_coeffs": [5]}
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from cellctl.frame import Intrinsics
from cellctl.geometry import T_from_json, T_to_json

from .targets import BoardSpec, TargetError, load_board

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    """A dataset directory is missing parts or holds invalid files."""


@dataclass
class Sample:
    """One robot pose with its image (loaded on demand)."""

    name: str
    image_path: Path
    T_base_tool: np.ndarray

    def image(self) -> np.ndarray:
        img = cv2.imread(str(self.image_path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"{self.image_path}: cannot read image")
        return img


@dataclass
class Dataset:
    root: Path
    board: BoardSpec
    samples: list[Sample]
    intrinsics: Intrinsics | None = None
    layout: str = "cellctl"
    meta: dict = field(default_factory=dict)
    rejected: list[dict] = field(default_factory=list)   # sample folders not loaded: {"sample", "reasons"}


def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{p}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: not valid JSON: {e}") from None


def _pose_from(d: dict, where: Path) -> np.ndarray:
    try:
        if "T_base_tool" in d:
            return T_from_json(d["T_base_tool"], rounded=True, where=str(where))
        if "O_T_EE" in d:
            v = np.asarray(d["O_T_EE"], dtype=float).reshape(-1)
            if v.size != 16:
                raise ValueError("O_T_EE must hold 16 numbers")
            return T_from_json(v.reshape(4, 4), rounded=True, where=str(where))
    except (ValueError, TypeError) as e:
        raise DatasetError(f"{where}: bad robot pose: {e}") from None
    raise DatasetError(f"{where}: no robot pose (T_base_tool)")


MAX_REACH_M = 100.0         # a robot position farther from the base is a unit error (mm given for m)
UNIT_HINT = "not in metres (T_base_tool translations are metres)"


def _checked_units(T: np.ndarray, where: Path) -> np.ndarray:
    d = float(np.linalg.norm(T[:3, 3]))
    if d > MAX_REACH_M:
        raise DatasetError(f"{where}: robot position {d:g} from the base: {UNIT_HINT}")
    return T


def _all_unit_errors(samples: list, rejected: list[dict]) -> bool:
    return not samples and bool(rejected) and all(any(UNIT_HINT in r for r in rj["reasons"]) for rj in rejected)


def load_intrinsics(p: Path) -> Intrinsics:
    try:
        return Intrinsics.from_json(_read_json(p))
    except (ValueError, TypeError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{p}: {e}") from None


def load_dataset(root: str | Path) -> Dataset:
    """Read a dataset directory in either layout (see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    if (root / "board.yaml").exists() or (root / "samples").is_dir():
        return _load_cellctl(root)
    if (root / "captured-data").is_dir():
        return _load_franka(root)
    raise DatasetError(f"{root}: not a dataset (expected board.yaml + samples/, or config/ + captured-data/)")


def _load_cellctl(root: Path) -> Dataset:
    try:
        board = load_board(root / "board.yaml")
    except TargetError as e:
        raise DatasetError(str(e)) from None
    intr = load_intrinsics(root / "intrinsics.json") if (root / "intrinsics.json").exists() else None
    sdir = root / "samples"
    if not sdir.is_dir():
        raise DatasetError(f"{sdir}: samples directory not found")
    dirs = sorted(p for p in sdir.iterdir() if p.is_dir())
    if not dirs:
        raise DatasetError(f"{sdir}: no samples")
    samples, rejected = [], []
    for d in dirs:
        s = _load_sample(d, d / "image.png", d / "pose.json")
        (samples if isinstance(s, Sample) else rejected).append(s)
    if _all_unit_errors(samples, rejected):
        raise DatasetError(f"{sdir}: every robot pose is {UNIT_HINT}: " + rejected[0]["reasons"][0])
    return Dataset(root, board, samples, intr, "cellctl", rejected=rejected)


def _load_sample(d: Path, img: Path, pose: Path) -> Sample | dict:
    """One sample folder: the Sample, or {"sample": name, "reasons": [...]} when it is incomplete."""
    reasons = [f"{f.name} missing" for f in (img, pose) if not f.is_file()]
    if not reasons:
        try:
            return Sample(d.name, img, _checked_units(_pose_from(_read_json(pose), pose), pose))
        except DatasetError as e:
            reasons.append(str(e).replace(f"{pose}: ", f"{pose.name}: "))
    log.warning("sample %s left out: %s", d.name, ", ".join(reasons))
    return {"sample": d.name, "reasons": reasons}


def _load_franka(root: Path) -> Dataset:
    bfile = root / "config" / "calibration_board_parameters.yaml"
    if not bfile.exists():
        raise DatasetError(f"{bfile}: board file not found")
    try:
        bd = yaml.safe_load(bfile.read_text()) or {}
        bd.setdefault("type", "charuco")
        bd.setdefault("dictionary", None)          # not in the file: found from the images
        board = BoardSpec.from_dict(bd)
    except (yaml.YAMLError, TargetError) as e:
        raise DatasetError(f"{bfile}: {e}") from None
    samples, rejected, intr = [], [], None
    for d in sorted(p for p in (root / "captured-data").iterdir() if p.is_dir()):
        img, js = d / "image.png", d / "data.json"
        s = _load_sample(d, img, js)
        if not isinstance(s, Sample):
            rejected.append(s)
            continue
        samples.append(s)
        data = _read_json(js)
        if intr is None and "camera_intrinsics" in data:
            K = np.asarray(data["camera_intrinsics"], dtype=float).reshape(3, 3)
            im = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
            if im is None:
                raise DatasetError(f"{img}: cannot read image")
            dist = data.get("dist_coeffs")
            intr = Intrinsics(im.shape[1], im.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                              tuple(float(v) for v in np.ravel(dist)) if dist is not None else None)
    if not samples and not rejected:
        raise DatasetError(f"{root / 'captured-data'}: no samples (pose_XX/image.png + data.json)")
    if _all_unit_errors(samples, rejected):
        raise DatasetError(f"{root / 'captured-data'}: every robot pose is {UNIT_HINT}: " + rejected[0]["reasons"][0])
    ref = root / "calibration_result_by_author.json"
    meta = {"author_result": str(ref)} if ref.exists() else {}
    return Dataset(root, board, samples, intr, "franka", meta, rejected)


# ---------------------------------------------------------------- writing (cellctl layout)
def read_images(dataset: Dataset) -> tuple[Dataset, list, list[str]]:
    """Read every sample's image: (the dataset with only the readable samples, their images in
    the same order, the names of the samples whose image could not be read)."""
    from dataclasses import replace

    samples, images, unreadable = [], [], []
    for s in dataset.samples:
        try:
            images.append(s.image())
            samples.append(s)
        except DatasetError:
            unreadable.append(s.name)
    return replace(dataset, samples=samples), images, unreadable


def write_board(root: str | Path, spec: BoardSpec) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "board.yaml").write_text(yaml.safe_dump(spec.to_dict(), sort_keys=False))


def write_intrinsics(root: str | Path, intr: Intrinsics) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "intrinsics.json").write_text(json.dumps(intr.to_json(), indent=1))


def write_sample(root: str | Path, name: str, image: np.ndarray, T_base_tool: np.ndarray, **extra) -> Path:
    """Write samples/<name>/image.png and pose.json (plus any JSON-able extras in pose.json)."""
    d = Path(root) / "samples" / name
    d.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(d / "image.png"), np.asarray(image)):
        raise DatasetError(f"{d / 'image.png'}: cannot write image")
    (d / "pose.json").write_text(json.dumps({"T_base_tool": T_to_json(T_base_tool), **extra}, indent=1))
    return d
