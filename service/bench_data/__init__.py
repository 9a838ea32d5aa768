"""The bundled synthetic bench dataset: writing it (UFF 58b, a CSV example, manifest.json).

The records come from :func:`calibration.synth.synth_record` (BENCH.md section 7): the bench gear
``bench-uav``, variant ``paper``, the paper's 3 x 4 grid H1-H3 (L1 = 0.17 / 0.14 / 0.11 m) x 5 / 10 / 15 /
20 m/s, with the gear file's calibrated values as the known truth. They are SYNTHETIC, not measured.

File formats:

- one UFF dataset 58b per run (binary, little-endian float64 ordinates, even abscissa; function type 1 =
  time response; ordinate specific data type 11 = velocity, unit label ``m/s``; response node 1,
  direction +2 = +Y, lateral). Known pyuff traps avoided: each file is written fresh with
  ``write_sets(mode='add')`` to a new temporary path and then renamed into place (``mode='overwrite'``
  breaks binary files), and only double precision is written (pyuff's single-precision 58b is broken).
  The header's sampling interval has 6 significant digits, so the exact ``fs`` is in the manifest.
- one run additionally as a CSV example: a header line ``time [s],velocity [m/s]``, then t = j / fs and
  the sample (17 significant digits, lossless for float64). It is listed under ``examples`` in the
  manifest, not under ``runs``, so that ingesting the directory gives the 12 runs once.
- ``manifest.json``: the generator, the truth, and per run its condition, file, format, seed and sha256.

Modules (every name is importable from here):

- :mod:`~service.bench_data.grid`: the run grid (settings x speeds), run names and seeds, defaults, the warning;
- :mod:`~service.bench_data.files`: atomic writers of UFF 58b, CSV and JSON files, and their sha256;
- :mod:`~service.bench_data.dataset`: the single-channel set (:func:`write_bench_dataset`);
- :mod:`~service.bench_data.scan`: the scan set (:func:`write_scan_dataset`), its spots and geometry;
- :mod:`~service.bench_data.psv`: the PSV-500 export layout (:func:`write_psv_scan`) and the tacho signal.
"""

from service.bench_data.dataset import CSV_EXAMPLE, write_bench_dataset
from service.bench_data.files import UFF_DIRECTION, UFF_NODE, sha256_file, write_csv, write_uff58b, write_uff_sets
from service.bench_data.grid import (
    DEFAULT_DURATION,
    DEFAULT_FS,
    DEFAULT_SEED,
    MANIFEST_NAME,
    SETTINGS,
    SPEEDS,
    WARNING,
    run_id,
    run_seeds,
    run_table,
)
from service.bench_data.psv import (
    PSV_AP_ID1,
    PSV_REF_ID1,
    PSV_VIB_ID1,
    UFF_ABSCISSA_FREQUENCY,
    UFF_AUTO_SPECTRUM,
    ScanPoint,
    tacho_signal,
    write_psv_scan,
)
from service.bench_data.scan import (
    PSV_RIM_RADIUS,
    SCAN_DIR,
    SCAN_NODES,
    SCAN_RADIUS,
    SCAN_SEED,
    SCAN_Z_M,
    scan_geometry,
    write_scan_dataset,
    write_uff_scan,
)

__all__ = [
    "CSV_EXAMPLE", "DEFAULT_DURATION", "DEFAULT_FS", "DEFAULT_SEED", "MANIFEST_NAME", "PSV_AP_ID1", "PSV_REF_ID1",
    "PSV_RIM_RADIUS", "PSV_VIB_ID1", "SCAN_DIR", "SCAN_NODES", "SCAN_RADIUS", "SCAN_SEED", "SCAN_Z_M", "SETTINGS",
    "SPEEDS", "ScanPoint", "UFF_ABSCISSA_FREQUENCY", "UFF_AUTO_SPECTRUM", "UFF_DIRECTION", "UFF_NODE", "WARNING",
    "run_id", "run_seeds", "run_table", "scan_geometry", "sha256_file", "tacho_signal", "write_bench_dataset",
    "write_csv", "write_psv_scan", "write_scan_dataset", "write_uff58b", "write_uff_scan", "write_uff_sets",
]
