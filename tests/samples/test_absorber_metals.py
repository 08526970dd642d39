"""Procedural absorbers of five metals: drawn by their weights from a stream of their own, the
shapes of every seed unchanged from the aluminium-only generator."""

import hashlib
import re

import numpy as np
import pytest

from ctgym.errors import SampleError
from ctgym.samples import get_sample, random_sample, split_seeds
from ctgym.samples.procedural import ABSORBER_METALS, MATERIAL_TAG, draw_absorber_metal, material_stream

# Content keys of random_sample(default_rng(seed)) at the commit before the metals (8963f95), when
# every absorber was aluminium (train, validation and test seeds), with every
# float of a shape rounded to 10 significant digits: the shapes' tilted axes come from sin and
# cos, whose last bit differs between NumPy builds, so full-precision keys are one machine's.
ALUMINIUM_KEYS = {
    0: "b8dc90470e0097b42eba",
    7: "21930f1e567664d98e57",
    11: "ff3a8b5f9ddf4a4f56fc",
    99_999: "23782c8b4b739951e74a",
    1_000_000: "cf62fbbf5a5b2ef6dd3d",
    1_000_063: "2afbc1ef92b4c19c9f4a",
    2_000_000: "e97f983e1c650d921cee",
    2_000_007: "7af400855250033eb16c",
}
_FLOAT = re.compile(r"-?\d+\.\d+(?:e[-+]?\d+)?")


def _rounded_key(sample) -> str:
    """The sample's content key (``Sample.key``'s recipe) with each shape float to 10 digits."""
    h = hashlib.sha256()
    for p in sample.holder.parts + sample.parts:
        shape = _FLOAT.sub(lambda m: f"{float(m.group()):.10g}", p.shape.key())
        h.update(f"{shape}|{p.material}|{p.role}|{p.bounded};".encode())
    return h.hexdigest()[:20]


def test_weights_are_a_distribution_over_five_metals():
    assert set(ABSORBER_METALS) == {"aluminium", "titanium", "steel", "copper", "tungsten"}
    assert sum(ABSORBER_METALS.values()) == pytest.approx(1.0, abs=1e-12)
    assert all(w > 0 for w in ABSORBER_METALS.values())


def test_metal_frequencies_over_many_seeds_match_the_weights():
    """4000 train seeds: each metal's frequency within 4 binomial standard deviations of its
    weight (about 0.02-0.03 absolute: a weight off by 0.03 fails)."""
    seeds = split_seeds("train")[:4000]
    drawn = [draw_absorber_metal(material_stream(np.random.default_rng(s))) for s in seeds]
    n = len(drawn)
    for metal, w in ABSORBER_METALS.items():
        f = drawn.count(metal) / n
        assert abs(f - w) < 4 * np.sqrt(w * (1 - w) / n), (metal, f, w)


def test_the_samples_carry_the_drawn_metal():
    for seed in list(split_seeds("train")[:30]) + list(split_seeds("test")[:10]):
        s = get_sample(f"random:{seed}")
        metal = draw_absorber_metal(material_stream(np.random.default_rng(seed)))
        assert s.absorber_materials == (metal,) and s.name == f"random:{seed}"
        assert f"{metal} absorber" in s.description and metal in repr(s)
        assert {p.material for p in s.parts} == {"pmma", metal} | ({"air"} & {p.material for p in s.parts})


@pytest.mark.parametrize("seed", sorted(ALUMINIUM_KEYS))
def test_shapes_are_those_of_the_aluminium_only_generator(seed):
    """The aluminium override reproduces the old sample bit for bit (its content key); the drawn
    metal changes the absorbers' material and nothing else."""
    old = random_sample(np.random.default_rng(seed), absorber_material="aluminium")
    assert _rounded_key(old) == ALUMINIUM_KEYS[seed]
    new = get_sample(f"random:{seed}")
    metal = new.absorber_materials[0]
    assert [p.shape.key() for p in new.parts] == [p.shape.key() for p in old.parts]
    assert [metal if p.material == "aluminium" else p.material for p in old.parts] == [p.material for p in new.parts]
    assert new.profiles == old.profiles
    assert new.absorber_volume_mm3() == old.absorber_volume_mm3()


def test_the_metal_stream_is_its_own():
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    material_stream(rng)
    assert rng.bit_generator.state == state  # the shapes' stream is not advanced
    tagged = np.random.default_rng(np.random.SeedSequence(5, spawn_key=(MATERIAL_TAG,)))
    assert material_stream(np.random.default_rng(5)).uniform() == tagged.uniform()
    assert material_stream(np.random.default_rng(5)).uniform() != np.random.default_rng(5).uniform()


def test_object_material_is_left_out_of_the_draw():
    for seed in range(40):
        s = random_sample(np.random.default_rng(seed), object_material="steel")
        assert s.absorber_materials[0] in ABSORBER_METALS and s.absorber_materials[0] != "steel"
    assert {draw_absorber_metal(np.random.default_rng(k), exclude="aluminium") for k in range(200)} == set(
        ABSORBER_METALS
    ) - {"aluminium"}


def test_explicit_materials_are_checked():
    with pytest.raises(SampleError, match="unknown material 'brass'"):
        random_sample(np.random.default_rng(0), absorber_material="brass")
    with pytest.raises(SampleError, match="must differ"):
        random_sample(np.random.default_rng(0), absorber_material="pmma")
    assert random_sample(np.random.default_rng(0), absorber_material="tungsten").absorber_materials == ("tungsten",)
