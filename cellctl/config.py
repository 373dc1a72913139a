"""Cell configuration: YAML -> typed, validated models. Errors name the file, key path and line.

Everything is checked here, before any device is touched. Units: metres, radians, seconds,
unless a key's name says otherwise (``*_deg``, ``*_mm``).
"""
from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class ConfigError(Exception):
    """A config file is missing, unreadable or invalid. ``messages`` holds one line per problem."""

    def __init__(self, messages: list[str]):
        self.messages = messages
        super().__init__("\n".join(messages))


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
Matrix4 = Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]


def _check_rigid(T: list[list[float]]) -> list[list[float]]:
    from cellctl.geometry import T_from_json
    return T_from_json(T, rounded=True, where="config transform").tolist()


# ---------------------------------------------------------------- cell, bus, journal
class CellConfig(Strict):
    id: str = Field("sim1", pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="cell id used in zenoh keys")


class BusConfig(Strict):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    status_period: float = Field(0.5, gt=0, le=1.0, description="status publish period, s (<= 1 s)")
    max_request_bytes: int = Field(65536, ge=256, le=16 * 1024 * 1024)


class JournalConfig(Strict):
    path: str = Field("var/journal.sqlite", min_length=1)


class TimeoutsConfig(Strict):
    connecting: float = Field(60.0, gt=0)
    acquiring: float = Field(15.0, gt=0)
    perceiving: float = Field(60.0, gt=0)
    executing: float = Field(300.0, gt=0)
    calibrating: float = Field(3600.0, gt=0)
    paused: float = Field(3600.0, gt=0)


# ---------------------------------------------------------------- cameras
class BlazeAravisConfig(Strict):
    type: Literal["blaze_aravis"]
    serial: str | None = None
    user_id: str | None = None
    address: str | None = Field(None, description="camera IP; found by discovery otherwise")
    interface_address: str | None = Field(None, description="local NIC address for discovery")
    operating_mode: Literal["ShortRange", "LongRange"] | None = None
    exposure_us: float | None = Field(None, gt=0, le=1e6)
    confidence_threshold: int | None = Field(None, ge=0, le=65535)
    depth_min_mm: float | None = Field(None, ge=0)
    depth_max_mm: float | None = Field(None, gt=0)
    frame_rate: float | None = Field(None, gt=0, le=120)
    packet_size: int | None = Field(None, ge=576, le=9000)
    components: list[Literal["range", "intensity", "confidence"]] = Field(default_factory=lambda: ["range", "intensity", "confidence"])
    intrinsics: dict[str, Any] | None = Field(None, description="override {width,height,fx,fy,cx,cy}")
    timeout: float = Field(5.0, gt=0)
    trigger: Literal["software", "free_run"] = Field("software", description="software: one frame per capture; "
                                                     "free_run: stream at frame_rate, capture takes the next frame")
    min_confidence: int | None = Field(None, ge=0, le=65535,
                                       description="driver-side filter: pixels with lower confidence are invalid")
    max_invalid_fraction: float = Field(0.95, gt=0, le=1.0,
                                        description="frames with more invalid pixels are flagged")
    buffers: int = Field(8, ge=2, le=64, description="stream buffers")
    multipart: bool | None = Field(None, description="GevSCCFGMultiPartEnable: all components in one "
                                                     "multipart block (device default if unset)")

    @model_validator(mode="after")
    def _identity(self):
        if not (self.serial or self.user_id or self.address):
            raise ValueError("give at least one of serial, user_id, address")
        if not self.components:
            raise ValueError("components must name at least one of range, intensity, confidence")
        if len(set(self.components)) != len(self.components):
            raise ValueError("components lists a component twice")
        if self.depth_min_mm is not None and self.depth_max_mm is not None and self.depth_min_mm >= self.depth_max_mm:
            raise ValueError("depth_min_mm must be below depth_max_mm")
        if self.intrinsics is not None:
            from cellctl.frame import Intrinsics
            Intrinsics.from_json(self.intrinsics)
        return self


def _check_intrinsics_dict(v):
    """An intrinsics override must be a valid {width,height,fx,fy,cx,cy[,dist]} mapping."""
    if v is not None:
        from cellctl.frame import Intrinsics
        Intrinsics.from_json(v)
    return v


