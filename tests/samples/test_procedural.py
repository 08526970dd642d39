"""Random samples: reproducible per seed, varied, always mounted within the bounding radius."""

import numpy as np
import pytest

from ctgym.errors import SampleError
from ctgym.geometry import VolumeGeometry
from ctgym.samples import HOLDER_TOP_Z_MM, MAX_RADIUS_MM, get_sample, random_sample


def test_reproducible_per_seed_and_varied():
    a = random_sample(np.random.default_rng(11))
    b = random_sample(np.random.default_rng(11))
    c = random_sample(np.random.default_rng(12))
    assert a.key == b.key and a == b
    assert a.key != c.key
    grid = VolumeGeometry.cube(48, 100.0)
    assert np.array_equal(a.labels(grid), b.labels(grid))
    assert get_sample("random:11").key == a.key
    # draws only from the generator: the global numpy state is untouched
    state = np.random.get_state()[1].copy()
    random_sample(np.random.default_rng(3))
    assert np.array_equal(np.random.get_state()[1], state)


@pytest.mark.parametrize("seed", range(25))
def test_inside_bounding_radius_and_on_the_holder(seed):
    s = random_sample(np.random.default_rng(seed))
    assert s.bounding_radius_mm <= MAX_RADIUS_MM
    n_obj = sum(1 for p in s.parts if p.material == "pmma")
    n_abs = sum(1 for p in s.parts if p.material == "aluminium")
    assert 1 <= n_obj <= 4 and 1 <= n_abs <= 2
    for p in s.parts:
        assert p.shape.bounds()[0][2] >= HOLDER_TOP_Z_MM - 1e-9
    # the spheres stay clear of the sample
    for c in s.sphere_centres_mm:
        for p in s.parts:
            if p.material != "air":
                assert not p.shape.contains(c[None])[0]


def test_absorber_volume_is_exact():
    s = random_sample(np.random.default_rng(5), n_objects=2, n_absorbers=2)
    grid = VolumeGeometry.cube(400, 100.0)
    vox = s.absorber_mask(grid).sum() * grid.voxel_volume_mm3
    assert vox == pytest.approx(s.absorber_volume_mm3(), rel=0.08)


def test_arguments_are_checked():
    with pytest.raises(SampleError, match="n_objects must be 1 to 4"):
        random_sample(np.random.default_rng(0), n_objects=7)
    with pytest.raises(SampleError, match="Generator"):
        random_sample(42)
    with pytest.raises(SampleError, match="must differ"):
        random_sample(np.random.default_rng(0), object_material="steel", absorber_material="steel")
    with pytest.raises(SampleError, match="non-negative integer"):
        get_sample("random:abc")
    with pytest.raises(SampleError, match="random:<seed>"):
        get_sample("nope")
