"""Looking samples up by name or path: ``get_sample``, ``draw_sample`` and ``list_samples``.

Procedural sample names (seeds and splits, see ``ctgym.samples.procedural``):

| name | what |
| --- | --- |
| ``"random:<seed>"`` | one sample, ``random_sample(numpy.random.default_rng(seed))`` |
| ``"random:train"``, ``"random:val"``, ``"random:test"`` | a split: the set of its samples |
| ``"random:<split>:<i>"`` | member ``i`` of the split (``"random:val:0"`` is ``"random:1000000"``) |
| ``"random:<split>:<i>-<j>"`` | members ``i`` to ``j`` inclusive, a set (a training pool) |
| ``"random"`` | the train split |

A procedural sample's absorbers are of one metal drawn with it (``ABSORBER_METALS``); the
name stays ``"random:<seed>"`` and the metal is in its ``absorber_materials`` and
``description``. The built-in names (``list_samples``) are the paper's ``"paper-1"`` and
``"paper-2"`` and their steel-plate variants ``"paper-1-steel"`` and ``"paper-2-steel"``.

A set is drawn from per episode (``draw_sample``); ``sample_names`` lists its members.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ctgym.errors import SampleError
from ctgym.samples.io import IMPORT_SUFFIXES, load_sample
from ctgym.samples.paper import PAPER_SAMPLES
from ctgym.samples.procedural import SPLITS, random_sample, split_seeds
from ctgym.samples.sample import Sample

__all__ = ["draw_sample", "get_sample", "is_sample_set", "list_samples", "sample_names", "sample_seeds"]

_RANDOM_FORMS = "'random:<seed>', 'random:<split>', 'random:<split>:<i>' or 'random:<split>:<i>-<j>'"


def list_samples() -> list[str]:
    """The built-in sample names (``get_sample`` also takes the procedural names above and file paths)."""
    return list(PAPER_SAMPLES)


def _int(text: str, key: str, what: str) -> int:
    if not text.isdigit():
        raise SampleError(f"sample {key!r}: the {what} must be a non-negative integer, got {text!r}")
    return int(text)


def sample_seeds(spec) -> range | None:
    """The seeds a procedural name covers (one seed for a single sample); None for other samples.

    Raises:
        SampleError: a malformed procedural name, naming the allowed forms.
    """
    if not isinstance(spec, str) or not (spec == "random" or spec.startswith("random:")):
        return None
    if spec == "random":
        return split_seeds("train")
    parts = spec.split(":")
    if len(parts) == 2 and parts[1] not in SPLITS:
        if not parts[1].isdigit():
            raise SampleError(
                f"sample {spec!r}: after 'random:' give a non-negative integer seed or a split "
                f"({', '.join(SPLITS)}); allowed forms: {_RANDOM_FORMS}"
            )
        seed = int(parts[1])
        return range(seed, seed + 1)
    if len(parts) == 2:
        return split_seeds(parts[1])
    if len(parts) == 3 and parts[1] in SPLITS:
        lo, _, hi = parts[2].partition("-")
        if not lo:  # "-3": a negative index, not a range
            n = len(SPLITS[parts[1]])
            raise SampleError(
                f"sample {spec!r}: member {parts[2]!r} of split {parts[1]!r} is not a non-negative integer; "
                f"give <i> or <i>-<j> with indices 0-{n - 1} (it has {n} samples)"
            )
        first = _int(lo, spec, "member index")
        last = _int(hi, spec, "last member index") if hi else first
        if last < first:
            raise SampleError(f"sample {spec!r}: the member range {first}-{last} is empty")
        return split_seeds(parts[1], range(first, last + 1))
    raise SampleError(f"malformed procedural sample {spec!r}; allowed forms: {_RANDOM_FORMS}")


def is_sample_set(spec) -> bool:
    """True when ``spec`` names a set of samples (a split or a member range), drawn per episode.

    Raises:
        SampleError: a set whose members lie outside its split.
    """
    if not isinstance(spec, str) or not (spec == "random" or spec.startswith("random:")):
        return False
    parts = spec.split(":")
    is_set = spec == "random" or (len(parts) == 2 and parts[1] in SPLITS) or (len(parts) == 3 and "-" in parts[2])
    if is_set:
        sample_seeds(spec)
    return is_set


def sample_names(spec, *, by_member: bool = False) -> list[str]:
    """The names of a set's members in order: canonical (``"random:<seed>"``), or with
    ``by_member`` as members of their split (``"random:<split>:<i>"``, as a report reads best;
    canonical for a seed in no split); ``[spec]`` for one sample."""
    seeds = sample_seeds(spec)
    if seeds is None:
        return [str(spec)]
    split = next((name for name, r in SPLITS.items() if seeds.start in r), None) if by_member else None
    if split is None:
        return [f"random:{s}" for s in seeds]
    first = seeds.start - SPLITS[split].start
    return [f"random:{split}:{first + k}" for k in range(len(seeds))]


def draw_sample(spec, rng: np.random.Generator) -> Sample:
    """A sample for one episode: a uniformly drawn member (one ``rng`` integer) of a set, else ``get_sample``."""
    if is_sample_set(spec):
        seeds = sample_seeds(spec)
        return get_sample(f"random:{seeds[int(rng.integers(len(seeds)))]}")
    return get_sample(spec)


def get_sample(name_or_path: str | Path | Sample) -> Sample:
    """A sample by name or path, or a ``Sample`` passed through.

    Accepted: ``"paper-1"``, ``"paper-2"``, ``"paper-1-steel"``, ``"paper-2-steel"``
    (``list_samples``); a single procedural sample (``"random:<seed>"``,
    ``"random:<split>:<i>"``, named ``"random:<seed>"`` either way); a path to a ``.npz``,
    ``.npy``, ``.tif``/``.tiff`` (with a sidecar ``.json``) or ``.stl`` file.

    Raises:
        SampleError: an unknown name, listing the allowed ones; a set of samples (use
        ``draw_sample``); or a malformed file.
    """
    if isinstance(name_or_path, Sample):
        return name_or_path
    key = str(name_or_path)
    if key in PAPER_SAMPLES:
        return PAPER_SAMPLES[key]()
    seeds = sample_seeds(key) if isinstance(name_or_path, str) else None
    if seeds is not None:
        if is_sample_set(key):
            raise SampleError(
                f"sample {key!r} names a set of {len(seeds)} samples, not one; give a member "
                f"('random:<split>:<i>' or 'random:<seed>') or draw one per episode (the env does)"
            )
        return random_sample(np.random.default_rng(seeds[0]), name=f"random:{seeds[0]}")
    if isinstance(name_or_path, Path) or Path(key).suffix.lower() in IMPORT_SUFFIXES:
        return load_sample(key)
    raise SampleError(
        f"unknown sample {key!r}; allowed: {', '.join(list_samples())}, {_RANDOM_FORMS}, "
        f"or a path to a {'/'.join(IMPORT_SUFFIXES)} file"
    )