_FeatureValue = Union[bool, int, float, str]
# pixel formats the structured-light drivers convert (cellctl.drivers.camera.structured_light)
SL_PIXEL_FORMATS = ("Coord3D_ABC32f", "Coord3D_ABC32f_Planar", "Coord3D_ABC16", "Coord3D_ABC16_Planar",
                    "Coord3D_C16", "Coord3D_C32f", "Coord3D_C8")


class XtionConfig(Strict):
    type: Literal["xtion_openni2"]
    uri: str | None = Field(None, description="OpenNI2 device URI; 'Dummy' for the test device; first device if unset")
    library_path: str = "/usr/lib/x86_64-linux-gnu"
    color: bool = True
    register_depth_to_color: bool = True
    mirror: bool = False
    depth_mode: Annotated[list[int], Field(min_length=3, max_length=3)] | None = Field(
        None, description="[width, height, fps] of the depth stream; the device default if unset")
    color_mode: Annotated[list[int], Field(min_length=3, max_length=3)] | None = Field(
        None, description="[width, height, fps] of the color stream; the device default if unset")
    fov_deg: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [58.0, 45.0],
        description="[horizontal, vertical] field of view, deg, used when the device does not report it")
    intrinsics: dict[str, Any] | None = Field(None, description="override {width,height,fx,fy,cx,cy}")
    max_invalid_fraction: float = Field(0.95, ge=0, le=1, description="flag frames with more invalid pixels")
    timeout: float = Field(5.0, gt=0)

    @field_validator("intrinsics")
    @classmethod
    def _intr(cls, v):
        return _check_intrinsics_dict(v)

    @field_validator("fov_deg")
    @classmethod
    def _fov(cls, v):
        if not all(0 < a < 180 for a in v):
            raise ValueError("field of view angles must be in (0, 180) deg")
        return v


class GenICam3DConfig(Strict):
    type: Literal["genicam3d_aravis"]
    serial: str | None = None
    user_id: str | None = Field(None, description="DeviceUserID")
    address: str | None = Field(None, description="camera IP; found by discovery otherwise")
    pixel_format: Literal[SL_PIXEL_FORMATS] = Field("Coord3D_ABC32f", description="PixelFormat of the range data")
    components: list[Literal["intensity", "range", "confidence"]] | None = Field(
        None, description="components to enable through ComponentSelector/ComponentEnable (multipart cameras)")
    multipart: bool = Field(False, description="switch the camera to GigE Vision multipart transfer")
    features: dict[str, _FeatureValue] = Field(
        default_factory=dict, description="GenICam features written in order at configure, e.g. ExposureTime")
    packet_size: int | None = Field(None, ge=576, le=9000, description="GigE Vision packet size, bytes")
    timeout: float = Field(5.0, gt=0)
    intrinsics: dict[str, Any] | None = Field(None, description="override {width,height,fx,fy,cx,cy}")
    max_invalid_fraction: float = Field(0.95, ge=0, le=1, description="flag frames with more invalid pixels")

    @field_validator("intrinsics")
    @classmethod
    def _intr(cls, v):
        return _check_intrinsics_dict(v)

    @model_validator(mode="after")
    def _identity(self):
        if not (self.serial or self.user_id or self.address):
            raise ValueError("give at least one of serial, user_id, address")
        if self.components is not None and "range" not in self.components:
            raise ValueError("components must include range")
        return self


class GenTLConfig(Strict):
    type: Literal["gentl"]
    cti: str = Field(..., min_length=1, description="path of the GenTL producer .cti")
    serial: str | None = None
    index: int = Field(0, ge=0, description="device index when no serial is given")
    pixel_format: str | None = Field(None, description="PixelFormat to set (2D or Coord3D); the device's if unset")
    components: list[Literal["intensity", "range", "confidence"]] | None = Field(
        None, description="components to enable through ComponentSelector/ComponentEnable")
    mono_as: Literal["depth", "intensity"] = Field(
        "depth", description="a plain Mono8/Mono16 image (no Coord3D part) is depth x depth_scale_m, or intensity")
    features: dict[str, _FeatureValue] = Field(default_factory=dict, description="GenICam features written at configure")
    timeout: float = Field(5.0, gt=0)
    depth_scale_m: float = Field(0.001, gt=0, description="metres per depth unit")
    intrinsics: dict[str, Any] | None = None
    max_invalid_fraction: float = Field(0.95, ge=0, le=1, description="flag frames with more invalid pixels")

    @field_validator("intrinsics")
    @classmethod
    def _intr(cls, v):
        return _check_intrinsics_dict(v)


