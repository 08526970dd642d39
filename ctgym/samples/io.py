"""Importing samples from files, mounted on the standard holder automatically.

Formats:

* ``.npz`` with arrays ``labels`` (integer ``(z, y, x)``), ``voxel_size`` (mm, a scalar or
  ``(dz, dy, dx)``), ``materials`` (names, index = label, ``materials[0] == "air"``) and
  optionally ``absorber_materials``;
* ``.tif`` / ``.tiff`` stacks (one page per ``z`` slice, read with tifffile) and ``.npy``
  arrays, each with a sidecar ``.json`` of the same stem holding ``voxel_size``,
  ``materials`` and optionally ``absorber_materials``;
* ``.stl`` meshes (trimesh, in mm, must be watertight), of one material: the ``material``
  keyword, else ``"material"`` from a sidecar ``.json``, else ``"pmma"``.

Placement: the content (the non-air voxels' bounding box, or the mesh's bounds) is centred on
the holder's axis and rests on its top face (``z = holder.top_z_mm``); it is never scaled. If
it then reaches beyond ``MAX_RADIUS_MM`` of the isocentre it is rejected. A labelled volume
becomes one ``VoxelShape`` part per label (nearest-neighbour lookup), so it can be voxelised
at any grid; a mesh becomes a ``MeshShape``.

Absorbers: ``absorber_materials`` if given (keyword, file or sidecar), else every material
attenuating at least as much as aluminium at 45 keV (the calibration spheres' material, which
the segmentation compares against).

Every malformed input raises ``SampleError`` saying what is wrong and what is allowed.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ctgym.errors import SampleError
from ctgym.samples.holder import Holder, standard_holder
from ctgym.samples.materials import REFERENCE_ENERGY_KEV, get_material, mu_per_mm
from ctgym.samples.sample import MAX_RADIUS_MM, Part, Sample
from ctgym.samples.shapes import MeshShape, Shape, VoxelShape, label_extent

__all__ = [
    "IMPORT_SUFFIXES",
    "default_absorbers",
    "load_sample",
    "mount_shapes",
    "sample_from_labels",
    "sample_from_mesh",
]

IMPORT_SUFFIXES = (".npz", ".npy", ".tif", ".tiff", ".stl")
_READ_ERRORS = (OSError, ValueError, KeyError, IndexError, EOFError, AttributeError, zipfile.BadZipFile)
_VOLUME_HELP = (
    "labels: integer (z, y, x); voxel_size: mm, a scalar or (dz, dy, dx); materials: names, index = label, 0 = air"
)


def default_absorbers(materials) -> tuple[str, ...]:
    """The materials attenuating at least as much as aluminium at the reference energy."""
    ref = float(mu_per_mm("aluminium", REFERENCE_ENERGY_KEV))
    return tuple(
        m
        for m in dict.fromkeys(materials)
        if m != "air" and float(mu_per_mm(m, REFERENCE_ENERGY_KEV)) >= ref * (1 - 1e-9)
    )


def _voxel_size(value, source: str) -> tuple[float, float, float]:
    if value is None:
        raise SampleError(f"{source}: missing voxel_size (mm: a positive scalar or (dz, dy, dx))")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SampleError(f"{source}: voxel_size must be numbers (mm), got {value!r}") from None
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise SampleError(f"{source}: voxel_size must be a positive scalar or (dz, dy, dx) in mm, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _names(value, source: str, key: str) -> tuple[str, ...]:
    """A list of material names from a file: a list (or 1-D array) of strings, nothing else."""
    if isinstance(value, np.ndarray) and value.ndim <= 1:
        value = value.reshape(-1).tolist()
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(m, str) for m in value):
        hint = f' (one name is still a list: ["{value}"])' if isinstance(value, str) else ""
        raise SampleError(f"{source}: {key} must be a list of material names, got {value!r}{hint}")
    return tuple(value)


def _materials(value, source: str) -> tuple[str, ...]:
    if value is None:
        raise SampleError(f"{source}: missing materials (names, index = label, materials[0] = 'air')")
    names = _names(value, source, "materials")
    if not names or names[0] != "air":
        raise SampleError(f"{source}: materials[0] must be 'air' (label 0), got {names!r}")
    for m in names:
        try:
            get_material(m)
        except SampleError as exc:
            raise SampleError(f"{source}: {exc}") from None
    return names


def _place(lo: np.ndarray, hi: np.ndarray, holder: Holder) -> np.ndarray:
    """The offset that centres ``[lo, hi]`` on the holder axis, resting on its top face."""
    return np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, holder.top_z_mm - lo[2]])


def mount_shapes(
    name: str,
    shapes_materials,
    *,
    absorber_materials=None,
    holder: Holder | None = None,
    source: str | None = None,
) -> Sample:
    """Mount ``(shape, material)`` pairs on the holder: centred on its axis, resting on its top.

    Raises:
        SampleError: the content does not fit within ``MAX_RADIUS_MM`` once placed.
    """
    holder = standard_holder() if holder is None else holder
    pairs = [(s, m) for s, m in shapes_materials]
    if not pairs:
        raise SampleError(f"{source or name}: nothing to mount (no non-air content)")
    for s, _ in pairs:
        if not isinstance(s, Shape):
            raise SampleError(f"{source or name}: expected shapes, got {type(s).__name__}")
    lo = np.min([s.bounds()[0] for s, m in pairs if m != "air"], axis=0)
    hi = np.max([s.bounds()[1] for s, m in pairs if m != "air"], axis=0)
    offset = _place(lo, hi, holder)
    placed = [(s.translated(offset), m) for s, m in pairs]
    reach = max(s.max_radius_mm for s, _ in placed)
    if reach > MAX_RADIUS_MM:
        ext = hi - lo
        raise SampleError(
            f"{source or name}: content of {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm (x, y, z) "
            "does not fit: centred "
            f"on the holder and resting on its top face at z = {holder.top_z_mm} mm it reaches {reach:.1f} mm from the "
            f"isocentre; allowed at most {MAX_RADIUS_MM} mm (samples are never scaled)"
        )
    materials = [m for _, m in placed]
    absorbers = (
        default_absorbers(materials)
        if absorber_materials is None
        else _names(absorber_materials, source or name, "absorber_materials")
    )
    for a in absorbers:
        if a not in materials:
            raise SampleError(
                f"{source or name}: absorber material {a!r} is not in the sample ({', '.join(materials)})"
            )
    return Sample(name, [Part(s, m) for s, m in placed], absorber_materials=absorbers, holder=holder)


def sample_from_labels(
    labels,
    voxel_size,
    materials,
    *,
    name: str = "volume",
    absorber_materials=None,
    holder: Holder | None = None,
    source: str | None = None,
) -> Sample:
    """A sample from a labelled ``(z, y, x)`` volume (see the module docstring)."""
    src = source or name
    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise SampleError(f"{src}: labels must be a 3-D (z, y, x) array, got {lab.ndim} dimensions {lab.shape}")
    if not (np.issubdtype(lab.dtype, np.integer) or lab.dtype == bool):
        raise SampleError(f"{src}: labels must be integers, got dtype {lab.dtype} ({_VOLUME_HELP})")
    vs = _voxel_size(voxel_size, src)
    names = _materials(materials, src)
    if lab.dtype == bool:
        lab = lab.view(np.uint8)
    if lab.size and lab.min() < 0:
        raise SampleError(f"{src}: labels must be >= 0, got {int(lab.min())}")
    if lab.size and int(lab.max()) >= len(names):
        raise SampleError(
            f"{src}: label {int(lab.max())} has no material; materials has {len(names)} entries "
            f"({', '.join(f'{i}={m}' for i, m in enumerate(names))})"
        )
    # crop to the non-air content (the scans of label_extent and _present hold one slab at a time)
    lo, hi, count = label_extent(lab) if lab.size else (None, None, 0)
    if not count:
        raise SampleError(f"{src}: the volume holds only air (label 0)")
    (k0, j0, i0), (k1, j1, i1) = lo, hi + 1
    crop = np.ascontiguousarray(lab[k0:k1, j0:j1, i0:i1]).astype(np.uint8 if len(names) <= 256 else np.uint16)
    used = [k for k in _present(crop, len(names)) if k != 0]
    crop.setflags(write=False)
    dz, dy, dx = vs
    shapes = [
        (VoxelShape(crop, vs, (crop.shape[2] * dx / 2, crop.shape[1] * dy / 2, crop.shape[0] * dz / 2), k), names[k])
        for k in used
    ]
    return mount_shapes(name, shapes, absorber_materials=absorber_materials, holder=holder, source=src)


def _present(labels: np.ndarray, n: int) -> list[int]:
    """The label values in ``[0, n)`` that occur in ``labels``, counted one ``z`` slab at a time."""
    seen = np.zeros(n, bool)
    step = max(1, (1 << 22) // max(1, labels[0].size))
    for k in range(0, labels.shape[0], step):
        seen |= np.bincount(labels[k : k + step].reshape(-1), minlength=n)[:n] > 0
    return [int(k) for k in np.flatnonzero(seen)]


def sample_from_mesh(
    vertices,
    faces,
    *,
    material: str = "pmma",
    name: str = "mesh",
    absorber_materials=None,
    holder: Holder | None = None,
    source: str | None = None,
) -> Sample:
    """A one-material sample from a closed triangle mesh (vertices in mm)."""
    get_material(material)
    if material == "air":
        raise SampleError(f"{source or name}: a mesh sample cannot be made of 'air'")
    return mount_shapes(
        name,
        [(MeshShape(vertices, faces), material)],
        absorber_materials=absorber_materials,
        holder=holder,
        source=source or name,
    )


def _sidecar(path: Path, required: bool) -> dict:
    side = path.with_suffix(".json")
    if not side.is_file():
        if required:
            raise SampleError(
                f"{path}: needs a sidecar {side.name} with voxel_size (mm) and materials "
                "(names, index = label, 0 = air)"
            )
        return {}
    try:
        data = json.loads(side.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise SampleError(f"{side}: cannot read the sidecar ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise SampleError(f"{side}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise SampleError(f"{side}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise SampleError(f"{side}: must hold a JSON object, got {type(data).__name__}")
    allowed = {"voxel_size", "materials", "absorber_materials", "material", "name"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SampleError(f"{side}: unknown keys {unknown}; allowed: {', '.join(sorted(allowed))}")
    for key in ("name", "material"):
        if key in data and not isinstance(data[key], str):
            raise SampleError(f"{side}: {key} must be a string, got {data[key]!r}")
    if "absorber_materials" in data:
        data["absorber_materials"] = _names(data["absorber_materials"], str(side), "absorber_materials")
    return data


def _npz_array(data, key: str, path: Path) -> np.ndarray:
    try:
        return data[key]
    except _READ_ERRORS as exc:  # an object array (pickled), a truncated or corrupt member
        raise SampleError(
            f"{path}: cannot read array {key!r} ({exc}); .npz arrays must be plain numbers or strings"
        ) from None


def _read_npz(p: Path) -> tuple:
    """``(labels, voxel_size, materials, absorber_materials)`` of an ``.npz``; ``None`` for a missing array."""
    src = str(p)
    with open(p, "rb") as fh:  # closed even when np.load fails on a corrupt file
        try:
            data = np.load(fh, allow_pickle=False)
        except _READ_ERRORS as exc:
            raise SampleError(f"{p}: cannot read the .npz ({exc})") from None
        if not hasattr(data, "files"):  # a single .npy array under an .npz name
            raise SampleError(f"{p}: not an .npz archive (np.savez writes one; {_VOLUME_HELP})")
        keys = set(data.files)
        if "labels" not in keys:
            raise SampleError(f"{p}: missing array 'labels' (arrays: {sorted(keys)}; {_VOLUME_HELP})")
        labels, vs, mats, file_abs = (
            _npz_array(data, key, p) if key in keys else None
            for key in ("labels", "voxel_size", "materials", "absorber_materials")
        )
        data.close()
        if file_abs is not None:
            file_abs = _names(file_abs, src, "absorber_materials")
    return labels, vs, mats, file_abs


def load_sample(
    path: str | Path,
    *,
    material: str | None = None,
    absorber_materials=None,
    name: str | None = None,
    holder: Holder | None = None,
) -> Sample:
    """Import a sample file (``.npz``, ``.npy``, ``.tif``/``.tiff`` + ``.json``, ``.stl``).

    Args:
        path: the file.
        material: the material of an ``.stl`` mesh (default: its sidecar's, else ``"pmma"``).
        absorber_materials: overrides the file's / the default absorber materials.
        name: the sample's name; default the file stem.
        holder: default the standard holder.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in IMPORT_SUFFIXES:
        raise SampleError(f"{p}: unsupported file type {suffix!r}; allowed: {', '.join(IMPORT_SUFFIXES)}")
    if not p.is_file():
        raise SampleError(f"{p}: no such file")
    src = str(p)
    if suffix == ".stl":
        side = _sidecar(p, required=False)
        import trimesh

        try:
            mesh = trimesh.load(p, force="mesh")
        except _READ_ERRORS as exc:  # trimesh raises several types for unreadable files
            raise SampleError(f"{p}: cannot read the STL ({exc})") from None
        if mesh.faces.size == 0:
            raise SampleError(f"{p}: the mesh has no faces")
        if not mesh.is_watertight:
            raise SampleError(
                f"{p}: the mesh is not watertight; a solid needs a closed surface (fix it, e.g. in a mesh repair tool)"
            )
        mat = material if material is not None else str(side.get("material", "pmma"))
        absorbers = absorber_materials if absorber_materials is not None else side.get("absorber_materials")
        return sample_from_mesh(
            mesh.vertices,
            mesh.faces,
            material=mat,
            name=name or side.get("name") or p.stem,
            absorber_materials=absorbers,
            holder=holder,
            source=src,
        )
    if material is not None:
        raise SampleError(f"{p}: the material keyword is for meshes; a labelled volume names its materials")
    if suffix == ".npz":
        labels, vs, mats, file_abs = _read_npz(p)
        side = {}
    else:
        side = _sidecar(p, required=True)
        if suffix == ".npy":
            try:
                labels = np.load(p, allow_pickle=False)
            except _READ_ERRORS as exc:
                raise SampleError(f"{p}: cannot read the .npy ({exc})") from None
        else:
            import tifffile

            try:
                labels = tifffile.imread(p)
            except _READ_ERRORS as exc:
                raise SampleError(f"{p}: cannot read the TIFF stack ({exc})") from None
        vs, mats, file_abs = side.get("voxel_size"), side.get("materials"), side.get("absorber_materials")
    absorbers = absorber_materials if absorber_materials is not None else file_abs
    return sample_from_labels(
        labels,
        vs,
        mats,
        name=name or side.get("name") or p.stem,
        absorber_materials=absorbers,
        holder=holder,
        source=src,
    )
