"""Cell configuration: YAML in, frozen pydantic models out.

Unit convention (see cell/units.py): every physical quantity in YAML carries its unit as a string,
"250 mm/s", "2 s", "0.5 deg", vectors as "400 0 650 mm". Directions (unit vectors) and ratios are
plain numbers. After loading, every field holds internal units: millimetres, seconds, radians.

Errors name the file, the YAML path and the line, and say what was expected (cell/config_errors.py).
Part recipes live in their own files (configs/parts/*.yaml), referenced by path relative to the cell
file; their errors name the recipe file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator
from scipy.spatial.transform import Rotation

from cell.units import parse_quantity


def _q(dimension: str, count: int = 1):
    return BeforeValidator(lambda v: parse_quantity(v, dimension, count))


Length = Annotated[float, _q("length")]
Angle = Annotated[float, _q("angle")]
Duration = Annotated[float, _q("time")]
Speed = Annotated[float, _q("speed")]
Acceleration = Annotated[float, _q("acceleration")]
AngularSpeed = Annotated[float, _q("angular_speed")]
AngularAcceleration = Annotated[float, _q("angular_acceleration")]
Position = Annotated[tuple[float, float, float], _q("length", 3)]
Angles3 = Annotated[tuple[float, float, float], _q("angle", 3)]
Joints = Annotated[tuple[float, float, float, float, float, float], _q("angle", 6)]
PositiveLength = Annotated[Length, Field(gt=0)]
PositiveDuration = Annotated[Duration, Field(gt=0)]
PositiveSpeed = Annotated[Speed, Field(gt=0)]
PositiveAcceleration = Annotated[Acceleration, Field(gt=0)]
Ratio = Annotated[float, Field(ge=0.0, le=1.0)]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _unit_vector(v: tuple[float, float, float]) -> tuple[float, float, float]:
    arr = np.asarray(v, dtype=float)
    norm = float(np.linalg.norm(arr))
    if norm < 1e-9:
        raise ValueError("a direction must not be the zero vector")
    return tuple(float(x) for x in arr / norm)


class Pose(Model):
    """A rigid transform: position, then roll-pitch-yaw (extrinsic X, Y, Z)."""

    position: Position
    rpy: Angles3 = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", self.rpy).as_matrix()
        T[:3, 3] = self.position
        return T


# --- devices -------------------------------------------------------------------------------------


class SimDevice(Model):
    kind: Literal["sim"]


class SerialTrigger(Model):
    kind: Literal["serial"]
    port: str
    baudrate: int = 115200
    timeout: PositiveDuration = 0.5


class ModbusTcp(Model):
    kind: Literal["modbus_tcp"]
    host: str
    port: int = Field(502, ge=1, le=65535)
    device_id: int = Field(1, ge=0, le=247)
    register_map: str  # configs/drives/*.yaml, relative to the cell file
    timeout: PositiveDuration = 0.5


class ModbusRtu(Model):
    kind: Literal["modbus_rtu"]
    port: str
    baudrate: int = 115200
    device_id: int = Field(1, ge=1, le=247)
    register_map: str
    timeout: PositiveDuration = 0.5


class UrRobot(Model):
    kind: Literal["ur"]
    host: str
    vacuum_output: int = Field(0, ge=0, le=1)  # tool digital output driving the vacuum valve
    vacuum_input: int = Field(0, ge=0, le=1)  # tool digital input of the vacuum switch
    tcp_offset: Pose = Pose(position="0 0 0 mm")
    payload_kg: float = Field(0.5, ge=0)
    freshness: PositiveDuration = 0.1


class OakScanner(Model):
    kind: Literal["oakd"]
    device_id: str | None = None
    hardware_trigger: bool = True  # exposures fired by the trigger board (FSIN), not by software
    width: int = Field(640, ge=64, le=4096)
    height: int = Field(400, ge=64, le=4096)
    fps: float = Field(15.0, gt=0, le=120)


class StructuredLightScanner(Model):
    kind: Literal["structured_light"]
    camera: str
    projector: str


class ReplayScanner(Model):
    kind: Literal["replay"]
    files: list[str] = Field(min_length=1)  # NPZ / PLY files or folders, relative to the cell file
    loop: bool = False
    intrinsics: tuple[int, int, float, float, float, float] | None = None  # w h fx fy cx cy


TriggerDevice = Annotated[SimDevice | SerialTrigger, Field(discriminator="kind")]
ScannerDevice = Annotated[
    SimDevice | OakScanner | StructuredLightScanner | ReplayScanner, Field(discriminator="kind")
]
ConveyorDevice = Annotated[SimDevice | ModbusTcp | ModbusRtu, Field(discriminator="kind")]
RobotDevice = Annotated[SimDevice | UrRobot, Field(discriminator="kind")]
PressDevice = Annotated[SimDevice | ModbusTcp | ModbusRtu, Field(discriminator="kind")]


class Devices(Model):
    trigger: TriggerDevice
    scanner: ScannerDevice
    conveyor: ConveyorDevice
    robot: RobotDevice
    press: PressDevice


# --- frames, cycle, safety -----------------------------------------------------------------------


class Frames(Model):
    T_base_camera: Pose  # camera extrinsics (from hand-eye calibration)
    conveyor_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)  # belt travel, base frame
    scan_station: Position  # the point of the belt surface under the camera, base frame

    @field_validator("conveyor_direction")
    @classmethod
    def _direction(cls, v):
        return _unit_vector(v)


class TriggerTiming(Model):
    patterns: int = Field(1, ge=1, le=64)
    exposure: PositiveDuration = 0.002
    settle: Duration = 0.001


class Timeouts(Model):
    device: PositiveDuration = 2.0  # a status read or a short command
    move: PositiveDuration = 20.0  # one robot or conveyor move
    capture: PositiveDuration = 5.0
    stroke: PositiveDuration = 10.0
    vacuum: PositiveDuration = 0.5  # from vacuum_on until the switch must report a seal


class Retries(Model):
    scan: int = Field(2, ge=0, le=10)  # extra captures when nothing is matched
    pick: int = Field(2, ge=0, le=10)  # extra pick attempts when the vacuum does not seal
    index: int = Field(3, ge=0, le=100)  # empty indexes before the cell suspends (starved)


class Cycle(Model):
    index_distance: PositiveLength
    index_speed: PositiveSpeed
    index_accel: PositiveAcceleration
    robot_speed: PositiveSpeed
    robot_accel: PositiveAcceleration
    contact_speed: PositiveSpeed  # final approach onto the part or into the die
    home: Pose
    output_place: Pose  # TCP pose over the output tray where stamped parts are released
    reject_place: Pose  # TCP pose over the reject bin
    trigger: TriggerTiming = TriggerTiming()
    timeouts: Timeouts = Timeouts()
    retries: Retries = Retries()
    press_clearance: PositiveLength = 220.0  # height above the die approach that is outside the guard
    on_no_match: Literal["reject", "hold"] = "reject"  # after the scan retries: let the part pass, or hold
    starved_poll: PositiveDuration = 2.0  # while Suspended (starved), index and look again this often
    target_parts: int = Field(0, ge=0)  # 0 = run until stopped; N = Complete after N parts


class Workspace(Model):
    min: Position
    max: Position

    @model_validator(mode="after")
    def _ordered(self):
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("workspace min must be below max on every axis")
        return self


class Safety(Model):
    workspace: Workspace
    max_tcp_speed: PositiveSpeed
    max_tcp_accel: PositiveAcceleration


# --- simulation ----------------------------------------------------------------------------------


class SimCamera(Model):
    width: int = Field(800, ge=16, le=4096)
    height: int = Field(600, ge=16, le=4096)
    fx: float = Field(1100.0, gt=0)
    fy: float = Field(1100.0, gt=0)


class SensorModel(Model):
    profile: Literal["structured_light", "stereo", "tof"] = "structured_light"
    noise: Length | None = None  # overrides the profile's depth noise (1 sigma)
    dropout_angle: Angle | None = None  # incidence beyond which returns vanish
    edge_smear: Length | None = None  # mixed-pixel spread at depth edges


class Scene(Model):
    mix: dict[str, float]  # recipe name -> relative frequency
    pitch: PositiveLength  # nominal spacing of parts on the belt
    jitter_along: Length = 15.0
    jitter_across: Length = 25.0
    random_yaw: bool = True
    random_stable_face: bool = False
    missing_every: int = Field(0, ge=0)  # every Nth slot empty (0 = none)


class SimTiming(Model):
    stroke: PositiveDuration = 1.2
    camera_exposure_overhead: Duration = 0.05


class Sim(Model):
    seed: int = 1
    speed: float = Field(1.0, gt=0)
    scene: Scene
    camera: SimCamera = SimCamera()
    sensor: SensorModel = SensorModel()
    timing: SimTiming = SimTiming()
    camera_calibration_error: Pose | None = None  # true minus configured extrinsics
    faults: str | None = None  # scenario YAML, relative to the cell file


class Records(Model):
    database: str = "records/cell.sqlite"  # relative to the working directory


class Perception(Model):
    roi_min: Position  # crop box in the base frame
    roi_max: Position
    voxel: PositiveLength = 1.0
    cluster_distance: PositiveLength = 3.0
    min_cluster_points: int = Field(200, ge=10)
    # a part lies on the belt: the fit holds its resting face on the fitted belt plane within this
    # 1-sigma (0 turns it off; raise it for a worn or wavy belt)
    rest_prior_sigma: Annotated[Length, Field(ge=0)] = 0.02
    seed: int = 0
    cache_dir: str = ".cache/cellctl/models"
    # a second process matches a cluttered frame's segments ahead of the first (perception.ahead):
    # the same detections, about 9 % sooner on cluttered frames; nothing gained on one part a frame
    second_process: bool = False


# --- part recipes --------------------------------------------------------------------------------


class SymmetryGenerator(Model):
    axis: tuple[float, float, float]
    order: int = Field(ge=2, le=64)

    @field_validator("axis")
    @classmethod
    def _axis(cls, v):
        return _unit_vector(v)


class PickPoint(Model):
    name: str
    position: Position  # on the part's surface, part frame
    approach: tuple[float, float, float] = (0.0, 0.0, -1.0)  # TCP travel onto the surface
    approach_distance: PositiveLength = 40.0
    retreat_distance: PositiveLength = 60.0

    @field_validator("approach")
    @classmethod
    def _approach(cls, v):
        return _unit_vector(v)


class Tolerance(Model):
    position: PositiveLength
    angle: Annotated[Angle, Field(gt=0)]


class StampPlacement(Model):
    T_base_part: Pose  # where the part frame sits in the die, robot base
    tolerance: Tolerance  # the die accepts the part within this


class Acceptance(Model):
    min_inlier_ratio: Ratio = 0.8  # visible model surface explained by the scan
    max_free_space_violation: Ratio = 0.03  # model surface where the camera saw through
    max_hidden_behind: Ratio = 0.03  # model surface behind the part's own observed surface
    min_normal_agreement: Ratio = 0.9  # seen surface whose normal agrees with the model's
    max_rmse: PositiveLength = 0.5
    min_fitness: Ratio = 0.5


class Sampling(Model):
    model_points: int = Field(30000, ge=500, le=2_000_000)
    coarse_voxel: PositiveLength = 3.0
    fine_voxel: PositiveLength = 1.0


class Recipe(Model):
    name: str
    mesh: str  # STL/PLY/OBJ, relative to the recipe file
    sampling: Sampling = Sampling()
    symmetry: list[SymmetryGenerator] = []
    pick_points: list[PickPoint] = Field(min_length=1)
    stamp: StampPlacement
    acceptance: Acceptance = Acceptance()
    vacuum_cup_diameter: PositiveLength = 16.0
    source_file: Path | None = None  # filled in by the loader

    @property
    def mesh_path(self) -> Path:
        base = self.source_file.parent if self.source_file else Path.cwd()
        return (base / self.mesh).resolve()


# --- the cell ------------------------------------------------------------------------------------


class CellConfig(Model):
    station: str
    devices: Devices
    frames: Frames
    parts: list[str] = Field(min_length=1)  # recipe files, relative to the cell file
    cycle: Cycle
    safety: Safety
    perception: Perception
    records: Records = Records()
    sim: Sim
    source_file: Path | None = None
    recipes: dict[str, Recipe] = {}  # filled in by the loader, keyed by recipe name

    def resolve(self, relative: str) -> Path:
        base = self.source_file.parent if self.source_file else Path.cwd()
        return (base / relative).resolve()