class ReplayConfig(Strict):
    type: Literal["replay"]
    path: str = Field(..., min_length=1, description="directory of depth PNG (mm) / PLY / PCD frames")
    loop: bool = True
    intrinsics: dict[str, Any] | None = None
    depth_scale_m: float = Field(0.001, gt=0, description="metres per depth PNG unit")
    intrinsics_file: str = Field("intrinsics.json", min_length=1, description="in the directory")
    extrinsics_file: str = Field("extrinsics.json", min_length=1, description="in the directory, optional")
    extrinsics_key: str = Field("T_base_camera", min_length=1, description="key of the 4x4 in extrinsics_file")
    cloud_units: Literal["m", "mm", "auto"] = Field("auto", description="units of PLY/PCD files")
    max_invalid_fraction: float = Field(0.95, ge=0, le=1, description="flag frames with more invalid pixels")

    @field_validator("intrinsics")
    @classmethod
    def _intr(cls, v):
        return _check_intrinsics_dict(v)


CameraConfig = Annotated[Union[BlazeAravisConfig, XtionConfig, GenICam3DConfig, GenTLConfig, ReplayConfig],
                         Field(discriminator="type")]


# ---------------------------------------------------------------- robots
class MotionLimits(Strict):
    max_speed_l: float = Field(1.0, gt=0, le=3.0, description="m/s cap for linear moves")
    max_accel_l: float = Field(2.0, gt=0, le=10.0, description="m/s^2")
    max_speed_j: float = Field(1.5, gt=0, le=3.2, description="rad/s")
    max_accel_j: float = Field(3.0, gt=0, le=40.0, description="rad/s^2")


class URConfig(Strict):
    type: Literal["ur_rtde"]
    host: str = "127.0.0.1"
    model: Literal["ur10", "ur10e", "ur5", "ur5e", "ur3", "ur3e"] = "ur10"
    frequency: float | None = Field(None, gt=0, le=500, description="RTDE Hz; model default if unset")
    connect_timeout: float = Field(10.0, gt=0)
    tcp_offset: Vec6 = Field(default_factory=lambda: [0.0] * 6, description="[x,y,z,rx,ry,rz] m / rad")
    payload_kg: float = Field(0.0, ge=0, le=20)
    limits: MotionLimits = Field(default_factory=MotionLimits)
    auto_unlock_protective_stop: bool = False
    unlock_delay: float = Field(5.0, ge=5.0, description="s after a protective stop before unlocking")
    max_auto_unlocks: int = Field(3, ge=0, le=10)
    reconnect_backoff: Vec3 = Field(default_factory=lambda: [0.5, 2.0, 10.0], description="[initial, factor, max] s")


class HansConfig(Strict):
    type: Literal["hans"]
    host: str = "127.0.0.1"
    port: int = Field(10003, ge=1, le=65535)
    robot_id: int = Field(0, ge=0, le=1, description="arm on the box: 0, or 1 for the second arm of an S30")
    tcp_name: str = Field("TCP", pattern=r"^[A-Za-z0-9_]{1,32}$")
    ucs_name: str = Field("Base", pattern=r"^[A-Za-z0-9_]{1,32}$")
    connect_timeout: float = Field(5.0, gt=0)
    reply_timeout: float = Field(2.0, gt=0, le=30, description="s to wait for one command reply")
    enable_timeout: float = Field(10.0, gt=0, description="s from GrpPowerOn to StandBy")
    move_timeout: float = Field(300.0, gt=0, description="s a blocking move may take")
    blend_radius_mm: float = Field(0.0, ge=0, le=500)
    limits: MotionLimits = Field(default_factory=MotionLimits)
    poll_period: float = Field(0.02, gt=0, le=1.0)


