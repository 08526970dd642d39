"""The measurement model: tube spectrum, per-material path lengths, detector and noise.

**Per-material path lengths.** ``simulate`` voxelises the sample on the simulation grid, the
config's final reconstruction grid refined by ``physics.supersample`` (no inverse crime), and
forward-projects one volume per material: the fraction of each simulation voxel occupied by
that material, estimated from sub-samples no more than ``physics.antialias_mm`` apart (so
the 1 mm plate of paper sample 2 is not lost between the voxel centres of a 1 mm grid; with
``antialias_mm = 0`` the fraction is 0 or 1 from the voxel centre). The holder's calibration
spheres and body are not voxelised: their path lengths are added analytically (see **Exact
holder** below). Each material volume is cropped to the box it occupies and cut into slabs of bounded size before
projection: the
projector is linear and zero outside its grid, so the sum over crops is the projection of the
whole grid. The result ``L`` is ``(M, V, rows, cols)`` mm.

**Exact holder** (``analytic_holder``, ``analytic_paths``). The calibration measures the sphere
shadows to a hundredth of a pixel, finer than a voxelised sphere's shadow is right (on the
``fast`` scale's 1 mm grid a 2.5 mm sphere is a few dozen voxels, its shadow blurred and biased
by about a raw pixel). So ``simulate`` leaves the holder's calibration spheres out of the
voxelised volumes -- the voxels keep the material around them, the holder's POM -- and adds each
sphere's exact chord ``2 sqrt(R^2 - d^2)`` (``d`` the ray's distance from its centre,
``ctgym.samples.chords``) to its material and subtracts it from the host material it displaces.
The holder's body parts that nothing else overlaps (the POM disc and the whole stem, also below
the grid) are rendered exactly the same way. A detector pixel integrates over its area; the model
averages the *path lengths* of ``SPHERE_SUBPIXELS`` x ``SPHERE_SUBPIXELS`` sub-rays on a regular
grid over each pixel (not the intensities ``exp(-mu L)``): exact for the line integral of a
monochromatic beam, an approximation of the detected intensity where the path changes within a
pixel (a rim), overstating ``-log`` there by about ``var(mu L) / 2`` over the pixel, a few 1e-3
at the fast scale's sphere rims. Pixels where the path is linear across the pixel (its centre
value equals the mean of its corners' to ``_LINEAR_TOL_MM``) take the centre value, which is
then the same mean; only the pixels of a part's projected bounding box are evaluated. Ground
truths and reconstruction grids keep the voxelised holder. A sphere is rendered so only where it
is whole (no later sample part overrides it) in one host material, a body part only where no
other part's bounding box shares volume with its own; others stay voxelised.

**Spectrum** (``tube_spectrum``). No spectrum package is available offline, so a documented
model is used, sampled in bins of ``energy_bin_kev`` from 1 keV to ``kvp``:

* bremsstrahlung continuum by Kramers' law, photons per unit energy
  ``N(E) ~ Z (kVp - E) / E`` (H. A. Kramers, Phil. Mag. 46, 836 (1923)), integrated over
  each bin exactly: ``kVp ln(b / a) - (b - a)``;
* tungsten K lines when ``kvp`` exceeds the K edge (69.525 keV): K-alpha at 59.3 keV and
  K-beta at 67.2 keV, in the ratio 0.8 : 0.2, with a total photon number of
  ``0.07 ((U - 1) / (U_100 - 1))^1.63`` times the continuum photons above 10 keV, where
  ``U = kVp / 69.525`` and ``U_100`` is ``U`` at 100 kVp (the ``(U - 1)^1.63`` growth of
  characteristic emission of Green and Cosslett, Brit. J. Appl. Phys. 1, 425 (1968); the 7 %
  at 100 kVp is this model's normalisation, of the order tabulated for tungsten anodes);
* filtered by the tube's beryllium window (``window_be_mm``) and the aluminium pre-filter
  (``filter_al_mm``), ``exp(-mu_Be(E) t_Be - mu_Al(E) t_Al)`` with xraydb attenuation.

Anode self-absorption, the heel effect and air are not modelled.

**Detector.** Energy-integrating: the signal of a pixel is proportional to the absorbed
energy, so each energy is weighted by ``E``:

    I / I0 = sum_E S(E) E exp(-sum_m mu_m(E) L_m) / sum_E S(E) E

with ``S`` the filtered spectrum and ``mu_m(E)`` from the material table (1/mm). The count is
this transmission times ``N0`` photon-equivalents, ``N0`` being ``photons_per_pixel`` per
*binned* pixel (a raw pixel of ``b x b`` binning gets ``photons_per_pixel / b^2``), and noise
is Poisson in those photon-equivalents (the Swank factor of energy weighting is neglected, so
the variance of a count equals its mean), plus Gaussian electronic noise of
``electronic_noise`` photons per simulated (raw) pixel. Counts are then clamped to at least
``COUNT_FLOOR`` = 0.5 photon and ``projections = -log(counts / flat)``, so photon starvation
behind an absorber gives large finite values, never NaN or inf. ``flat`` is the noise-free
unattenuated count ``N0``.

**Monochromatic mode** (``polychromatic: false``): one energy, ``mono_energy_kev``, and each
material's table value ``mu(E_mono)`` -- at the default 45 keV aluminium / PMMA is 4.67,
the paper's 7.0 / 1.5. Noise-free (``noise: false``) data are exact: monochromatic
projections equal the line integral ``sum_m mu_m L_m`` to float rounding; polychromatic ones
are ``-log`` of the transmission computed in the log domain (finite at any thickness). In
noise-free mode counts are ``N0 exp(-projections)`` and are not floored.

**Effective energy** (``effective_energy_kev``, ``effective_mu``, ``ground_truth_volume``):
the energy of a monochromatic beam with the spectrum's first half-value layer in aluminium,
about 40 keV for the default 90 kVp / 1 mm Al (HVL 4.5 mm Al); ground truths are
``mu(E_eff)`` per material.

**Binning.** Acquisitions are simulated at the raw detector resolution (calibration needs
fine pixels) and binned for reconstruction by ``bin_measurement``, which sums counts and flat
over ``b x b`` blocks and recomputes ``-log``.

Randomness: the numpy ``Generator`` passed in seeds a torch ``Generator`` on the target
device (one draw), so the same seed gives the same data bit for bit on one device.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from ctgym.config import Config, PhysicsConfig
from ctgym.ct.projector import Projector
from ctgym.errors import ConfigError, GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry
from ctgym.samples.chords import ray_chords
from ctgym.samples.materials import get_material, mu_per_mm
from ctgym.samples.sample import LRUCache, Sample
from ctgym.samples.shapes import Cylinder, Sphere

__all__ = [
    "COUNT_FLOOR",
    "LineResponse",
    "Measurement",
    "Spectrum",
    "analytic_holder",
    "analytic_paths",
    "antialias_factor",
    "attenuation_table",
    "bin_measurement",
    "detector_spectrum",
    "effective_energy_kev",
    "effective_mu",
    "ground_truth_volume",
    "material_fractions",
    "material_paths",
    "measure_from_paths",
    "simulate",
    "simulation_geometry",
    "tube_spectrum",
]

COUNT_FLOOR = 0.5
"""Counts are clamped to at least this many photons before the log (noisy data only)."""

SPHERE_SUBPIXELS = 4
"""Sub-rays per pixel side over which the exact holder parts' path lengths are averaged."""

