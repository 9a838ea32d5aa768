"""Coverage of the +-2 SE intervals over seeds. LONG: run under nice.

    PYTHONPATH=$PWD nice -n 10 .venv/bin/python benchmarks/bench_scan_coverage.py [--seeds 20] [--out FILE]
        [--statistical] [--no-independent] [--keep DIR] [--sets main,main+bending,...]

Per seed: 12 fresh SYNTHETIC scan runs (the BENCH.md grid, --duration s at 2 kHz, lateral z_m = 0.08 m +
torsion r = 0.05 m, truth of bench_scan_recovery.py), calibrated three times: features ``main`` (default
vary k_lambda, c_theta, q; C_phi fixed at the truth), ``main,bending`` and ``main,bending,torsion`` (all
four). Each fit starts at the truth (coverage is a property of the optimum; starting elsewhere only costs
evaluations). Counts how often |estimate - truth| <= 2 SE per coefficient. Results are appended per seed
to --out (JSON lines), so an interrupted run still reports the seeds it finished. ``--statistical`` also
calibrates every feature with the statistically linearised forward model (``linearisation="statistical"``,
which removes the linear model's bias of BENCH.md 10.1) on the same records, as the set
``all (statistical)``; seeds run without it lack that row.
Every set's standard errors carry the features' correlation within each run (the sandwich of
calibration.fit with :func:`calibration.features.feature_correlation`); the set ``all (independent)`` takes
every feature as independent, as the calibration did before (skip it with ``--no-independent``: its
estimates are the same, only its standard errors differ). ``--sets`` keeps only the named sets.

Also counts, per set, how often chi^2_red lies inside its 95 % range: of chi^2 with the fit's dof (features
taken as independent) and, where the result carries it, of the correlated chi^2 of
:func:`calibration.fit.chi_square_statistics` (the runs' feature correlation: an effective dof).
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_scan_recovery import TRUTH, scan_set
from scipy import stats

from calibration.fit import calibrate
from calibration.gear import load_gear

SETS = {"main": "main", "main+bending": "main,bending", "main+bending+torsion": "main,bending,torsion"}
STATISTICAL = "all (statistical)"
#: Every feature, each weighed as independent (residual / u only): the calibration before the run's feature
#: correlation was used.
INDEPENDENT = "all (independent)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=5000)
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--out", default="coverage.jsonl")
    ap.add_argument("--statistical", action="store_true", help="also fit every feature with the statistical A_eq")
    ap.add_argument("--keep", default=None,
                    help="directory of each seed's runs and measured features: written, or read where present")
    ap.add_argument("--no-independent", action="store_true",
                    help="skip the fit that treats every feature as independent (the former calibration)")
    ap.add_argument("--sets", default=None, help="comma-separated set names to fit (default: all of them)")
    args = ap.parse_args()
    sets = dict(SETS)
    if args.statistical:
        sets[STATISTICAL] = "main,bending,torsion"
    if not args.no_independent:
        sets[INDEPENDENT] = "main,bending,torsion"
    if args.sets:
        wanted = [x.strip() for x in args.sets.split(",")]
        unknown = [x for x in wanted if x not in sets]
        if unknown:
            raise SystemExit(f"--sets: unknown {unknown}; expected some of {list(sets)}")
        sets = {k: v for k, v in sets.items() if k in wanted}
    gear = load_gear("bench-uav")
    out = Path(args.out)
    done = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    for i in range(len(done), args.seeds):
        seed = args.first_seed + i
        t0 = time.perf_counter()
        kept = Path(args.keep) / f"seed{seed}.pkl" if args.keep else None
        if kept is not None and kept.exists():      # the same records, measured before
            with kept.open("rb") as fh:
                runs, measured, duration = pickle.load(fh)
            if duration != args.duration:
                raise SystemExit(f"{kept} holds {duration} s records, not {args.duration} s")
        else:
            runs, measured, _ = scan_set(gear, TRUTH, seed, args.duration, 2000)
            if kept is not None:
                kept.parent.mkdir(parents=True, exist_ok=True)
                with kept.open("wb") as fh:
                    pickle.dump((runs, measured, args.duration), fh)
        row = {"seed": seed, "sets": {}}
        for label, feats in sets.items():
            start = {k: v for k, v in TRUTH.items()}
            fixed_cphi = label == "main"
            lin = "statistical" if label == STATISTICAL else "jacobian"
            data = replace(measured, correlation=None) if label == INDEPENDENT else measured
            res = calibrate(gear, runs, data, features=feats, start=start, linearisation=lin)
            row["sets"][label] = {
                name: {"value": e.value, "stderr": e.stderr,
                       "covered": e.stderr is not None and abs(e.value - TRUTH[name]) <= 2 * e.stderr}
                for name, e in res.parameters.items()}
            row["sets"][label]["_chisqr"] = res.chisqr
            row["sets"][label]["_dof"] = res.ndata - res.nvarys
            row["sets"][label]["_redchi"] = res.redchi
            row["sets"][label]["_linearisation"] = res.linearisation
            row["sets"][label]["_fit_statistics"] = res.fit_statistics
            # every residual (measured - predicted) / u at the optimum, by run and feature name
            row["sets"][label]["_residuals"] = [
                {"run": r["run"], "channels": [{"channel": c["channel"], "residuals": c["residuals"]}
                                               for c in r["channels"]]} for r in res.residuals]
            row["sets"][label]["_C_phi_fixed"] = fixed_cphi
        row["seconds"] = time.perf_counter() - t0
        with out.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        done.append(row)
        print(f"seed {seed}: {row['seconds']:.0f} s", flush=True)
    print(f"{len(done)} seeds")
    for label in sets:
        counts = {}
        for row in done:
            for name, v in row["sets"].get(label, {}).items():
                if name.startswith("_"):
                    continue
                counts.setdefault(name, [0, 0])
                counts[name][0] += int(v["covered"])
                counts[name][1] += 1
        print(f"  {label:22s} " + "  ".join(f"{n} {c}/{t}" for n, (c, t) in counts.items()))
        chi = [_chi2_inside(row["sets"][label]) for row in done if label in row["sets"]]
        indep = [a for a, _ in chi if a is not None]
        corr = [b for _, b in chi if b is not None]
        reds = [row["sets"][label]["_redchi"] for row in done if "_redchi" in row["sets"].get(label, {})]
        if indep:
            print(f"  {'':22s} chi2_red inside its 95 % range: {sum(indep)}/{len(indep)} (chi2 with the fit's dof)"
                  + (f", {sum(corr)}/{len(corr)} (with the feature correlation)" if corr else "")
                  + (f"; chi2_red median {np.median(reds):.2f}, range {min(reds):.2f}-{max(reds):.2f}"
                     if reds else ""))


def _chi2_inside(entry: dict) -> tuple[bool | None, bool | None]:
    """Whether a set's chi^2_red lies inside its 95 % range: (of chi^2 with the fit's dof, of the correlated
    chi^2 of calibration.fit.chi_square_statistics; None where the row does not carry it)."""
    if "_dof" not in entry:
        return None, None
    dof, red = entry["_dof"], entry["_redchi"]
    lo, hi = stats.chi2.ppf(0.025, dof) / dof, stats.chi2.ppf(0.975, dof) / dof
    fs = entry.get("_fit_statistics") or {}
    rng = fs.get("redchi_range_correlated")
    return bool(lo <= red <= hi), (None if rng is None else bool(rng[0] <= red <= rng[1]))


if __name__ == "__main__":
    main()