class ModbusRobotConfig(Strict):
    type: Literal["modbus"]
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    device_id: int = Field(1, ge=0, le=247)
    register_map: str = Field(..., min_length=1, description="YAML register map file (relative: to the config file)")
    limits: MotionLimits = Field(default_factory=MotionLimits)
    timeout: float = Field(2.0, gt=0, description="s to wait for one Modbus reply")
    poll_period: float = Field(0.02, gt=0, le=1.0, description="s between status reads while waiting")


RobotConfig = Annotated[Union[URConfig, HansConfig, ModbusRobotConfig], Field(discriminator="type")]


# ---------------------------------------------------------------- grippers
class URToolIOConfig(Strict):
    type: Literal["ur_tool_io"]
    output: int = Field(0, ge=0, le=1, description="tool digital output driving the vacuum")
    vacuum_sensor_input: int | None = Field(None, ge=0, le=1, description="tool digital input: vacuum ok")
    settle_time: float = Field(0.3, ge=0, le=5, description="s to wait after switching")


class RobotiqConfig(Strict):
    type: Literal["robotiq_rtu"]
    port: str = Field(..., min_length=1, description="serial device or socket://host:port")
    baudrate: Literal[9600, 19200, 38400, 57600, 115200] = 115200
    device_id: int = Field(9, ge=1, le=247)
    speed: int = Field(255, ge=0, le=255)
    force: int = Field(150, ge=0, le=255)
    activation_timeout: float = Field(10.0, gt=0)
    timeout: float = Field(5.0, gt=0, description="s a finger motion may take")
    reply_timeout: float = Field(0.5, gt=0, le=10, description="s to wait for one Modbus reply")
    poll_period: float = Field(0.02, gt=0, le=1.0)

    @field_validator("port")
    @classmethod
    def _port(cls, v: str) -> str:
        import re
        if "://" in v:
            if re.fullmatch(r"(socket|rfc2217)://[A-Za-z0-9_.\-]+:\d{1,5}", v) or v.startswith(("loop://", "spy://")):
                return v
            raise ValueError("serial URL must be socket://HOST:PORT or rfc2217://HOST:PORT")
        if v.startswith("/") or re.fullmatch(r"COM\d+", v):
            return v
        raise ValueError("port must be a device path (/dev/ttyUSB0), COMn, or socket://HOST:PORT")


GripperConfig = Annotated[Union[URToolIOConfig, RobotiqConfig], Field(discriminator="type")]


# ---------------------------------------------------------------- calibration, safety
class CalibrationConfig(Strict):
    camera: str = Field(..., description="camera name this calibration is for")
    mode: Literal["eye-to-hand", "eye-in-hand"] = "eye-to-hand"
    file: str | None = Field(None, description="calibration result YAML (cellctl calibrate)")
    fixed_T_base_camera: Matrix4 | None = Field(None, description="explicit transform (eye-to-hand)")
    fixed_T_tool_camera: Matrix4 | None = Field(None, description="explicit transform (eye-in-hand)")

    @field_validator("fixed_T_base_camera", "fixed_T_tool_camera")
    @classmethod
    def _rigid(cls, v):
        return None if v is None else _check_rigid(v)


class WorkspaceConfig(Strict):
    min: Vec3 = Field(default_factory=lambda: [-1.3, -1.3, -0.5], description="m, base frame")
    max: Vec3 = Field(default_factory=lambda: [1.3, 1.3, 1.2], description="m, base frame")
    tool_cone_deg: float = Field(180.0, gt=0, le=180.0,
                                 description="max angle between tool z and cone_axis")
    cone_axis: Vec3 = Field(default_factory=lambda: [0.0, 0.0, -1.0])

    @model_validator(mode="after")
    def _order(self):
        if any(a >= b for a, b in zip(self.min, self.max)):
            raise ValueError("workspace min must be below max on every axis")
        if math.hypot(*self.cone_axis) < 1e-9:
            raise ValueError("cone_axis must be non-zero")
        return self