W_K_EDGE_KEV = 69.525
W_K_LINES_KEV = (59.3, 67.2)
W_K_LINE_SHARES = (0.8, 0.2)
_K_FRACTION_AT_100KVP = 0.07
_E_MIN_KEV = 1.0
_SLAB_VOXELS = 1 << 27  # voxels of one projected crop (512 MB as float32)
_FRACTION_CACHE_BYTES = 1 << 29
_LSE_ELEMENTS = 1 << 23  # (energy, pixel) exponents held at once (64 MB in float64)


@dataclass(frozen=True, eq=False)
class Measurement:
    """One simulated acquisition.

    Attributes:
        projections: ``(V, rows, cols)`` float32, ``-log(counts / flat)``.
        counts: ``(V, rows, cols)`` float32 detected photon(-equivalent)s, on the same device.
        flat: the noise-free unattenuated count of one pixel (the flat field ``I0``).
    """

    projections: torch.Tensor
    counts: torch.Tensor
    flat: float

    def __post_init__(self):
        if self.projections.shape != self.counts.shape or self.projections.ndim != 3:
            raise GeometryError(
                f"projections and counts must both be (V, rows, cols), got {tuple(self.projections.shape)} "
                f"and {tuple(self.counts.shape)}"
            )

    def __repr__(self) -> str:
        return (
            f"Measurement(shape={tuple(self.projections.shape)}, flat={self.flat:g}, device={self.projections.device})"
        )


@dataclass(frozen=True, eq=False)
class Spectrum:
    """A sampled spectrum as seen by the detector.

    Attributes:
        energies_kev: ``(E,)`` bin energies.
        photons: ``(E,)`` relative photon numbers after filtration, summing to 1.
        weights: ``(E,)`` detector weights ``photons * E``, normalised to sum to 1.
    """

    energies_kev: np.ndarray
    photons: np.ndarray
    weights: np.ndarray

    @property
    def mean_energy_kev(self) -> float:
        """Photon-number mean energy."""
        return float(self.photons @ self.energies_kev)


@lru_cache(maxsize=32)
def _tube_spectrum(kvp: float, filter_al_mm: float, energy_bin_kev: float, window_be_mm: float) -> Spectrum:
    n = math.ceil(kvp / energy_bin_kev - 1e-9)
    lo = np.arange(n) * energy_bin_kev
    hi = np.minimum(lo + energy_bin_kev, kvp)
    keep = hi > _E_MIN_KEV
    lo, hi = np.maximum(lo[keep], _E_MIN_KEV), hi[keep]
    energies = (lo + hi) / 2  # (E,)
    photons = kvp * np.log(hi / lo) - (hi - lo)  # Kramers, integrated over each bin
    if kvp > W_K_EDGE_KEV:
        u, u100 = kvp / W_K_EDGE_KEV, 100.0 / W_K_EDGE_KEV
        above = energies >= 10.0
        total_k = _K_FRACTION_AT_100KVP * ((u - 1) / (u100 - 1)) ** 1.63 * photons[above].sum()
        for line, share in zip(W_K_LINES_KEV, W_K_LINE_SHARES, strict=True):
            i = int(np.argmin(np.abs(energies - line)))
            photons[i] += share * total_k
    filt = np.exp(-mu_per_mm("aluminium", energies) * filter_al_mm - mu_per_mm("beryllium", energies) * window_be_mm)
    photons = photons * filt
    if photons.sum() <= 0 or not np.all(np.isfinite(photons)):
        raise ConfigError(
            f"the filtered spectrum is empty (kvp={kvp}, filter_al_mm={filter_al_mm}, window_be_mm={window_be_mm})"
        )
    photons = photons / photons.sum()
    weights = photons * energies
    weights = weights / weights.sum()
    for a in (energies, photons, weights):
        a.setflags(write=False)
    return Spectrum(energies, photons, weights)


