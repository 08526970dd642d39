"""Looking samples up by name or path: ``get_sample`` and ``list_samples``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ctgym.errors import SampleError
from ctgym.samples.io import IMPORT_SUFFIXES, load_sample
from ctgym.samples.paper import PAPER_SAMPLES
from ctgym.samples.procedural import random_sample
from ctgym.samples.sample import Sample

__all__ = ["get_sample", "list_samples"]


def list_samples() -> list[str]:
    """The built-in sample names (``get_sample`` also takes ``"random:<seed>"`` and file paths)."""
    return list(PAPER_SAMPLES)


def get_sample(name_or_path: str | Path | Sample) -> Sample:
    """A sample by name or path, or a ``Sample`` passed through.

    Accepted: ``"paper-1"``, ``"paper-2"``; ``"random:<seed>"`` (``random_sample`` with
    ``numpy.random.default_rng(seed)``, a non-negative integer seed); a path to a ``.npz``,
    ``.npy``, ``.tif``/``.tiff`` (with a sidecar ``.json``) or ``.stl`` file.

    Raises:
        SampleError: an unknown name, listing the allowed ones, or a malformed file.
    """
    if isinstance(name_or_path, Sample):
        return name_or_path
    key = str(name_or_path)
    if key in PAPER_SAMPLES:
        return PAPER_SAMPLES[key]()
    if key.startswith("random:"):
        seed = key.split(":", 1)[1]
        if not seed.isdigit():
            raise SampleError(f"sample {key!r}: the seed after 'random:' must be a non-negative integer, got {seed!r}")
        return random_sample(np.random.default_rng(int(seed)), name=key)
    if isinstance(name_or_path, Path) or Path(key).suffix.lower() in IMPORT_SUFFIXES:
        return load_sample(key)
    raise SampleError(
        f"unknown sample {key!r}; allowed: {', '.join(list_samples())}, 'random:<seed>', "
        f"or a path to a {'/'.join(IMPORT_SUFFIXES)} file"
    )
