"""Looking samples up by name or path: ``get_sample`` and ``list_samples``."""

from __future__ import annotations

from pathlib import Path

from ctgym.errors import SampleError
from ctgym.samples.paper import PAPER_SAMPLES
from ctgym.samples.sample import Sample

__all__ = ["get_sample", "list_samples"]


def list_samples() -> list[str]:
    """The built-in sample names (``get_sample`` also takes ``"random:<seed>"`` and file paths)."""
    return list(PAPER_SAMPLES)


def get_sample(name_or_path: str | Path | Sample) -> Sample:
    """A built-in sample by name (``"paper-1"``, ``"paper-2"``) or a ``Sample`` passed through.

    Raises:
        SampleError: an unknown name, listing the allowed ones.
    """
    if isinstance(name_or_path, Sample):
        return name_or_path
    key = str(name_or_path)
    if key in PAPER_SAMPLES:
        return PAPER_SAMPLES[key]()
    raise SampleError(f"unknown sample {key!r}; allowed: {', '.join(list_samples())}")