def tube_spectrum(physics_cfg: PhysicsConfig) -> Spectrum:
    """The filtered tungsten spectrum of ``physics_cfg`` (see the module docstring), cached."""
    return _tube_spectrum(
        float(physics_cfg.kvp),
        float(physics_cfg.filter_al_mm),
        float(physics_cfg.energy_bin_kev),
        float(physics_cfg.window_be_mm),
    )


def detector_spectrum(physics_cfg: PhysicsConfig) -> Spectrum:
    """The spectrum the model integrates over: the tube's, or one line at ``mono_energy_kev``."""
    if physics_cfg.polychromatic:
        return tube_spectrum(physics_cfg)
    one = np.ones(1)
    one.setflags(write=False)
    e = np.array([float(physics_cfg.mono_energy_kev)])
    e.setflags(write=False)
    return Spectrum(e, one, one)


def attenuation_table(materials, physics_cfg: PhysicsConfig) -> np.ndarray:
    """``(M, E)`` float64 attenuation (1/mm) of ``materials`` at the detector spectrum's energies."""
    e = detector_spectrum(physics_cfg).energies_kev
    return np.stack([mu_per_mm(m, e) for m in materials]) if len(materials) else np.zeros((0, e.size))


class LineResponse:
    """The detector's noise-free ``-log`` value as a function of path lengths, and its gradient.

    ``p(L) = -log sum_E w_E exp(-sum_m mu_mE L_m)`` over the detector spectrum (one line in
    monochromatic mode, where ``p`` is linear), the value ``measure_from_paths`` computes before
    noise, for arrays of any shape (NumPy in and out, float64). The gradient ``dp/dL_m`` is the
    attenuation of ``m`` averaged over the spectrum hardened by ``L``: the beam-hardening a model
    of the image needs where it must be exact (the calibration's sphere shadows).

    Args:
        materials: ``M`` material names.
        physics_cfg: the measurement model (spectrum and mode).
        single: work in float32 (values good to about 3e-7, in under half the time: NumPy's
            float32 exponential is vectorised; the calibration's shadows, against pixel noise of
            1e-2), else float64.
    """

    def __init__(self, materials, physics_cfg: PhysicsConfig, single: bool = False):
        self.materials = tuple(materials)
        weights = detector_spectrum(physics_cfg).weights
        lit = weights > 0  # energies the detector sees at all (the filtered tube leaves some empty)
        self._dtype = np.float32 if single else np.float64
        self._log_w = np.log(weights[lit]).astype(self._dtype)  # (E,)
        self._mu = np.ascontiguousarray(
            attenuation_table(self.materials, physics_cfg)[:, lit], dtype=self._dtype
        )  # (M, E)

    def __call__(self, lengths) -> tuple[np.ndarray, np.ndarray]:
        """``lengths`` ``(M, ...)`` mm -> ``(p (...), dp/dL (M, ...))``."""
        ln = np.asarray(lengths, dtype=np.float64)
        if ln.ndim < 1 or ln.shape[0] != len(self.materials):
            raise GeometryError(
                f"lengths must be (M, ...) with M = {len(self.materials)} materials "
                f"{self.materials}, got shape {ln.shape}"
            )
        flat = ln.reshape(len(self.materials), -1).astype(self._dtype)  # (M, P)
        a = self._log_w[:, None] - self._mu.T @ flat  # (E, P)
        top = a.max(axis=0)
        e = np.exp(a - top)
        total = e.sum(axis=0, dtype=np.float64)  # sums over the spectrum in double either way
        value = -(top + np.log(total))
        grad = (self._mu @ e) / total  # (M, P)
        return value.reshape(ln.shape[1:]), grad.reshape(ln.shape)


