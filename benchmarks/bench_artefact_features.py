"""Features of records with bench artefacts against their clean twins (the same noise path without them).

For every seed and condition, :func:`calibration.synth.synth_run` makes a lateral + torsion run twice,
with and without :class:`calibration.artefacts.Artefacts` (rim and wheel orders, mains and harmonics,
offset, drift, drop-outs, speed wander, tacho); both go through :func:`calibration.features.measure_channels`
with the bench's lines. Printed: per feature, the share of channels within 2 u of the twin, and the
channels that are not, with the lines taken out.

    cd benchmarks && PYTHONPATH=$PWD/.. python bench_artefact_features.py --seeds 3 --duration 180
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from calibration.artefacts import Artefacts
from calibration.features import BenchLines, ChannelRecord, measure_channels
from calibration.gear import load_gear
from calibration.synth import synth_run

CONDITIONS = [(L1, V) for L1 in (0.17, 0.14, 0.11) for V in (5.0, 10.0, 15.0, 20.0)]
SLOTS = (("main", "frequency_hz", "frequency_std"), ("main", "amplitude", "amplitude_std"),
         ("main", "zeta", "zeta_std"), ("bending", "frequency_hz", "frequency_std"),
         ("bending", "amplitude", "amplitude_std"), ("bending", "zeta", "zeta_std"))


def artefacts(seed: int, rim_radius: float, mains: float, dropout_rate: float, tacho: bool) -> Artefacts:
    rng = np.random.default_rng([seed, 17])
    return Artefacts(rim_radius=rim_radius, rim_runout=tuple(1e-4 * rng.uniform(0.5, 3.0) / k for k in range(1, 7)),
                     wheel_runout=tuple(5e-5 * rng.uniform(0.5, 2.0) / k for k in range(1, 3)),
                     mains_frequency=mains, mains=(3e-5, 1e-5, 5e-6), offset=1e-4, drift=1e-6,
                     dropout_rate=dropout_rate, speed_wander=0.002 if tacho else 0.0, tacho=tacho, seed=seed)


def features(y: np.ndarray, meta: dict, tacho: np.ndarray | None, bench: BenchLines) -> list:
    recs = [ChannelRecord(c["role"], c["position"], y[:, j], meta["fs"],
                          reference=None if tacho is None else (tacho if tacho.ndim == 1 else tacho[:, j]))
            for j, c in enumerate(meta["channels"])]
    return measure_channels(recs, bench=bench)


def add_artefact_arguments(ap: argparse.ArgumentParser) -> None:
    """The record and artefact options both artefact benchmarks take."""
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--rim-radius", type=float, nargs="*", default=[0.25, 0.4, 0.6])
    ap.add_argument("--mains", type=float, default=50.0)
    ap.add_argument("--dropout-rate", type=float, default=1.0)
    ap.add_argument("--no-tacho", action="store_true")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=9100)
    add_artefact_arguments(ap)
    ap.add_argument("--conditions", type=int, default=len(CONDITIONS))
    args = ap.parse_args()
    gear = load_gear("bench-uav")
    R = float(gear.params["R"])
    hits = {s: [0, 0] for s in SLOTS}
    bad_rows, t_clean, n_ch = [], 0.0, 0
    for s in range(args.first_seed, args.first_seed + args.seeds):
        for i, (L1, V) in enumerate(CONDITIONS[:args.conditions]):
            R_fw = args.rim_radius[(s + i) % len(args.rim_radius)]
            art = artefacts(s * 100 + i, R_fw, args.mains, args.dropout_rate, not args.no_tacho)
            y0, m0 = synth_run(gear, L1, V, duration=args.duration, seed=s * 100 + i)
            y1, m1 = synth_run(gear, L1, V, duration=args.duration, seed=s * 100 + i, artefacts=art)
            bench = BenchLines(V, R, R_fw, args.mains)
            clean = features(y0, m0, None, bench)
            t0 = time.process_time()
            dirty = features(y1, m1, m1.get("tacho"), bench)
            t_clean += time.process_time() - t0
            n_ch += len(dirty)
            for c0, c1 in zip(clean, dirty, strict=True):
                for slot in SLOTS:
                    b0, b1 = getattr(c0, slot[0]), getattr(c1, slot[0])
                    if b0 is None or b1 is None:
                        continue
                    a, b, u = getattr(b0, slot[1]), getattr(b1, slot[1]), getattr(b0, slot[2])
                    if not (math.isfinite(a) and math.isfinite(u)):
                        continue
                    z = (b - a) / u if math.isfinite(b) else math.inf
                    hits[slot][1] += 1
                    if abs(z) <= 2.0:
                        hits[slot][0] += 1
                    else:
                        bad_rows.append((s, L1, V, R_fw, c1.role, ".".join(slot[:2]), round(z, 2),
                                         [(ln.source, round(ln.frequency_hz, 2)) for ln in c1.conditioning.lines]))
            print(f"seed {s} L1 {L1} V {V} R_fw {R_fw}: {len(dirty[0].conditioning.lines)}+"
                  f"{len(dirty[1].conditioning.lines)} lines, {dirty[0].conditioning.dropouts}+"
                  f"{dirty[1].conditioning.dropouts} drop-outs, flags {dirty[0].conditioning.flags}", flush=True)
    print(f"\nmains {args.mains} Hz, drop-outs {args.dropout_rate}/s, tacho {not args.no_tacho}, "
          f"{args.duration:g} s records; cleaning {t_clean / max(n_ch, 1):.2f} s CPU per channel")
    for slot, (ok, n) in hits.items():
        print(f"  {'.'.join(slot[:2]):24s} within 2 u: {ok}/{n} = {100 * ok / max(n, 1):.1f} %")
    for row in bad_rows:
        print("  outside 2 u:", row)


if __name__ == "__main__":
    main()
