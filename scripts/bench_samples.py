"""Memory and time of importing a labelled volume (``ctgym.samples.load_sample`` on an ``.npz``).

    nice python scripts/bench_samples.py [--sizes 256 512] [--json]

Each size ``N`` writes an ``N^3`` ``uint8`` ``.npz`` (a PMMA cylinder with two aluminium rods,
labels 0 to 2, voxels of ``60 / N`` mm) to a temporary folder, then imports it in a fresh
subprocess, so that one import's peak does not hide another's. Figures per size:

* ``array_mb``: the label array's size;
* ``seconds``: wall time of ``load_sample`` (reading the file included);
* ``peak_traced_mb``: the peak of memory allocated during the import as ``tracemalloc`` sees it
  (NumPy reports its buffers to it), the array read from the file included;
* ``extra_ratio``: ``(peak_traced_mb - array_mb) / array_mb``, the memory beyond the array
  itself in units of the array (the target is at most 4);
* ``peak_rss_mb``: the subprocess's peak resident memory (``ru_maxrss``) minus its resident
  memory just before the import (imports of ctgym, NumPy, torch and the material tables
  excluded).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

_CHILD = r"""
import json, resource, sys, time, tracemalloc
from ctgym.samples import load_sample
from ctgym.samples.materials import mu_per_mm

mu_per_mm("aluminium", 45.0)  # the material tables' import is not the import's cost

def rss_mb():
    with open("/proc/self/statm") as fh:
        import os
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

before = rss_mb()
tracemalloc.start()
t0 = time.perf_counter()
sample = load_sample(sys.argv[1])
seconds = time.perf_counter() - t0
_, peak = tracemalloc.get_traced_memory()
tracemalloc.stop()
peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"seconds": seconds, "peak_traced_mb": peak / 2**20, "peak_rss_mb": peak_rss - before,
                  "parts": len(sample.parts)}))
"""


def _volume(n: int) -> np.ndarray:
    """``uint8 (n, n, n)``: a PMMA cylinder (label 1) along z with two aluminium rods (label 2)."""
    ax = (np.arange(n) - (n - 1) / 2) / n  # -0.5 .. 0.5
    y, x = np.meshgrid(ax, ax, indexing="ij")
    disc = np.where(x**2 + y**2 < 0.4**2, 1, 0).astype(np.uint8)
    disc[((x - 0.15) ** 2 + y**2 < 0.05**2) | ((x + 0.15) ** 2 + y**2 < 0.03**2)] = 2
    vol = np.zeros((n, n, n), np.uint8)
    vol[n // 10 : n - n // 10] = disc
    return vol


def _bench(n: int, folder: Path) -> dict:
    path = folder / f"volume{n}.npz"
    labels = _volume(n)
    np.savez(path, labels=labels, voxel_size=60.0 / n, materials=np.array(["air", "pmma", "aluminium"]))
    array_mb = labels.nbytes / 2**20
    del labels
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, check=False)
    path.unlink()
    if out.returncode:
        raise RuntimeError(f"import of {n}^3 failed:\n{out.stderr}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update(size=n, array_mb=array_mb, extra_ratio=(row["peak_traced_mb"] - array_mb) / array_mb)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512], help="edges N of the N^3 volumes")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_samples.") as tmp:
        rows = [_bench(n, Path(tmp)) for n in args.sizes]
    if args.json:
        print(json.dumps({"rows": rows, "cores": os.cpu_count()}, allow_nan=False))
        return
    print(f"{'size':>6}{'array MB':>10}{'s':>8}{'traced peak MB':>16}{'extra/array':>13}{'RSS peak MB':>13}")
    for r in rows:
        print(
            f"{r['size']:>6}{r['array_mb']:>10.1f}{r['seconds']:>8.2f}{r['peak_traced_mb']:>16.1f}"
            f"{r['extra_ratio']:>13.2f}{r['peak_rss_mb']:>13.1f}"
        )


if __name__ == "__main__":
    main()