# ---------------------------------------------------------------- tasks
class DepalletizeConfig(Strict):
    drop_pose: Vec6 = Field(default_factory=lambda: [0.0, -0.85, 0.2, 3.14159265, 0.0, 0.0],
                            description="UR-style [x,y,z,rx,ry,rz] tool pose where boxes are released")
    approach_height: float = Field(0.12, gt=0, le=1.0, description="m above the top face")
    lift_height: float = Field(0.25, gt=0, le=1.5, description="m to lift after grasp")
    speed: float = Field(0.8, gt=0, le=3.0, description="m/s transfer speed")
    accel: float = Field(1.5, gt=0, le=10.0)
    approach_speed: float = Field(0.15, gt=0, le=1.0)
    max_boxes: int = Field(200, ge=1, le=10000)
    size_tolerance: float = Field(0.03, gt=0, le=0.2, description="m tolerance on the visible face size")
    home_joints: Vec6 | None = None
    pallet_roi_min: Vec3 | None = Field(None, description="m, base frame: boxes are looked for inside this box only")
    pallet_roi_max: Vec3 | None = None

    @model_validator(mode="after")
    def _roi(self):
        if (self.pallet_roi_min is None) != (self.pallet_roi_max is None):
            raise ValueError("give both pallet_roi_min and pallet_roi_max, or neither")
        if self.pallet_roi_min is not None and any(a >= b for a, b in zip(self.pallet_roi_min, self.pallet_roi_max)):
            raise ValueError("pallet_roi_min must be below pallet_roi_max on every axis")
        return self


class TasksConfig(Strict):
    depalletize: DepalletizeConfig = Field(default_factory=DepalletizeConfig)
    extra: dict[str, dict[str, Any]] = Field(default_factory=dict, description="other task types' settings")


# ---------------------------------------------------------------- simulated cell
class SimBoxesConfig(Strict):
    size: Vec3 = Field(default_factory=lambda: [0.40, 0.30, 0.25], description="L W H, m")
    grid: Annotated[list[int], Field(min_length=2, max_length=2)] = Field(default_factory=lambda: [2, 2])
    layers: int = Field(2, ge=0, le=10)
    gap: float = Field(0.005, ge=0, le=0.1)
    interlock: bool = False


class SimWorldConfig(Strict):
    floor_z: float = -0.5
    pallet_center: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(default_factory=lambda: [0.75, 0.0])
    pallet_size: Vec3 = Field(default_factory=lambda: [0.8, 1.2, 0.144])
    pallet_yaw_deg: float = 0.0
    boxes: SimBoxesConfig = Field(default_factory=SimBoxesConfig)
    grasp_tolerance_mm: float = Field(20.0, gt=0, le=200)
    grasp_tolerance_deg: float = Field(8.0, gt=0, le=90)
    seed: int = 1
    board: "SimBoardConfig | None" = Field(None, description="a calibration board in the world")


class SimBoardConfig(Strict):
    """A ChArUco/chessboard target for calibration in the simulated cell (drivers/sim/board.py):
    fixed in the cell (T_base_board, eye-in-hand) or carried by the tool (T_tool_board, eye-to-hand)."""
    type: Literal["charuco", "chessboard"] = "charuco"
    squares_x: int = Field(7, ge=3, le=40)
    squares_y: int = Field(5, ge=3, le=40)
    square_length: float = Field(0.04, gt=0, le=0.5, description="m")
    marker_length: float = Field(0.03, gt=0, le=0.5, description="m")
    dictionary: str = "DICT_5X5_100"
    T_base_board: Matrix4 | None = None
    T_tool_board: Matrix4 | None = None

    @model_validator(mode="after")
    def _mount(self):
        if (self.T_base_board is None) == (self.T_tool_board is None):
            raise ValueError("give exactly one of T_base_board (fixed) or T_tool_board (carried by the tool)")
        if self.marker_length >= self.square_length:
            raise ValueError("marker_length must be smaller than square_length")
        if self.T_base_board is not None:
            self.T_base_board = _check_rigid(self.T_base_board)
        if self.T_tool_board is not None:
            self.T_tool_board = _check_rigid(self.T_tool_board)
        return self


SimWorldConfig.model_rebuild()


class SimURConfig(Strict):
    host: str = "127.0.0.1"
    model: Literal["ur10", "ur10e"] = "ur10"
    world_port: int = Field(0, ge=0, le=65535, description="world server port; 0 = pick a free one")


