"""The X-ray tube's spectrum, its attenuation table and its effective energy.

**Spectrum** (:func:`tube_spectrum`): a tungsten anode sampled in bins of ``energy_bin_kev``
from 1 keV to ``kvp``:

* bremsstrahlung continuum by Kramers' law, photons per unit energy ``N(E) ~ Z (kVp - E) / E``
  (H. A. Kramers, Phil. Mag. 46, 836 (1923)), integrated over each bin exactly:
  ``kVp ln(b / a) - (b - a)``;
* tungsten K lines when ``kvp`` exceeds the K edge (69.525 keV): K-alpha at 59.3 keV and K-beta
  at 67.2 keV, in the ratio 0.8 : 0.2, with a total photon number of
  ``0.07 ((U - 1) / (U_100 - 1))^1.63`` times the continuum photons above 10 keV, where
  ``U = kVp / 69.525`` and ``U_100`` is ``U`` at 100 kVp (the ``(U - 1)^1.63`` growth of
  characteristic emission of Green and Cosslett, Brit. J. Appl. Phys. 1, 425 (1968));
* filtered by the tube's beryllium window (``window_be_mm``) and the aluminium pre-filter
  (``filter_al_mm``), ``exp(-mu_Be(E) t_Be - mu_Al(E) t_Al)`` with xraydb attenuation.

Anode self-absorption, the heel effect and air are not modelled. In monochromatic mode
(``polychromatic: false``) the detector sees one line at ``mono_energy_kev``
(:func:`detector_spectrum`).

**Effective energy** (:func:`effective_energy_kev`, :func:`effective_mu`): the energy of a
monochromatic beam with the spectrum's first half-value layer in aluminium; ground truths are
``mu(E_eff)`` per material. See ``docs/physics.md`` for the model's figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ctgym.config import PhysicsConfig
from ctgym.errors import ConfigError
from ctgym.samples.materials import get_material, mu_per_mm

__all__ = [
    "W_K_EDGE_KEV",
    "W_K_LINES_KEV",
    "W_K_LINE_SHARES",
    "Spectrum",
    "attenuation_table",
    "detector_spectrum",
    "effective_energy_kev",
    "effective_mu",
    "tube_spectrum",
]

W_K_EDGE_KEV = 69.525

W_K_LINES_KEV = (59.3, 67.2)

W_K_LINE_SHARES = (0.8, 0.2)

_K_FRACTION_AT_100KVP = 0.07

_E_MIN_KEV = 1.0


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
    monochromatic mode."""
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
    and overstates aluminium; see ``docs/physics.md``). In monochromatic mode it is ``mu(E_mono)``.
    """
    get_material(material)
    return float(mu_per_mm(material, effective_energy_kev(physics_cfg)))
