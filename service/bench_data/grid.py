"""The bench's run grid and the defaults of the bundled sets: strut settings H1-H3 (L1 [m]) x flywheel speeds
[m/s], run names (``H1-V05``), per-run seeds, the manifest's file name and its SYNTHETIC warning.
"""

from __future__ import annotations

import numpy as np

#: Strut settings of the bench (paper section 4, Figure 11): name -> outer-cylinder length L1 [m].
SETTINGS: dict[str, float] = {"H1": 0.17, "H2": 0.14, "H3": 0.11}
#: Flywheel speeds of the bench [m/s].
SPEEDS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0)
#: Default base seed of the bundled dataset.
DEFAULT_SEED = 20260414
#: Default sampling rate [Hz] and record length [s] of the bundled dataset (kept small for the repo).
DEFAULT_FS = 2000
DEFAULT_DURATION = 60.0
MANIFEST_NAME = "manifest.json"
WARNING = ("SYNTHETIC data, not measured: simulated bench records of the invented bench gear 'bench-uav' "
           "(BENCH.md) with a known truth, for testing ingestion and calibration. Do not use them as evidence "
           "about a real landing gear.")

def run_id(setting: str, speed: float) -> str:
    """Run name, e.g. ``H1-V05`` for H1 at 5 m/s."""
    return f"{setting}-V{int(round(speed)):02d}"


def run_table() -> list[tuple[str, str, float, float]]:
    """(id, setting, L1 [m], V [m/s]) of the 12 runs in manifest order."""
    return [(run_id(s, v), s, length, v) for s, length in SETTINGS.items() for v in SPEEDS]


def run_seeds(seed: int, n: int) -> list[int]:
    """Per-run seeds: ``numpy.random.SeedSequence(seed).generate_state(n)`` (independent streams)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)]
