"""Hostile sample files: every malformed file is a ``SampleError`` saying what is wrong, nothing is written,
and a volume is imported in memory bounded by a few times its size."""

import json
import os
import tracemalloc

import numpy as np
import pytest

from ctgym.errors import SampleError
from ctgym.samples import load_sample, sample_from_labels
from ctgym.samples.shapes import label_extent

MATS = ["air", "pmma", "aluminium"]


def _labels() -> np.ndarray:
    lab = np.zeros((8, 8, 8), np.uint8)
    lab[2:6, 2:6, 2:6] = 1
    lab[3:5, 3:5, 3:5] = 2
    return lab


def _npz_object_labels(folder):
    np.savez(folder / "s.npz", labels=np.array([[[1]]], dtype=object), voxel_size=1.0, materials=np.array(MATS))
    return folder / "s.npz"


def _npz_object_materials(folder):
    np.savez(folder / "s.npz", labels=_labels(), voxel_size=1.0, materials=np.array(MATS, dtype=object))
    return folder / "s.npz"


def _npy_with(sidecar: bytes):
    def make(folder):
        np.save(folder / "s.npy", _labels())
        (folder / "s.json").write_bytes(sidecar)
        return folder / "s.npy"

    return make


def _side(**extra) -> bytes:
    return json.dumps({"voxel_size": 1.0, "materials": MATS, **extra}).encode()


CASES = {
    "npz object labels": (_npz_object_labels, ["'labels'", "plain numbers"]),
    "npz object materials": (_npz_object_materials, ["'materials'", "plain numbers"]),
    "absorbers a number": (_npy_with(_side(absorber_materials=5)), ["absorber_materials", "list", "5"]),
    "absorbers a string": (_npy_with(_side(absorber_materials="aluminium")), ["absorber_materials", '["aluminium"]']),
    "materials a string": (_npy_with(json.dumps({"voxel_size": 1.0, "materials": "air"}).encode()), ["materials"]),
    "name a number": (_npy_with(_side(name=3)), ["name", "string"]),
    "sidecar not utf-8": (_npy_with(b'{"voxel_size": 1.0, "materials": ["air", "caf\xe9"]}'), ["not UTF-8", "0xe9"]),
    "npz truncated": (lambda f: (f / "s.npz").write_bytes(b"PK\x03\x04junk") and f / "s.npz", ["cannot read"]),
}


@pytest.mark.parametrize("make, words", CASES.values(), ids=CASES.keys())
def test_malformed_file_is_a_sample_error(make, words, tmp_path):
    path = make(tmp_path)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(SampleError) as exc:
        load_sample(path)
    for w in words:
        assert w in str(exc.value)
    assert sorted(os.listdir(tmp_path)) == before


def test_label_extent_matches_nonzero():
    rng = np.random.default_rng(3)
    lab = np.zeros((40, 30, 20), np.uint8)
    lab[5:33, 7:9, 2:17] = rng.integers(0, 3, (28, 2, 15))
    for value in (None, 1, 2):
        idx = np.nonzero(lab != 0 if value is None else lab == value)
        lo, hi, count = label_extent(lab, value)
        assert count == idx[0].size
        assert lo.tolist() == [int(a.min()) for a in idx] and hi.tolist() == [int(a.max()) for a in idx]
    assert label_extent(np.zeros((3, 3, 3), np.uint8))[2] == 0


def test_import_memory_is_bounded_by_the_array():
    lab = np.zeros((160, 160, 160), np.uint8)  # 4 MB
    lab[20:140, 30:130, 30:130] = 1
    lab[60:100, 70:90, 70:90] = 2
    sample_from_labels(lab[:8, :8, :8] + 1, 0.3, MATS)  # warm the material tables
    tracemalloc.start()
    sample = sample_from_labels(lab, 0.3, MATS)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert {p.material for p in sample.parts} == {"pmma", "aluminium"}
    assert peak <= 4 * lab.nbytes