def _bisect(f, lo: float, hi: float, iterations: int = 80) -> float:
    """The root of a function that changes sign on ``[lo, hi]`` (f(lo) < 0 < f(hi))."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@lru_cache(maxsize=32)
def _effective_energy(kvp: float, filter_al_mm: float, energy_bin_kev: float, window_be_mm: float) -> float:
    spec = _tube_spectrum(kvp, filter_al_mm, energy_bin_kev, window_be_mm)
    mu_al = mu_per_mm("aluminium", spec.energies_kev)
    log_w = np.log(spec.weights)

    def excess(t):  # -log T(t) - ln 2 for t mm of aluminium
        a = log_w - mu_al * t
        return -(a.max() + np.log(np.exp(a - a.max()).sum())) - math.log(2.0)

    hvl = _bisect(excess, 0.0, 1e4)
    target = math.log(2.0) / hvl
    return _bisect(lambda e: target - float(mu_per_mm("aluminium", e)), 2.0, 1000.0)


def effective_energy_kev(physics_cfg: PhysicsConfig) -> float:
    """The effective energy of the beam, keV: the energy of a monochromatic beam with the same
    first half-value layer in aluminium (the classical definition); ``mono_energy_kev`` in
    monochromatic mode. About 40 keV for the default 90 kVp, 1 mm Al spectrum."""
    if not physics_cfg.polychromatic:
        return float(physics_cfg.mono_energy_kev)
    return _effective_energy(
        float(physics_cfg.kvp),
        float(physics_cfg.filter_al_mm),
        float(physics_cfg.energy_bin_kev),
        float(physics_cfg.window_be_mm),
    )


def effective_mu(material: str, physics_cfg: PhysicsConfig) -> float:
    """Attenuation of ``material`` at the beam's effective energy, 1/mm (for ground truths and metrics).

    ``mu(E_eff)`` with ``E_eff = effective_energy_kev(physics_cfg)``: the spectrum enters
    through its aluminium half-value layer, so an aluminium slab of one HVL measures exactly
    ``effective_mu * HVL = ln 2``. It is close to what a reconstruction of a few-mm object shows
    (the thin-object limit ``sum_E w(E) mu(E)`` is dominated by the soft tail of the spectrum
    and overstates aluminium by about 60 %). In monochromatic mode it is ``mu(E_mono)``.
    """
    get_material(material)
    return float(mu_per_mm(material, effective_energy_kev(physics_cfg)))


def _torch_generator(rng: np.random.Generator, device: torch.device) -> torch.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    gen = torch.Generator(device=device)
    gen.manual_seed(int(rng.integers(0, 2**63 - 1)))
    return gen


def measure_from_paths(
    paths,
    materials,
    physics_cfg: PhysicsConfig,
    rng: np.random.Generator | None,
    *,
    photons_per_pixel: float | None = None,
    device: torch.device | str | None = None,
) -> Measurement:
    """Detector data from per-material path lengths.

    Args:
        paths: ``(M, V, rows, cols)`` path lengths in mm (tensor or array), one per material.
        materials: ``M`` material names.
        physics_cfg: the measurement model.
        rng: numpy generator for the noise; unused (may be ``None``) when ``noise`` is off.
        photons_per_pixel: unattenuated photons of one of these pixels; default
            ``physics_cfg.photons_per_pixel`` (the pixels are binned pixels).
        device: torch device; default the device of ``paths`` (CPU for arrays).

    Returns:
        ``Measurement`` with ``(V, rows, cols)`` float32 projections and counts.
    """
    if isinstance(paths, torch.Tensor):
        dev = torch.device(device) if device is not None else paths.device
        lengths = paths.to(dev)
    else:
        dev = torch.device(device if device is not None else "cpu")
        lengths = torch.as_tensor(np.asarray(paths, dtype=np.float32), device=dev)
    materials = tuple(materials)
    if lengths.ndim != 4 or lengths.shape[0] != len(materials):
        raise GeometryError(
            f"paths must be (M, V, rows, cols) with M = {len(materials)} materials, got {tuple(lengths.shape)}"
        )
    n0 = float(physics_cfg.photons_per_pixel if photons_per_pixel is None else photons_per_pixel)
    if not n0 > 0:
        raise ConfigError(f"photons_per_pixel must be > 0, got {n0}")
    # float64 on CPU for exactness; float32 on accelerators (finite in the log domain either way)
    work = torch.float64 if dev.type == "cpu" else torch.float32
    lengths = lengths.to(work)
    spec = detector_spectrum(physics_cfg)
    mu = torch.as_tensor(attenuation_table(materials, physics_cfg), dtype=work, device=dev)  # (M, E)
    shape = tuple(lengths.shape[1:])
    if not physics_cfg.polychromatic or spec.energies_kev.size == 1:
        line = (
            torch.einsum("m,mvrc->vrc", mu[:, 0], lengths) if materials else torch.zeros(shape, dtype=work, device=dev)
        )
        proj = line  # (V, rows, cols), exactly sum_m mu_m L_m
    else:
        # -log sum_E w_E exp(-sum_m mu_mE L_m): the exponents of all energies as one (E, M) x (M, P)
        # product, then a stable log-sum-exp over E, in pixel blocks of bounded memory. Pixels no
        # material crosses all get the same value, that of a zero path, computed once.
        log_w = torch.as_tensor(np.log(spec.weights), dtype=work, device=dev)  # (E,)
        flat_l = lengths.reshape(len(materials), -1)  # (M, P)
        proj = (-torch.logsumexp(log_w, dim=0)).expand(flat_l.shape[1]).clone()  # (P,)
        hit = (
            torch.nonzero((flat_l != 0).any(dim=0)).view(-1)
            if materials
            else torch.zeros(0, dtype=torch.int64, device=dev)
        )
        block = max(1, _LSE_ELEMENTS // log_w.numel())
        for lo in range(0, hit.numel(), block):
            idx = hit[lo : lo + block]
            a = log_w[:, None] - mu.T @ flat_l[:, idx]  # (E, p)
            proj[idx] = -torch.logsumexp(a, dim=0)
        proj = proj.view(shape)  # (V, rows, cols)
    if not physics_cfg.noise:
        return Measurement(proj.to(torch.float32), (n0 * torch.exp(-proj)).to(torch.float32), n0)
    if rng is None:
        raise ConfigError("noise is on: pass a numpy Generator as rng")
    gen = _torch_generator(rng, dev)
    expected = n0 * torch.exp(-proj)  # (V, rows, cols)
    counts = torch.poisson(expected, generator=gen)
    if physics_cfg.electronic_noise > 0:
        counts = counts + physics_cfg.electronic_noise * torch.randn(shape, generator=gen, dtype=work, device=dev)
    counts = torch.clamp(counts, min=COUNT_FLOOR)
    proj = -torch.log(counts / n0)
    return Measurement(proj.to(torch.float32), counts.to(torch.float32), n0)


def bin_measurement(measurement: Measurement, binning: int) -> Measurement:
    """Sum counts and flat over ``binning x binning`` pixel blocks and recompute ``-log``.

    The binned projection is ``-log(sum counts / sum flat)``, evaluated in the log domain from
    the raw projections so that it stays exact and finite for noise-free data too.
    """
    b = int(binning)
    v, rows, cols = measurement.projections.shape
    if b != binning or b < 1 or rows % b or cols % b:
        raise GeometryError(f"binning must be a positive divisor of rows={rows} and cols={cols}, got {binning!r}")
    if b == 1:
        return measurement
    p = measurement.projections.to(torch.float64).reshape(v, rows // b, b, cols // b, b)
    proj = -(torch.logsumexp(-p, dim=(2, 4)) - math.log(b * b))  # (V, rows/b, cols/b)
    counts = measurement.counts.to(torch.float64).reshape(v, rows // b, b, cols // b, b).sum(dim=(2, 4))
    return Measurement(proj.to(torch.float32), counts.to(torch.float32), measurement.flat * b * b)


# --- material volumes and paths ---------------------------------------------------------


def antialias_factor(vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig) -> int:
    """Sub-samples per axis per voxel so that they are at most ``antialias_mm`` apart (1 if off)."""
    if physics_cfg.antialias_mm <= 0:
        return 1
    return max(1, math.ceil(max(vol_geom.voxel_size) / physics_cfg.antialias_mm - 1e-9))


def simulation_geometry(config: Config) -> VolumeGeometry:
    """The grid measurements are simulated on: the final grid refined by ``supersample``."""
    return config.recon.final_geometry().refined(config.physics.supersample)


_LABELS_ON_DEVICE = LRUCache(2)
_FRACTIONS = LRUCache(4)
_TRUTH = LRUCache(8)
_TRUTH_CACHE_VOXELS = 1 << 21  # ground truths up to 8 MB are kept


def _device_labels(sample: Sample, grid: VolumeGeometry, device: torch.device) -> torch.Tensor:
    """``uint8 (nz, ny, nx)`` labels of ``grid`` as a tensor on ``device`` (cached)."""
    key = (sample.key, grid, str(device))
    hit = _LABELS_ON_DEVICE.get(key)
    if hit is None:
        labels = sample.labels(grid)
        if device.type == "cpu":
            with warnings.catch_warnings():  # shared read-only array: never written through
                warnings.simplefilter("ignore", UserWarning)
                hit = torch.from_numpy(labels)
        else:
            hit = torch.from_numpy(np.ascontiguousarray(labels).copy()).to(device)
        _LABELS_ON_DEVICE.put(key, hit)
    return hit


def _index_span(axis: np.ndarray, lo: float, hi: float, half: float) -> tuple[int, int]:
    """Indices ``[a, b)`` of voxels (centres ``axis``, half-width ``half``) touching ``[lo, hi]``."""
    return int(np.searchsorted(axis, lo - half, side="left")), int(np.searchsorted(axis, hi + half, side="right"))


def _crops(sample: Sample, vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig, device: torch.device):
    """The non-air materials' fraction slabs.

    Returns ``(names, [(fractions, slab grid, centre offset xyz mm, (k, j, i) start)])``.

    One crop holds all materials: the union of the bounding boxes of every non-air part (a
    conservative box: voxels of other materials inside it simply get fraction 0), cut into
    z-slabs of at most ``_SLAB_VOXELS`` voxels per material, each slab a ``(M, nz', ny', nx')``
    stack of the fractions in the order of ``names`` (materials with no voxel are left out).
    """
    f = antialias_factor(vol_geom, physics_cfg)
    labels = _device_labels(sample, vol_geom.refined(f), device)
    axes = [vol_geom.axis_mm(a) for a in ("x", "y", "z")]
    halves = [vol_geom.voxel_size[2], vol_geom.voxel_size[1], vol_geom.voxel_size[0]]
    ids = [m for m, name in enumerate(sample.materials) if m != 0]
    boxes = [p.shape.bounds() for p in sample.all_parts if p.material != "air" and p.material in sample.materials]
    if not ids or not boxes:
        return (), []
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    (x0, x1), (y0, y1), (z0, z1) = (_index_span(axes[a], lo[a], hi[a], halves[a] / 2) for a in range(3))
    if x0 >= x1 or y0 >= y1 or z0 >= z1:
        return (), []
    ny, nx = y1 - y0, x1 - x0
    step = max(1, _SLAB_VOXELS // (ny * nx * len(ids)))
    slabs, present = [], torch.zeros(len(ids), dtype=torch.bool)
    for k in range(z0, z1, step):
        kk = min(k + step, z1)
        frac = torch.empty((len(ids), kk - k, ny, nx), dtype=torch.float32, device=device)  # (M, nz', ny', nx')
        block = labels[k * f : kk * f, y0 * f : y1 * f, x0 * f : x1 * f]
        for c, m in enumerate(ids):
            one = (block == m).to(torch.float32)
            frac[c] = F.avg_pool3d(one[None, None], kernel_size=f)[0, 0] if f > 1 else one
        here = frac.reshape(len(ids), -1).any(dim=1).cpu()
        if not bool(here.any()):
            continue
        present |= here
        slab = VolumeGeometry((kk - k, ny, nx), vol_geom.voxel_size)
        offset = (
            np.array(
                [
                    axes[0][x0] + axes[0][x1 - 1],
                    axes[1][y0] + axes[1][y1 - 1],
                    axes[2][k] + axes[2][kk - 1],
                ]
            )
            / 2
        )
        slabs.append((frac, slab, offset, (k, y0, x0)))
    keep = torch.nonzero(present).view(-1).tolist()
    if not keep:
        return (), []
    if len(keep) < len(ids):
        slabs = [(frac[keep].contiguous(), slab, offset, start) for frac, slab, offset, start in slabs]
    return tuple(sample.materials[ids[c]] for c in keep), slabs


def material_fractions(
    sample: Sample, vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig, device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """Per non-air material, the ``(nz, ny, nx)`` float32 fraction of each voxel it occupies."""
    dev = torch.device(device)
    names, slabs = _crops(sample, vol_geom, physics_cfg, dev)
    vol = torch.zeros((len(names), *vol_geom.shape), dtype=torch.float32, device=dev)  # (M, nz, ny, nx)
    for frac, _, _, (k, j, i) in slabs:
        vol[:, k : k + frac.shape[1], j : j + frac.shape[2], i : i + frac.shape[3]] = frac
    return {name: vol[c] for c, name in enumerate(names)}


def _shifted(geom: ConeBeamGeometry, offset_xyz: np.ndarray) -> ConeBeamGeometry:
    """The geometry seen from a grid centred at ``offset_xyz`` instead of the origin."""
    return ConeBeamGeometry(geom.src - offset_xyz, geom.det - offset_xyz, geom.u, geom.v, geom.det_shape)


def material_paths(
    sample: Sample,
    vol_geom: VolumeGeometry,
    geom: ConeBeamGeometry,
    physics_cfg: PhysicsConfig,
    device: torch.device | str = "cpu",
) -> tuple[tuple[str, ...], torch.Tensor]:
    """Path lengths of every non-air material of ``sample`` on the grid ``vol_geom``.

    Returns:
        ``(materials, paths)``: ``M`` names and a ``(M, V, rows, cols)`` float32 tensor in mm.
    """
    dev = torch.device(device)
    key = (sample.key, vol_geom, physics_cfg.antialias_mm, str(dev))
    crops = _FRACTIONS.get(key)
    if crops is None:
        crops = _crops(sample, vol_geom, physics_cfg, dev)
        nbytes = sum(c[0].numel() * 4 for c in crops[1])
        if nbytes <= _FRACTION_CACHE_BYTES:
            _FRACTIONS.put(key, crops)
    names, slabs = crops
    paths = torch.zeros(
        (len(names), geom.n_views, *geom.det_shape), dtype=torch.float32, device=dev
    )  # (M, V, rows, cols)
    for frac, slab, offset, _ in slabs:  # every material of a slab in one pass: one plan, shared grids
        paths += Projector(slab, _shifted(geom, offset), dev, share_plans=False).forward(frac)  # planned once
    return tuple(names), paths


def _outside_grid_paths(sample: Sample, grid: VolumeGeometry, geom: ConeBeamGeometry) -> dict[str, np.ndarray]:
    """Exact path lengths ``(V, rows, cols)`` through the parts of unbounded holder parts (the
    stem) that lie below the simulation grid, per material.

    The stem runs from the holder down to the gripper, out of the simulated cube; its part
    outside the grid is rendered analytically (``ctgym.samples.chords``), so the detector sees
    the whole rod, as the calibration's shadow model assumes.
    """
    z_low = -grid.extent_mm[0] / 2.0
    out: dict[str, np.ndarray] = {}
    for part in sample.holder.parts:
        shape = part.shape
        if part.bounded or type(shape).__name__ != "Cylinder" or abs(abs(shape.axis[2]) - 1.0) > 1e-12:
            continue
        lo = shape.centre_mm[2] - shape.length_mm / 2.0
        hi = min(shape.centre_mm[2] + shape.length_mm / 2.0, z_low)
        if hi <= lo:
            continue
        below = Cylinder((shape.centre_mm[0], shape.centre_mm[1], (lo + hi) / 2.0), shape.radius_mm, hi - lo)
        rows, cols = geom.det_shape
        c = np.arange(cols) - (cols - 1) / 2.0
        r = np.arange(rows) - (rows - 1) / 2.0
        acc = np.zeros((geom.n_views, rows, cols))
        for k in range(geom.n_views):
            pix = geom.det[k] + c[None, :, None] * geom.u[k] + r[:, None, None] * geom.v[k]  # (rows, cols, 3)
            d = pix - geom.src[k]
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            acc[k] = ray_chords(below, geom.src[k], d)
        out[part.material] = out.get(part.material, 0.0) + acc
    return out


def _add_paths(names, paths, extra: dict[str, np.ndarray]):
    """``paths`` ``(M, V, rows, cols)`` with ``extra`` per material added (new materials appended)."""
    names = list(names)
    for material, lengths in extra.items():
        t = torch.as_tensor(lengths, dtype=paths.dtype, device=paths.device)
        if material in names:
            paths[names.index(material)] += t
        else:
            names.append(material)
            paths = torch.cat([paths, t[None]])
    return tuple(names), paths


_ANALYTIC = LRUCache(8)


def _boxes_overlap(a, b, tol: float = 1e-6) -> bool:
    """Whether two ``(lo (3,), hi (3,))`` bounding boxes share a volume (touching faces do not)."""
    return bool(np.all(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]) > tol))


def analytic_holder(sample: Sample) -> tuple[Sample, tuple[tuple[object, str, str | None], ...]]:
    """The holder parts ``simulate`` renders exactly, and the sample left to voxelise.

    Returns ``(rest, parts)``: ``rest`` is ``sample`` without those parts (its holder keeps its
    sphere centres, only the parts go), ``parts`` is ``((shape, material, host), ...)`` for
    :func:`analytic_paths`:

    * a calibration sphere, if it is whole in ``sample`` (its centre and 14 points just inside its
      surface have its material) and the sample without the spheres has one material there, the
      ``host`` it displaces;
    * a body part ``ray_chords`` can render (``Cylinder``, ``Box``; the stem in full, also below
      the simulation grid) whose bounding box shares no volume with any other part's but the
      spheres': nothing overrides it and it displaces nothing (``host`` ``None``).

    Others stay voxelised (then a sphere's host is still the voxelised material around it).
    Cached per sample.
    """
    hit = _ANALYTIC.get(sample.key)
    if hit is not None:
        return hit
    holder = sample.holder
    centres = holder.sphere_centres_mm

    def is_cal(part) -> bool:
        return (
            isinstance(part.shape, Sphere)
            and len(centres) > 0
            and float(np.min(np.linalg.norm(centres - np.asarray(part.shape.centre_mm), axis=1))) < 1e-9
        )

    def without(parts_out) -> Sample:
        h = replace(holder, parts=tuple(p for p in holder.parts if p not in parts_out))
        return Sample(sample.name, sample.parts, absorber_materials=sample.absorber_materials, holder=h)

    cal = [p for p in holder.parts if is_cal(p)]
    no_spheres = without(cal) if cal else sample
    dirs = np.concatenate(
        [np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / np.sqrt(3)]
    )
    chosen: list = []
    for part in cal:
        shape = part.shape
        pts = np.asarray(shape.centre_mm) + np.concatenate([np.zeros((1, 3)), 0.98 * shape.radius_mm * dirs])
        whole = np.all(sample.labels_at(pts) == sample.label_of(part.material))
        host = no_spheres.labels_at(pts)
        if whole and np.all(host == host[0]):
            chosen.append((part, no_spheres.materials[int(host[0])]))
    others = [p for p in sample.all_parts if not is_cal(p)]
    for part in holder.parts:
        if is_cal(part) or part.material == "air" or type(part.shape).__name__ not in ("Cylinder", "Box"):
            continue
        box = part.shape.bounds()
        if not any(q is not part and _boxes_overlap(box, q.shape.bounds()) for q in others):
            chosen.append((part, None))
    out = (
        without([p for p, _ in chosen]) if chosen else sample,
        tuple((p.shape, p.material, host) for p, host in chosen),
    )
    _ANALYTIC.put(sample.key, out)
    return out


_LINEAR_TOL_MM = 1e-4
"""A pixel whose central path differs from the mean of its corners' by less than this (mm) is
taken as linear across the pixel (its mean path is the central one); others are sub-sampled."""


def analytic_paths(parts, geom: ConeBeamGeometry, subpixels: int = SPHERE_SUBPIXELS) -> dict[str, np.ndarray]:
    """Path lengths ``(V, rows, cols)`` mm, per material, of exactly rendered parts.

    Args:
        parts: ``((shape, material, host), ...)`` (:func:`analytic_holder`): each shape's chord
            (``ctgym.samples.chords.ray_chords``) is added to ``material`` and subtracted from
            ``host`` (the material it displaces; nothing for ``None`` or ``"air"``).
        geom: the views.
        subpixels: a pixel's path is the mean over ``subpixels x subpixels`` sub-rays at the
            centres of a regular grid over its area (see the module docstring). Pixels where
            the path is linear (its centre value is the mean of its four corners' to
            ``_LINEAR_TOL_MM``) take the central value: the same mean, for a fraction of the rays.
    """
    rows, cols = geom.det_shape
    n = int(subpixels)
    sub = (np.arange(n) + 0.5) / n - 0.5  # (n,) sub-ray offsets, pixels
    out: dict[str, np.ndarray] = {}
    for k in range(geom.n_views):
        s, d0, u, v = geom.src[k], geom.det[k], geom.u[k], geom.v[k]
        for shape, material, host in parts:
            box = _pixel_box(shape, s, d0, u, v, (rows, cols))
            if box is None:
                continue
            (r0, r1), (c0, c1) = box
            rc = np.arange(r0, r1) - (rows - 1) / 2.0
            cc = np.arange(c0, c1) - (cols - 1) / 2.0
            centre = _unit_rays(s, d0, u, v, *np.meshgrid(rc, cc, indexing="ij"))  # (h, w, 3)
            corner = _unit_rays(
                s, d0, u, v, *np.meshgrid(np.r_[rc - 0.5, rc[-1] + 0.5], np.r_[cc - 0.5, cc[-1] + 0.5], indexing="ij")
            )
            lc = ray_chords(shape, s, centre)  # (h, w)
            lk = ray_chords(shape, s, corner)  # (h + 1, w + 1)
            mean4 = 0.25 * (lk[:-1, :-1] + lk[1:, :-1] + lk[:-1, 1:] + lk[1:, 1:])
            ii, jj = np.nonzero(np.abs(lc - mean4) > _LINEAR_TOL_MM)
            path = lc
            if ii.size:
                e = _unit_rays(
                    s, d0, u, v, rc[ii][:, None, None] + sub[None, :, None], cc[jj][:, None, None] + sub[None, None, :]
                )  # (P, n, n, 3)
                path[ii, jj] = ray_chords(shape, s, e).mean(axis=(1, 2))
            for name, sign in ((material, 1.0), (host, -1.0)):
                if name is None or name == "air":
                    continue
                out.setdefault(name, np.zeros((geom.n_views, rows, cols)))[k, r0:r1, c0:c1] += sign * path
    return out


def _unit_rays(src, det, u, v, r_off, c_off) -> np.ndarray:
    """Unit rays ``(..., 3)`` from ``src`` through detector points ``det + c_off u + r_off v``."""
    e = det + c_off[..., None] * u + r_off[..., None] * v - src
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def _pixel_box(shape, src, det, u, v, det_shape) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """Pixel ranges ``((r0, r1), (c0, c1))`` holding the shadow of ``shape``'s bounding box (a
    pixel of margin), clipped to the detector; ``None`` if it misses, the whole detector if the
    box reaches behind the source's plane."""
    rows, cols = det_shape
    lo, hi = shape.bounds()
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(3, -1).T  # (8, 3)
    normal = np.cross(u, v)
    depth = (corners - src) @ normal
    if not np.all(depth * ((det - src) @ normal) > 0):
        return (0, rows), (0, cols)
    t = ((det - src) @ normal) / depth  # (8,) where the ray through each corner meets the detector
    hit = src + t[:, None] * (corners - src) - det
    pc = hit @ u / (u @ u) + (cols - 1) / 2.0
    pr = hit @ v / (v @ v) + (rows - 1) / 2.0
    r0, r1 = max(int(np.floor(pr.min())) - 1, 0), min(int(np.ceil(pr.max())) + 2, rows)
    c0, c1 = max(int(np.floor(pc.min())) - 1, 0), min(int(np.ceil(pc.max())) + 2, cols)
    if r0 >= r1 or c0 >= c1:
        return None
    return (r0, r1), (c0, c1)


def _photons_for(geom: ConeBeamGeometry, config: Config) -> float:
    """Unattenuated photons of one pixel of ``geom``: ``photons_per_pixel`` scaled by its area."""
    area = float(np.linalg.norm(geom.u[0]) * np.linalg.norm(geom.v[0]))
    binned = config.scanner.pixel_mm * config.scanner.binning
    return float(config.physics.photons_per_pixel) * area / binned**2


def simulate(
    sample: Sample,
    geom: ConeBeamGeometry,
    config: Config,
    rng: np.random.Generator | None,
    device: torch.device | str | None = None,
) -> Measurement:
    """Simulate the detector images of ``sample`` for the views of ``geom``.

    The sample but its calibration spheres is voxelised on ``simulation_geometry(config)``
    (cached per sample and grid), one path-length image per material is projected, the spheres
    and the holder's body are added exactly (:func:`analytic_paths`, averaged over
    ``SPHERE_SUBPIXELS``^2 sub-rays per pixel), and ``measure_from_paths`` applies the
    spectrum, detector and noise. A pixel of ``geom`` receives ``photons_per_pixel`` scaled by
    its area relative to a binned pixel, so raw images (``scanner.geometry(..., binning=1)``)
    binned with ``bin_measurement(m, scanner.binning)`` give ``photons_per_pixel`` per pixel.

    Args:
        sample: the sample (with its holder).
        geom: ``V`` views in the sample frame.
        config: the whole configuration (scanner pixel size, reconstruction grid, physics).
        rng: numpy generator for the noise (``None`` allowed when ``physics.noise`` is off).
        device: torch device; default ``config.device``.

    Returns:
        ``Measurement`` of ``(V, rows, cols)`` images.
    """
    dev = torch.device(device if device is not None else config.device)
    grid = simulation_geometry(config)
    rest, exact = analytic_holder(sample)
    names, paths = material_paths(rest, grid, geom, config.physics, dev)
    names, paths = _add_paths(names, paths, _outside_grid_paths(rest, grid, geom))
    names, paths = _add_paths(names, paths, analytic_paths(exact, geom))
    return measure_from_paths(
        paths, names, config.physics, rng, photons_per_pixel=_photons_for(geom, config), device=dev
    )


def ground_truth_volume(
    sample: Sample,
    vol_geom: VolumeGeometry,
    physics_cfg: PhysicsConfig,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """``(nz, ny, nx)`` float32 attenuation (1/mm) at the effective energy, for quality metrics.

    Each voxel is the mean of ``effective_mu`` over sub-samples of a finer grid (refined by
    at least 2, and so that sub-samples are at most ``antialias_mm`` apart), so partial
    volumes at edges are right. Holder included. Volumes of loop size are kept per sample and
    grid (every episode on a training sample needs the same one); a fresh copy is returned.
    """
    dev = torch.device(device)
    key = (sample.key, vol_geom, physics_cfg, str(dev))
    hit = _TRUTH.get(key)
    if hit is not None:
        return hit.clone()
    f = max(2, antialias_factor(vol_geom, physics_cfg))
    fine = vol_geom.refined(f)
    lut = torch.tensor(
        [0.0 if m == "air" else effective_mu(m, physics_cfg) for m in sample.materials], dtype=torch.float32, device=dev
    )
    labels = _device_labels(sample, fine, dev)
    out = torch.empty(vol_geom.shape, dtype=torch.float32, device=dev)  # (nz, ny, nx)
    step = max(1, _SLAB_VOXELS // (fine.shape[1] * fine.shape[2] * f))
    for k in range(0, vol_geom.shape[0], step):
        kk = min(k + step, vol_geom.shape[0])
        mu = lut[labels[k * f : kk * f].long()]
        out[k:kk] = F.avg_pool3d(mu[None, None], kernel_size=f)[0, 0]
    if vol_geom.n_voxels <= _TRUTH_CACHE_VOXELS:
        _TRUTH.put(key, out.clone())
    return out
