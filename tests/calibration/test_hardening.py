"""The spheres' exact polychromatic shadows (``ctgym.calibration.hardening``) and what they buy."""

import numpy as np
import pytest

from ctgym.calibration import calibrate
from ctgym.calibration.hardening import equivalent_path, exact_shadow, holder_response
from ctgym.config import load_config
from ctgym.ct.physics import LineResponse, simulate
from ctgym.geometry import BEAM_AXIS, rotation_angle_deg, rotation_from_direction, rotation_matrix
from ctgym.samples import Part, Sample, Sphere, mu_per_mm
from ctgym.samples.chords import holder_body

# A sample that leaves the holder's spheres in the clear: what is measured is the holder's model.
BARE = Sample("bead", [Part(Sphere((0.0, 0.0, 30.0), 1.0), "pom", "sample")])


def _physics(**kw):
    return load_config("fast", {"physics.noise": False, **{f"physics.{k}": v for k, v in kw.items()}}).physics


def _windows(rng, n=3, s=9):
    """Random window paths ``(2, n, s, s)`` (POM body, other spheres' aluminium) and own chords."""
    paths = np.stack([rng.uniform(10, 60, (n, s, s)), rng.uniform(0, 2, (n, s, s))])
    own = np.clip(rng.uniform(-2, 5, (n, s, s)), 0, None)
    return paths, own


def test_the_holder_response_knows_where_the_spheres_sit():
    model = holder_response(holder_body(BARE), BARE, _physics())
    assert model.response.materials == ("pom", "aluminium")
    assert model.host == 0 and model.equivalent == 0  # the spheres sit in the POM disc
    assert holder_response((), BARE, _physics()) is None  # nothing to harden: no exact model


def _double(model, phys):
    """``model`` with its response in double precision, for the exact comparisons below."""
    return model._replace(response=LineResponse(model.response.materials, phys))


def test_monochromatic_shadow_is_the_contrast_times_the_chord():
    phys = _physics(polychromatic=False)
    model = _double(holder_response(holder_body(BARE), BARE, phys), phys)
    paths, own = _windows(np.random.default_rng(0))
    shadow, slope = exact_shadow(model, paths, own, extra=np.array([0.0, 5.0, 20.0]))
    contrast = float(mu_per_mm("aluminium", phys.mono_energy_kev) - mu_per_mm("pom", phys.mono_energy_kev))
    inside = own > 0
    np.testing.assert_allclose(shadow, contrast * own, atol=1e-12)
    np.testing.assert_allclose(slope[inside], contrast, rtol=1e-12)
    assert np.all(slope[~inside] == 0)


def test_polychromatic_shadow_is_the_difference_of_two_measurements():
    phys = _physics()
    single = holder_response(holder_body(BARE), BARE, phys)
    model = _double(single, phys)
    paths, own = _windows(np.random.default_rng(1))
    extra = np.array([0.0, 3.0, 12.0])
    shadow, slope = exact_shadow(model, paths, own, extra=extra)
    # the calibration's own model works in single precision: the same to a few 1e-7
    fast_shadow, fast_slope = exact_shadow(single, paths, own, extra=extra)
    np.testing.assert_allclose(fast_shadow, shadow, atol=2e-6)
    np.testing.assert_allclose(fast_slope, slope, rtol=2e-6, atol=2e-7)
    resp = LineResponse(["pom", "aluminium"], phys)
    # the spheres displace POM; the extra path is more POM in front
    pom = paths[0] - paths[1] + extra[:, None, None]
    ref = resp(np.stack([pom - own, paths[1] + own]))[0] - resp(np.stack([pom, paths[1]]))[0]
    np.testing.assert_allclose(shadow, np.where(own > 0, ref, 0.0), atol=1e-12)
    h = 1e-5
    fd = (exact_shadow(model, paths, own + h, extra=extra)[0] - exact_shadow(model, paths, own - h, extra=extra)[0]) / (
        2 * h
    )
    inside = own > 2 * h
    np.testing.assert_allclose(slope[inside], fd[inside], rtol=1e-6)
    # beam hardening: a millimetre of sphere darkens less behind more body and more sphere
    mono = float(mu_per_mm("aluminium", 45.0) - mu_per_mm("pom", 45.0))
    assert slope[inside].max() > 1.3 * slope[inside].min() and mono > 0


def test_equivalent_path_recovers_the_material_in_front():
    phys = _physics()
    model = holder_response(holder_body(BARE), BARE, phys)
    rng = np.random.default_rng(2)
    paths, _ = _windows(rng, n=4, s=11)
    truth = np.array([0.0, 2.5, 10.0, 40.0])  # mm of POM-like material in front of each window
    resp = LineResponse(["pom", "aluminium"], phys)
    values = resp(np.stack([paths[0] - paths[1] + truth[:, None, None], paths[1]]))[0]
    background = rng.uniform(size=values.shape) < 0.5
    background[3] = False  # a window without background: nothing to read, 0
    got = equivalent_path(model, paths, values, background)
    np.testing.assert_allclose(got[:3], truth[:3], atol=0.01)  # two Newton steps on a smooth curve
    assert got[3] == 0.0


@pytest.mark.parametrize("direction", [(1.0, 0.3, 0.2), (0.2, -1.0, 0.4)])
def test_exact_shadows_remove_the_beam_hardening_bias(direction):
    """Side views of a polychromatic, noise-free image, from the image alone: with the spectrum the
    pose is exact; the second-order model misreads the shadows' size as magnification."""
    cfg = load_config("fast", {"physics.noise": False, "calibration.prior_deg": None, "calibration.prior_mm": None})
    scanner = cfg.scanner.setup()
    rng = np.random.default_rng(3)
    d = np.asarray(direction) / np.linalg.norm(direction)
    r_cmd = rotation_from_direction(d, rng.uniform(0, 2 * np.pi))
    r_real = rotation_matrix(rng.normal(size=3), np.radians(0.1)) @ r_cmd
    t_real = rng.normal(size=3) * 0.2
    img = simulate(BARE, scanner.geometry(r_real, t_real, binning=1), cfg, None, device="cpu").projections[0]
    along = {}
    for name, phys in (("exact", cfg.physics), ("generic", None)):
        res = calibrate(img, BARE, scanner, r_cmd, np.zeros(3), cfg.calibration, physics=phys)
        along[name] = abs(float((res.translation_mm - t_real) @ BEAM_AXIS))
        if name == "exact":
            assert rotation_angle_deg(res.rotation, r_real) < 0.005
            assert np.linalg.norm(res.translation_mm - t_real) < 0.015
    assert along["exact"] < along["generic"] / 3
