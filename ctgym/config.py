"""Typed, validated configuration, parsed once from ``configs/*.yaml`` into frozen objects.

``load_config("fast")`` reads the built-in ``configs/fast.yaml``; any other string is a path.
Overrides are given as nested dicts or dotted keys: ``load_config("fast", {"sphere.s": 10})``.
An unknown key, a wrong type or an out-of-range value raises ``ConfigError`` naming the key,
the value and what is allowed. Every float is finite (no ``.inf`` or ``.nan``). Angles are in
degrees at this surface (``*_deg``) only.

``device`` is checked for its form when loaded and against what this machine's torch offers by
:func:`torch_device`, which the environment and the acquisition session call before they
allocate anything (so the paper config can be read on a machine without CUDA).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ctgym.errors import ConfigError
from ctgym.geometry import ScannerSetup, VolumeGeometry

__all__ = [
    "AcquisitionConfig",
    "CalibrationConfig",
    "Config",
    "EnvConfig",
    "PhysicsConfig",
    "ReconConfig",
    "RobotConfig",
    "ScannerConfig",
    "SphereConfig",
    "builtin_config_names",
    "check_device",
    "config_dir",
    "config_hash",
    "load_config",
    "torch_device",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, validate_default=True, allow_inf_nan=False)


class ScannerConfig(_Section):
    """Source, detector and binning. Default distances give magnification 4 and a field of
    view of about 108 mm, which holds either paper sample on its holder with margin."""

    sod_mm: float = Field(300.0, gt=0, le=1e5, description="source to isocentre distance, mm")
    sdd_mm: float = Field(1200.0, gt=0, le=1e5, description="source to detector distance, mm")
    det_rows: int = Field(2880, ge=4, description="unbinned detector rows")
    det_cols: int = Field(2880, ge=4, description="unbinned detector columns")
    pixel_mm: float = Field(0.15, gt=0, le=100, description="unbinned pixel pitch, mm")
    binning: int = Field(4, ge=1, description="binning of the acquired images")

    @model_validator(mode="after")
    def _check(self):
        if self.sod_mm >= self.sdd_mm:
            raise ValueError(f"sod_mm ({self.sod_mm}) must be smaller than sdd_mm ({self.sdd_mm})")
        if self.det_rows % self.binning or self.det_cols % self.binning:
            raise ValueError(
                f"binning ({self.binning}) must divide det_rows ({self.det_rows}) and det_cols ({self.det_cols})"
            )
        return self

    def setup(self) -> ScannerSetup:
        return ScannerSetup(self.sod_mm, self.sdd_mm, self.det_rows, self.det_cols, self.pixel_mm, self.binning)


class ReconConfig(_Section):
    """Reconstruction grids and solver. Both grids are cubes spanning ``extent_mm``."""

    extent_mm: float = Field(100.0, gt=0, le=1e4, description="edge of the reconstructed cube, mm")
    loop_shape: int = Field(288, ge=8, le=2048, description="voxels per edge of the loop reconstruction")
    loop_binning: int = Field(2, ge=1, description="extra binning of images used in the loop")
    loop_iterations: int = Field(5, ge=1, le=500, description="CG iterations per loop update (warm start)")
    final_shape: int = Field(720, ge=8, le=4096, description="voxels per edge of the final reconstruction")
    iterations: int = Field(30, ge=1, le=1000, description="CG iterations of a full reconstruction")
    method: Literal["cg", "sirt"] = "cg"
    tikhonov: float = Field(
        1e-3, ge=0, le=1e6, description="Tikhonov weight, relative to the mean row sum of A^T W A (as every YAML)"
    )
    weighted: bool = Field(True, description="statistical weights from the counts")
    reference_nside: int | None = Field(
        None,
        ge=1,
        le=256,
        description="HEALPix Nside of the reference reconstruction's directions (every reachable pixel); "
        "None: the loop sphere's (ctgym.reference)",
    )

    def loop_geometry(self) -> VolumeGeometry:
        return VolumeGeometry.cube(self.loop_shape, self.extent_mm)

    def final_geometry(self) -> VolumeGeometry:
        return VolumeGeometry.cube(self.final_shape, self.extent_mm)


class PhysicsConfig(_Section):
    """The measurement model: each effect on by default and switchable."""

    polychromatic: bool = Field(True, description="tungsten spectrum and beam hardening; else monochromatic")
    kvp: float = Field(90.0, ge=20, le=450, description="tube voltage, kV")
    filter_al_mm: float = Field(1.0, ge=0, le=100, description="aluminium pre-filter, mm")
    energy_bin_kev: float = Field(2.0, gt=0, le=20, description="spectrum sampling step, keV")
    noise: bool = Field(True, description="Poisson photon noise and electronic noise")
    scatter: bool = Field(
        True,
        description="first-order Compton scatter on the panel, added to the primary before noise "
        "(ctgym.ct.scatter: xraydb incoherent attenuation, Klein-Nishina angular distribution, "
        "point-source geometry; no tuned parameter); false: primary only",
    )
    photons_per_pixel: float = Field(2e4, ge=1e-3, le=1e12, description="unattenuated photons per binned pixel")
    electronic_noise: float = Field(2.0, ge=0, le=1e6, description="electronic noise std, photons")
    noise_seed: int = Field(
        0,
        ge=0,
        lt=2**63,
        description="noise realisation: an image's photon noise and pose error are a function of the sample, the "
        "pose and this seed (0: the recorded realisation); the env's reset(options={'noise_seed': n}) overrides it",
    )
    supersample: int = Field(2, ge=1, le=4, description="simulation grid = final grid refined by this factor")
    mono_energy_kev: float = Field(45.0, ge=5, le=450, description="energy of the monochromatic mode, keV")
    window_be_mm: float = Field(0.5, ge=0, le=100, description="beryllium exit window of the tube, mm")
    antialias_mm: float = Field(
        0.25,
        ge=0,
        le=100,
        description="sub-sample spacing for material fractions of the simulation grid, mm; 0: voxel centres only",
    )


class RobotConfig(_Section):
    """Arm, solver and motion settings."""

    isocentre_m: tuple[float, float, float] = Field(
        (0.5, 0.0, 0.45), description="isocentre in the robot base frame, m"
    )
    flange_to_sample_mm: float = Field(
        253.4,
        gt=0,
        le=2000,
        description="flange to sample origin along the flange z axis (hand 103.4 mm + the holder's "
        "150 mm stem below the sample origin, ctgym.samples.GRIP_Z_MM)",
    )
    n_rolls: int = Field(8, ge=1, le=72, description="rolls about the beam tried per direction")
    n_seeds: int = Field(3, ge=1, le=32, description="IK seeds per roll")
    pose_error_deg: float = Field(0.1, ge=0, le=180, description="std of the real pose's rotation error, deg")
    pose_error_mm: float = Field(0.2, ge=0, le=1000, description="std of the real pose's translation error, mm")
    hardware_failure_prob: float = Field(0.0, ge=0, le=1, description="probability a move fails")
    exposure_s: float = Field(1.0, ge=0, le=3600, description="exposure time per image, s")
    limits: Literal["hardware", "moveit"] = Field("moveit", description="Panda acceleration/jerk limits used")
    # The arm's work as a lookup (ctgym.robot.table, docs/robot.md): an episode's poses come from
    # a table of one IK solution per (scout or loop pixel, roll) and each move between two table
    # entries is planned once; false: IK from the current configuration at every step.
    pose_table: bool = Field(
        True,
        description="poses from the pose table (one IK solution per sphere pixel and roll, the roll nearest "
        "the arm), moves between its entries planned once and kept; false: IK from the current configuration",
    )

    @field_validator("isocentre_m")
    @classmethod
    def _isocentre_within_reach(cls, value):
        if any(abs(v) > 2.0 for v in value):
            raise ValueError("each coordinate must be within 2 m of the robot base (the Panda reaches about 0.86 m)")
        return value


class CalibrationConfig(_Section):
    """Geometric calibration of each image from the holder's spheres (``ctgym.calibration``).
    Pixel figures are raw (unbinned) detector pixels."""

    enabled: bool = Field(True, description="calibrate each image; else use the commanded geometry")
    max_reprojection_px: float = Field(0.5, gt=0, description="reject a calibration above this RMS error")
    min_spheres: int = Field(4, ge=4, description="spheres needed for a pose")
    gate_mm: float = Field(
        1.5,
        gt=0,
        description="matching gate: a blob farther than this (at the isocentre) from its predicted sphere is not it",
    )
    refine_iterations: int = Field(
        2, ge=0, le=20, description="re-render the shadow templates at the new pose and re-fit this many times"
    )
    blur_px: float | None = Field(
        0.0,
        ge=0,
        description="the system's blur beyond the pixel area (Gaussian std, raw px) in the shadow "
        "templates; None: estimated from each image (slower)",
    )
    max_correction_deg: float = Field(2.0, gt=0, description="reject a calibrated rotation this far from the commanded")
    max_correction_mm: float = Field(
        5.0, gt=0, description="reject a calibrated translation this far from the commanded"
    )
    model_error_px: float = Field(
        0.05, ge=0, description="systematic error of a sphere centre beyond its noise (raw px), in the fusion's weights"
    )
    prior_deg: float | None = Field(
        0.1, gt=0, description="std of the commanded rotation's error angle (as robot.pose_error_deg); None: image only"
    )
    prior_mm: float | None = Field(
        0.2, gt=0, description="std of the commanded translation's error (as robot.pose_error_mm); None: image only"
    )


class SphereConfig(_Section):
    scout_nside: int = Field(3, ge=1, le=64)
    loop_nside: int = Field(19, ge=1, le=256)
    r_deg: float = Field(5.0, ge=0, le=90, description="disc update radius, deg")
    s: float = Field(20.0, ge=1, le=1000, description="inverse-power penalty exponent")
    unreachable: Literal["zero", "positive"] = Field(
        "zero", description="dense pixels under an unreachable coarse pixel: weight 0 (paper) or a positive score"
    )
    segment_min_fraction: float = Field(
        5e-6, gt=0, le=1, description="fraction of voxels a segmentation threshold must reach (paper: 0.0005 %)"
    )
    segment_thresholds: int = Field(64, ge=2, le=4096, description="thresholds tried from upper to lower limit")

    @model_validator(mode="after")
    def _check(self):
        if self.loop_nside < self.scout_nside:
            raise ValueError(f"loop_nside ({self.loop_nside}) must be >= scout_nside ({self.scout_nside})")
        return self


class AcquisitionConfig(_Section):
    budget: int = Field(760, ge=1, description="images in the pool at which an episode ends, scout scan included")


class EnvConfig(_Section):
    reward: Literal["quality", "absorption", "final"] = "quality"
    reward_reference: Literal["ideal", "truth"] = Field(
        "ideal",
        description="what the quality and streak terms score against: the reference reconstruction from ideal "
        "data (ideal, ctgym.reference) or the ground truth (truth)",
    )
    motion_cost_per_s: float = Field(0.0, ge=0, le=1e6, description="reward cost per second of robot motion")
    image_cost: float = Field(
        0.0,
        ge=0,
        le=1e6,
        description="reward cost per image the loop takes (acquired, or imaged and refused by the calibration): "
        "its exposure's share of the measurement time",
    )
    stop_action: bool = Field(
        False,
        description="add a stop action (index npix, after the loop sphere's pixels, always valid) that ends the "
        "scan with what was acquired",
    )
    streak_weight: float = Field(
        0.0, ge=0, le=1e6, description="weight of the reward's streak term (the loop streak figure's fall)"
    )
    invalid_action: Literal["penalty", "raise"] = "penalty"
    invalid_penalty: float = Field(1.0, ge=0, le=1e6)
    max_invalid_in_row: int = Field(10, ge=1)
    max_episode_steps: int = Field(1000, ge=1)
    coarse_recon_obs: bool = Field(False, description="add a coarse reconstruction summary to the observation")
    distance_obs: bool = Field(
        False, description="add each pixel's angle from the arm's current viewing direction to the observation"
    )
    update_every: int = Field(
        1,
        ge=1,
        le=10_000,
        description="acquisitions between two updates of the loop reconstruction, scores and reward (and one at "
        "the episode's end); 1 is the paper's loop",
    )

    @model_validator(mode="after")
    def _absorption_needs_every_update(self) -> EnvConfig:
        if self.reward == "absorption" and self.update_every > 1:
            raise ValueError(
                f"env.reward 'absorption' needs env.update_every 1 (a pose's score is known only after its "
                f"update), got update_every {self.update_every}; use reward 'quality' or 'final' with update_every > 1"
            )
        return self


class Config(_Section):
    """The whole configuration of one run."""

    name: str = "custom"
    device: str = Field("cpu", description="torch device of the CT core: 'cpu', 'cuda', 'cuda:N'")

    @field_validator("device")
    @classmethod
    def _device_form(cls, value: str) -> str:
        _parse_device(value)
        return value

    scanner: ScannerConfig = ScannerConfig()
    recon: ReconConfig = ReconConfig()
    physics: PhysicsConfig = PhysicsConfig()
    robot: RobotConfig = RobotConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    sphere: SphereConfig = SphereConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    env: EnvConfig = EnvConfig()

    def with_overrides(self, overrides: Mapping[str, Any]) -> Config:
        return _validate(_merge(self.model_dump(), _nest(overrides)), source="overrides")


_DEVICE_KINDS = ("cpu", "cuda", "mps")
_PAPER_ON_CPU = (
    "to run the paper scale on the CPU, set device: cpu and coarsen the simulation grid "
    "(recon.final_shape: 90, physics.supersample: 1) in a copy of the YAML or as overrides"
)


def _parse_device(value: str):
    import torch

    try:
        dev = torch.device(value)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"not a torch device; allowed: {', '.join(_DEVICE_KINDS)} or 'cuda:N'") from None
    if dev.type not in _DEVICE_KINDS:
        raise ValueError(f"device type {dev.type!r} is not supported; allowed: {', '.join(_DEVICE_KINDS)} or 'cuda:N'")
    return dev


def torch_device(config: Config):
    """``config.device`` as a ``torch.device``, checked against what torch offers on this machine.

    Raises:
        ConfigError: naming the device and how to run without it.
    """
    return check_device(config.device, _PAPER_ON_CPU)


def check_device(device: str, without: str = "use device: cpu"):
    """``device`` (``'cpu'``, ``'cuda'``, ``'cuda:N'``, ``'mps'``) as a ``torch.device``, checked
    against what torch offers on this machine; ``without`` says how to run without it.

    Raises:
        ConfigError: naming the device and ``without``.
    """
    import torch

    try:
        dev = _parse_device(device)
    except ValueError as exc:
        raise ConfigError(f"device = {device!r}: {exc}") from None
    if dev.type == "cuda":
        if not torch.backends.cuda.is_built():
            raise ConfigError(
                f"device = {device!r}: this torch ({torch.__version__}) is not a CUDA build; "
                f"install a CUDA build of torch, or {without}"
            )
        n = torch.cuda.device_count()
        if n == 0:
            raise ConfigError(f"device = {device!r}: torch finds no CUDA GPU on this machine; {without}")
        if dev.index is not None and dev.index >= n:
            raise ConfigError(f"device = {device!r}: this machine has {n} CUDA device(s), cuda:0 to cuda:{n - 1}")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device = {device!r}: torch offers no MPS device on this machine; use device=cpu")
    return dev


def _nest(overrides: Mapping[str, Any]) -> dict:
    out: dict = {}
    for key, value in overrides.items():
        parts = str(key).split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key!r} goes below a value that is not a section")
        if isinstance(value, Mapping):
            node[parts[-1]] = _merge(node.get(parts[-1], {}), _nest(value))
        else:
            node[parts[-1]] = value
    return out


def _merge(base: dict, extra: Mapping) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _allowed(model: type[BaseModel], loc: tuple) -> str:
    """The field names allowed at ``loc`` (for unknown-key messages)."""
    for part in loc[:-1]:
        field = model.model_fields.get(str(part))
        if field is None or not (isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)):
            return ""
        model = field.annotation
    return ", ".join(model.model_fields)


def _validate(data: Any, source: str) -> Config:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: the configuration must be a mapping of sections, got {type(data).__name__}")
    try:
        return Config.model_validate(dict(data))
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"]) or "<root>"
            if err["type"] == "extra_forbidden":
                lines.append(f"unknown key {key!r}; allowed: {_allowed(Config, err['loc'])}")
            else:
                lines.append(f"{key} = {err.get('input')!r}: {err['msg']}")
        raise ConfigError(f"{source}: " + "; ".join(lines)) from None


def config_dir() -> Path:
    """The folder of the built-in configs: ``$CTGYM_CONFIG_DIR``, else the ``ctgym.configs`` package data."""
    override = os.environ.get("CTGYM_CONFIG_DIR")
    if override:
        return Path(override)
    return Path(str(importlib.resources.files("ctgym.configs")))


def builtin_config_names() -> list[str]:
    folder = config_dir()
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def load_config(config: str | Path | Config | None = "fast", overrides: Mapping[str, Any] | None = None) -> Config:
    """Load a built-in config by name, a YAML file by path, or pass a ``Config`` through.

    Args:
        config: ``"fast"``, ``"paper"``, a path to a YAML file, or a ``Config``.
        overrides: nested or dotted keys applied on top, validated like the file.
    """
    if config is None:
        config = "fast"
    if isinstance(config, Config):
        cfg = config
    else:
        text_path = str(config)
        names = builtin_config_names()
        if text_path in names:
            path, source = config_dir() / f"{text_path}.yaml", f"config {text_path!r}"
        else:
            path, source = Path(text_path), text_path
            if not path.is_file():
                raise ConfigError(f"config {text_path!r} is neither a built-in ({', '.join(names)}) nor a file")
        data = _read_yaml(path, source)
        # overrides are merged before validation, so they can repair a value this machine refuses
        return _validate(_merge(data, _nest(overrides or {})), source if not overrides else f"{source} + overrides")
    if overrides:
        cfg = cfg.with_overrides(overrides)
    return cfg


def _read_yaml(path: Path, source: str) -> dict:
    """The mapping a YAML config file holds; ``ConfigError`` for unreadable, non-UTF-8, empty or invalid files."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{source}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})"
        ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({exc})") from None
    if data is None:
        raise ConfigError(
            f"{source}: the file is empty; a config names at least one section (or 'name'); "
            "start from a built-in, e.g. configs/fast.yaml"
        )
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: the configuration must be a mapping of sections, got {type(data).__name__}")
    return dict(data)


def config_hash(*parts: Any) -> str:
    """A short stable hash of config sections and other JSON-able parts, for cache keys."""

    def enc(p):
        return p.model_dump(mode="json") if isinstance(p, BaseModel) else p

    blob = json.dumps([enc(p) for p in parts], sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