class SimCameraConfig(Strict):
    host: str = "127.0.0.1"
    serial: str = "SIMBLAZE01"
    width: int = Field(640, ge=16, le=4096)
    height: int = Field(480, ge=16, le=4096)
    fx: float = Field(520.0, gt=0)
    fy: float = Field(520.0, gt=0)
    cx: float = 319.5
    cy: float = 239.5
    T_base_camera: Matrix4 = Field(default_factory=lambda: [[0.0, -1.0, 0.0, 0.75], [-1.0, 0.0, 0.0, 0.0],
                                                             [0.0, 0.0, -1.0, 1.6], [0.0, 0.0, 0.0, 1.0]])
    noise: bool = True
    T_tool_camera: Matrix4 | None = Field(None, description="eye-in-hand mount: the camera rides on the tool "
                                                          "(T_base_camera = T_base_tool @ T_tool_camera)")

    @field_validator("T_base_camera")
    @classmethod
    def _rigid(cls, v):
        return _check_rigid(v)

    @field_validator("T_tool_camera")
    @classmethod
    def _rigid_tool(cls, v):
        return None if v is None else _check_rigid(v)


class SimConfig(Strict):
    enabled: bool = Field(False, description="cellctl run starts the simulated devices itself")
    world: SimWorldConfig = Field(default_factory=SimWorldConfig)
    ur: SimURConfig = Field(default_factory=SimURConfig)
    camera: SimCameraConfig = Field(default_factory=SimCameraConfig)


# ---------------------------------------------------------------- root
class Config(Strict):
    cell: CellConfig = Field(default_factory=CellConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    journal: JournalConfig = Field(default_factory=JournalConfig)
    timeouts: TimeoutsConfig = Field(default_factory=TimeoutsConfig)
    cameras: dict[str, CameraConfig] = Field(default_factory=dict)
    robot: RobotConfig | None = None
    gripper: GripperConfig | None = None
    calibration: list[CalibrationConfig] = Field(default_factory=list)
    workspace: WorkspaceConfig = Field(default_factory=WorkspaceConfig)
    tasks: TasksConfig = Field(default_factory=TasksConfig)
    sim: SimConfig = Field(default_factory=SimConfig)

    @model_validator(mode="after")
    def _cross(self):
        for c in self.calibration:
            if c.camera not in self.cameras:
                raise ValueError(f"calibration for unknown camera {c.camera!r}; cameras: {sorted(self.cameras)}")
            if not (c.file or c.fixed_T_base_camera or c.fixed_T_tool_camera):
                raise ValueError(f"calibration for {c.camera!r} needs file or a fixed transform")
        if self.gripper is not None and self.gripper.type == "ur_tool_io":
            if self.robot is None or self.robot.type != "ur_rtde":
                raise ValueError("gripper type ur_tool_io needs a robot of type ur_rtde")
        return self

    # where relative paths in this config are resolved from
    _base_dir: Path = Path(".")

    def resolve(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else (self._base_dir / q)


# ---------------------------------------------------------------- loading
class _LineLoader(yaml.SafeLoader):
    """SafeLoader that remembers the line of every mapping key path."""


def _lines_of(text: str) -> dict[tuple, int]:
    lines: dict[tuple, int] = {}
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return lines

    def walk(node, path):
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value
                lines[path + (key,)] = k.start_mark.line + 1
                walk(v, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                lines[path + (i,)] = v.start_mark.line + 1
                walk(v, path + (i,))

    if root is not None:
        walk(root, ())
    return lines


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "<root>"


def _clean_loc(loc: tuple) -> tuple:
    # pydantic inserts discriminator tags (e.g. 'blaze_aravis') and validator names into loc;
    # keep only parts that exist as keys/indices in the document
    return tuple(p for p in loc if not (isinstance(p, str) and (p.startswith("function-") or "[" in p)))


def _apply_overrides(data: dict, overrides: list[str], source: str) -> dict:
    """Apply ``a.b.c=VALUE`` overrides (VALUE parsed as YAML) to the raw document."""
    for ov in overrides:
        key, sep, val = ov.partition("=")
        if not sep or not key:
            raise ConfigError([f"--set {ov!r}: expected KEY.PATH=VALUE"])
        try:
            value = yaml.safe_load(val)
        except yaml.YAMLError as e:
            raise ConfigError([f"--set {ov!r}: value is not valid YAML: {e}"]) from None
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.get(part) if isinstance(node, dict) else None
            if nxt is None:
                nxt = {}
                node[part] = nxt
            if not isinstance(nxt, dict):
                raise ConfigError([f"--set {ov!r}: {part} is not a mapping in {source}"])
            node = nxt
        node[parts[-1]] = value
    return data


def parse_config(text: str, source: str = "<string>", base_dir: Path | None = None,
                 overrides: list[str] | None = None) -> Config:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark else ""
        raise ConfigError([f"{source}{where}: not valid YAML: {getattr(e, 'problem', e)}"]) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: top level must be a mapping, got {type(data).__name__}"])
    if overrides:
        data = _apply_overrides(data, overrides, source)
    lines = _lines_of(text)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = _clean_loc(tuple(err["loc"]))
            # drop discriminator tag parts that are not keys of the document
            doc_loc: tuple = ()
            for p in loc:
                if doc_loc + (p,) in lines or not lines:
                    doc_loc = doc_loc + (p,)
                elif isinstance(p, str) and p in ("blaze_aravis", "xtion_openni2", "genicam3d_aravis", "gentl",
                                                  "replay", "ur_rtde", "hans", "modbus", "ur_tool_io", "robotiq_rtu"):
                    continue
                else:
                    doc_loc = doc_loc + (p,)
            line = None
            for k in range(len(doc_loc), 0, -1):
                if doc_loc[:k] in lines:
                    line = lines[doc_loc[:k]]
                    break
            where = f"{source}:{line}" if line else source
            kind = err["type"]
            msg = err["msg"]
            if kind == "extra_forbidden":
                msg = "unknown key"
            elif kind == "missing":
                msg = "required key is missing"
            got = ""
            if kind not in ("missing", "extra_forbidden") and "input" in err and not isinstance(err["input"], (dict, list)):
                got = f" (got {err['input']!r})"
            msgs.append(f"{where}: {_fmt_loc(doc_loc)}: {msg}{got}")
        raise ConfigError(msgs) from None
    cfg._base_dir = base_dir or Path(".")
    return cfg


def default_config_text() -> str:
    return resources.files("cellctl.shipped_config").joinpath("sim.yaml").read_text()


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load and validate a config file (the embedded config/sim.yaml when path is None).
    ``overrides``: ``KEY.PATH=VALUE`` strings applied before validation."""
    if path is None:
        return parse_config(default_config_text(), "config/sim.yaml (embedded)", Path.cwd(), overrides)
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError([f"{p}: config file not found"]) from None
    except OSError as e:
        raise ConfigError([f"{p}: cannot read: {e.strerror}"]) from None
    cfg = parse_config(text, str(p), p.parent.resolve(), overrides)
    # referenced files must exist too
    problems = []
    for i, c in enumerate(cfg.calibration):
        if c.file and not cfg.resolve(c.file).exists():
            problems.append(f"{p}: calibration[{i}].file: file not found: {c.file}")
    if cfg.robot is not None and cfg.robot.type == "modbus" and not cfg.resolve(cfg.robot.register_map).exists():
        problems.append(f"{p}: robot.register_map: file not found: {cfg.robot.register_map}")
    for name, cam in cfg.cameras.items():
        if cam.type == "replay" and not cfg.resolve(cam.path).exists():
            problems.append(f"{p}: cameras.{name}.path: directory not found: {cam.path}")
    if problems:
        raise ConfigError(problems)
    return cfg


def dump_config(cfg: Config) -> str:
    """The effective config as YAML (relative paths made absolute, so it can be read elsewhere)."""
    data = cfg.model_dump(mode="json")
    data["journal"]["path"] = str(cfg.resolve(cfg.journal.path).resolve())
    for c in data.get("calibration", []):
        if c.get("file"):
            c["file"] = str(cfg.resolve(c["file"]).resolve())
    return yaml.safe_dump(data, sort_keys=False)
