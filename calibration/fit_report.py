"""What a calibration reports beside its estimates: the residual rows, how probable chi^2 is, the identifiability
of the coefficients (SVD directions, which feature pins which coefficient), how the standard errors treat the
features' correlation, the features left out, and the warnings (BENCH.md sections 5.3, 9.2).

Each function takes the numbers a fit produced (the weighted Jacobian J, the residual blocks, the estimates);
:func:`calibration.fit.calibrate` assembles them into a :class:`calibration.fit.CalibrationResult`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import lmfit
import numpy as np
from scipy import stats

from calibration.bench import BenchRuns, PredictedChannels
from calibration.fit_features import CORRELATION_SHRINKAGE, FEATURE_NAMES, FEATURES

#: In words: what each feature mainly pins (BENCH.md 9.2-9.3); used in the identifiability report.
FEATURE_ROLE = {
    "lateral.frequency": "f_d of the lateral spot (shimmy-mode frequency, weakly k_lambda)",
    "lateral.amplitude": "A_d of the lateral spot (~ sqrt(q) k_lambda^0.8 over c_theta)",
    "lateral.zeta": "zeta_d of the lateral spot (shimmy-mode damping: c_theta)",
    "bending.frequency": "f_b of the lateral spot (bending mode K_phi/I_phi)",
    "bending.amplitude": "A_b of the lateral spot (~ sqrt(q) k_lambda over C_phi)",
    "bending.zeta": "zeta_b of the lateral spot (~ C_phi / 2 sqrt(K_phi I_phi))",
    "torsion.frequency": "f_d of the torsion spot",
    "torsion.amplitude": "A_d of the torsion spot (~ sqrt(q), free of k_lambda)",
    "torsion.zeta": "zeta_d of the torsion spot (c_theta)",
}

#: Two-sided probability outside which chi^2 is reported as improbable [-].
CHI2_RANGE = 0.95


def chi_square_statistics(chisqr: float, J: np.ndarray, R: np.ndarray | None = None) -> dict:
    """How probable a fit's chi^2 is, for independent features and with their correlation.

    With n residuals r = (measured - predicted)/u and p fitted parameters, chi^2 = sum r^2. If every u is
    right and the features are independent, chi^2 ~ chi^2_(n - p): the fit's dof. The features of one run
    are correlated (correlation R, :meth:`calibration.fit._Problem.correlation_of`); the fit still weighs each
    by 1/u, so chi^2 = r^T P r with the residual projector P = I - J (J^T J)^-1 J^T and r ~ N(0, R): a weighted sum of
    chi^2_1 with the eigenvalues of A = P R P. Its mean is tr A (= n - p when R = I) and its variance
    2 tr A^2, larger than 2 (n - p) when features move together. It is approximated by c chi^2_nu
    (Satterthwaite) with c = tr A^2 / tr A and the effective dof nu = (tr A)^2 / tr A^2: the number of
    independent pieces of information the residuals carry.

    Parameters
    ----------
    chisqr : float
        chi^2 of the fit [-].
    J : numpy.ndarray
        (n, p) weighted Jacobian d r / d x at the optimum [-].
    R : numpy.ndarray, optional
        (n, n) correlation of the residuals [-]; None: independent.

    Returns
    -------
    dict
        ``chisqr``, ``n``, ``dof`` (n - p), ``redchi`` (chi^2 / dof), ``p_value`` (P(chi^2_dof >= chi^2)),
        ``redchi_range`` (the central :data:`CHI2_RANGE` range of chi^2_red under chi^2_dof), and with the
        correlation: ``effective_dof`` (nu), ``scale`` (c), ``p_value_correlated``,
        ``redchi_range_correlated`` (both equal to the independent ones when R is None or the identity),
        ``correlated`` (bool), ``improbable`` (``high``, ``low`` or None, from the correlated range) and
        ``statement`` (in words).
    """
    n, p = J.shape
    dof = n - p
    tail = (1.0 - CHI2_RANGE) / 2.0
    out: dict[str, Any] = {"chisqr": float(chisqr), "n": int(n), "dof": int(dof),
                           "redchi": float(chisqr / dof) if dof > 0 else math.nan}
    if dof <= 0 or not math.isfinite(chisqr):
        out.update(p_value=None, redchi_range=None, effective_dof=None, scale=None, p_value_correlated=None,
                   redchi_range_correlated=None, correlated=R is not None, improbable=None,
                   statement="chi^2 has no degrees of freedom left: its probability is undefined")
        return out
    out["p_value"] = float(stats.chi2.sf(chisqr, dof))
    out["redchi_range"] = [float(stats.chi2.ppf(tail, dof) / dof), float(stats.chi2.isf(tail, dof) / dof)]
    correlated = R is not None and not np.allclose(R, np.eye(n))
    if correlated:
        Q, _ = np.linalg.qr(J)
        PR = R - Q @ (Q.T @ R)                     # P R
        A = PR - (PR @ Q) @ Q.T                    # P R P
        tr, tr2 = float(np.trace(A)), float(np.sum(A * A))
        c, nu = tr2 / tr, tr * tr / tr2
    else:
        c, nu = 1.0, float(dof)
    out.update(effective_dof=float(nu), scale=float(c), correlated=bool(correlated),
               p_value_correlated=float(stats.chi2.sf(chisqr / c, nu)),
               redchi_range_correlated=[float(c * stats.chi2.ppf(tail, nu) / dof),
                                        float(c * stats.chi2.isf(tail, nu) / dof)])
    lo, hi = out["redchi_range_correlated"]
    red = out["redchi"]
    out["improbable"] = "high" if red > hi else "low" if red < lo else None
    pct = f"{100 * CHI2_RANGE:g} %"
    if correlated:
        words = (f"reduced chi-square {red:.3g} with {dof} dof ({n} residuals - {p} parameters). The features of "
                 f"a run are correlated, so chi^2 is distributed about as {c:.2g} chi^2 with {nu:.0f} effective "
                 f"dof (the independent information in the {n} residuals): its {pct} range is "
                 f"{lo:.2f}-{hi:.2f}, P(chi^2 this large) = {out['p_value_correlated']:.2g} (taken as independent: "
                 f"{out['redchi_range'][0]:.2f}-{out['redchi_range'][1]:.2f}, p = {out['p_value']:.2g})")
    else:
        words = (f"reduced chi-square {red:.3g} with {dof} dof ({n} residuals - {p} parameters, taken as "
                 f"independent): its {pct} range is {lo:.2f}-{hi:.2f}, P(chi^2 this large) = {out['p_value']:.2g}")
    out["statement"] = words
    return out


def left_out_words(left_out: Sequence[Mapping[str, Any]], most: int = 8) -> str:
    """The features a fit left out (``left_out``, the entries of :attr:`calibration.fit.CalibrationResult.left_out`)
    in words, grouped by reason and channel: "lateral.frequency, lateral.amplitude of run 3 channel 1 (edge: no
    valid peak); ..." (at most ``most`` groups, then a count)."""
    groups: dict[tuple, list[str]] = {}
    for e in left_out:
        groups.setdefault((e["reason"], e["run"], e["channel"]), []).append(e["feature"])
    words = [f"{', '.join(feats)} of run {run} channel {chan} ({reason})"
             for (reason, run, chan), feats in groups.items()]
    more = len(words) - most
    return "; ".join(words[:most]) + (f"; and {more} more channels" if more > 0 else "")


def residual_rows(runs: BenchRuns, final: PredictedChannels, blocks: np.ndarray, mask: np.ndarray,
                  names: np.ndarray) -> list[dict]:
    """Per run: the first lateral channel's main residuals under the legacy keys (``frequency``,
    ``amplitude``, ``zeta``, ``predicted``), and ``channels``: every channel's per-feature residuals and
    predictions.

    Parameters
    ----------
    runs : calibration.bench.BenchRuns
        The N runs of the fit.
    final : calibration.bench.PredictedChannels
        The prediction at the optimum (C channels).
    blocks : numpy.ndarray
        (C, 6) weighted residuals [-], main f/A/zeta then bending f/A/zeta
        (:meth:`calibration.fit._Problem.residual_blocks`).
    mask : numpy.ndarray
        (C, 6) bool [-]: the residual slots of the fit.
    names : numpy.ndarray
        (C, 6) feature name of each slot (None where the channel has none) [-].
    """
    table = final.table
    rows = []
    for k in range(runs.size):
        cs = np.flatnonzero(table.run == k)
        row: dict[str, Any] = {"run": runs.ids[k] if k < len(runs.ids) else k,
                               "strut_outer_length": float(runs.strut_outer_length[k]),
                               "speed": float(runs.speed[k]), "stable": bool(final.stable[cs[0]]) if cs.size else None}
        lateral = [c for c in cs if table.role[c] == "lateral"]
        first = lateral[0] if lateral else None
        for j, feat in enumerate(FEATURES):
            row[feat] = float(blocks[first, j]) if first is not None and mask[first, j] else None
        if first is not None:
            row["predicted"] = {"frequency_hz": float(final.frequency_hz[first]),
                                "amplitude": float(final.amplitude[first]), "zeta": float(final.zeta[first])}
        chans = []
        for c in cs:
            res = {str(names[c, j]): float(blocks[c, j]) for j in range(6) if mask[c, j]}
            pred = {"frequency_hz": float(final.frequency_hz[c]), "amplitude": float(final.amplitude[c]),
                    "zeta": float(final.zeta[c])}
            if table.role[c] == "lateral":
                pred.update({"bending_frequency_hz": float(final.bending_frequency_hz[c]),
                             "bending_amplitude": float(final.bending_amplitude[c]),
                             "bending_zeta": float(final.bending_zeta[c])})
            chans.append({"channel": table.labels[c], "role": table.role[c], "position": float(table.position[c]),
                          "residuals": res, "predicted": pred})
        row["channels"] = chans
        rows.append(row)
    return rows


def correlation_note(R: np.ndarray | None, keep: np.ndarray, channel_run: np.ndarray, n_runs: int) -> str:
    """How the standard errors treat the features: with their runs' correlation (sandwich), or independent.

    Parameters
    ----------
    R : numpy.ndarray or None
        (n, n) shrunk correlation of the n residuals kept [-] (:meth:`calibration.fit._Problem.correlation_of`);
        None: independent.
    keep : numpy.ndarray
        (C, 6) bool [-]: the residual slots of the fit.
    channel_run : numpy.ndarray
        (C,) run index of each channel [-].
    n_runs : int
        Number of runs.
    """
    if R is None or np.allclose(R, np.eye(R.shape[0])):
        return ("every feature weighed by 1/u and taken as independent: the runs carry no feature correlation "
                "(stored before it was measured, or measured without uncertainties)")
    slot_run = np.repeat(channel_run, 6).reshape(keep.shape)[keep]
    off = np.abs(R - np.diag(np.diag(R))) > 0
    with_corr = len({int(slot_run[i]) for i, j in zip(*np.nonzero(off), strict=True)})
    return (f"each feature weighed by 1/u; the standard errors carry the features' correlation within each run "
            f"(sandwich estimator; jackknife correlation of {with_corr} of {n_runs} runs, shrunk by "
            f"{CORRELATION_SHRINKAGE:g} towards independence; the other runs independent)")


def identifiability_summary(J: np.ndarray, names: Sequence[str], labels: Sequence[str], R: np.ndarray | None,
                            log: Sequence[bool]) -> dict:
    """SVD of the weighted sensitivity matrix J = d residual / d x at a fit's optimum (BENCH.md section 9.2), in
    numbers and words: singular values, right singular vectors (columns = varied parameters), the linearised
    standard error of each direction (1/s; with the features' correlation, the sandwich's sqrt(u^T R u)/s), a
    sentence per direction (which combination of the parameters the data determine, and how well) and which
    feature pins which coefficient (:func:`pinning`).

    Parameters
    ----------
    J : numpy.ndarray
        (n, p) weighted Jacobian of the n residuals in the p internal parameters x (ln theta for the positive
        coefficients) [-].
    names : sequence of str
        The p varied parameters.
    labels : sequence of str
        The feature name of each residual (:data:`calibration.fit.FEATURE_NAMES`).
    R : numpy.ndarray or None
        (n, n) correlation of the residuals [-]; None: independent.
    log : sequence of bool
        Per parameter: fitted as ln(value) (its direction is a power, its SE relative).

    Returns
    -------
    dict
        ``parameters``, ``singular_values``, ``vectors``, ``direction_stderr``, ``summary``, ``features``,
        ``pinned_by`` and ``pinning``: the ``identifiability`` of :class:`calibration.fit.CalibrationResult`.
    """
    _, s, vt = np.linalg.svd(J, full_matrices=False)
    names = list(names)
    # the SE along each direction v_i: 1/s_i, or with the features' correlation R the sandwich's
    # sqrt(v_i^T (J^T J)^-1 J^T R J (J^T J)^-1 v_i) = sqrt(u_i^T R u_i) / s_i (u_i the left singular vector)
    if R is not None and np.all(s > 0):
        U = J @ vt.T / s
        dir_se = np.sqrt(np.maximum(np.einsum("ki,kl,li->i", U, R, U), 0.0)) / s
    else:
        dir_se = np.array([1.0 / si if si > 0 else math.inf for si in s])
    words = []
    for i in range(s.size):
        v = vt[i] * np.sign(vt[i][np.argmax(np.abs(vt[i]))])
        terms = [f"{n}^{c:+.2f}" if lg else f"{c:+.2f} {n}" for n, c, lg in zip(names, v, log, strict=True)
                 if abs(c) >= 0.05]
        se = float(dir_se[i])
        combo = " * ".join(terms) if terms else "(none)"
        if se < 0.1:
            verdict = f"well determined (about {100 * se:.2g} % in this direction)"
        elif se < 1.0:
            verdict = f"weakly determined (about {100 * se:.0f} % in this direction)"
        else:
            verdict = "NOT determined by these features"
        words.append(f"{combo}: {verdict}")
    pinned, pin_words = pinning(J, labels, names, R, log)
    return {"parameters": names, "singular_values": s.tolist(), "vectors": vt.tolist(),
            "direction_stderr": [float(v) if math.isfinite(v) else None for v in dir_se], "summary": words,
            "features": sorted(set(labels), key=FEATURE_NAMES.index), "pinned_by": pinned, "pinning": pin_words}


#: A feature "pins" a coefficient if leaving it out raises the coefficient's standard error by this factor.
PIN_FACTOR = 1.25


def _stderrs(J: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Linearised SEs sqrt(diag((J^T J)^-1)) [internal units], inf where the curvature is singular; with the
    residuals' correlation ``R``, of the sandwich (J^T J)^-1 J^T R J (J^T J)^-1."""
    p = J.shape[1]
    if J.shape[0] == 0:
        return np.full(p, np.inf)
    jtj = J.T @ J
    if R is not None and np.linalg.cond(jtj) <= 1e14:
        inv = np.linalg.inv(jtj)
        return np.sqrt(np.maximum(np.diag(inv @ (J.T @ R @ J) @ inv), 0.0))
    if np.linalg.cond(jtj) > 1e14:
        # per-parameter: a direction the data do not see makes every parameter in it undetermined
        w, V = np.linalg.eigh(jtj)
        big = w > w.max() * 1e-14
        inv = (V[:, big] / w[big]) @ V[:, big].T
        se = np.sqrt(np.maximum(np.diag(inv), 0.0))
        null = np.abs(V[:, ~big]).max(axis=1) if (~big).any() else np.zeros(p)
        return np.where(null > 1e-3, np.inf, se)
    return np.sqrt(np.maximum(np.diag(np.linalg.inv(jtj)), 0.0))


def pinning(J: np.ndarray, labels: Sequence[str], names: Sequence[str], R: np.ndarray | None,
            log: Sequence[bool]) -> tuple[dict, list[str]]:
    """Which feature pins which coefficient: for each feature kind, the SEs without its residuals (with the
    features' correlation ``R``, sandwich SEs).

    Parameters
    ----------
    J : numpy.ndarray
        (n, p) weighted Jacobian of the residuals in the internal parameters [-].
    labels : sequence of str
        The feature name of each of the n residuals.
    names : sequence of str
        The p varied parameters.
    R : numpy.ndarray or None
        (n, n) correlation of the residuals [-]; None: independent.
    log : sequence of bool
        Per parameter: fitted as ln(value), so its SE is relative.

    Returns ``pinned_by`` {coefficient: [{feature, stderr_without}, ...]} (features whose removal raises the
    SE by >= :data:`PIN_FACTOR`, strongest first) and one sentence per coefficient.
    """
    labels = np.asarray(list(labels), dtype=object)
    kinds = [f for f in FEATURE_NAMES if f in set(labels)]
    log = list(log)
    full = _stderrs(J, R)
    without = {k: _stderrs(J[labels != k], None if R is None else R[np.ix_(labels != k, labels != k)])
               for k in kinds}
    pinned: dict[str, list[dict]] = {}
    words: list[str] = []

    def pct(v: float) -> str:
        return "not determined" if not math.isfinite(v) or v >= 1.0 else f"{100 * v:.2g} %"

    for i, name in enumerate(names):
        rows = []
        for k in kinds:
            se = float(without[k][i])
            if not math.isfinite(full[i]) or se >= PIN_FACTOR * full[i]:
                rows.append({"feature": k, "stderr_without": se if math.isfinite(se) else None})
        rows.sort(key=lambda r: -(r["stderr_without"] if r["stderr_without"] is not None else math.inf))
        pinned[name] = rows
        unit = "relative" if log[i] else "absolute"
        if not math.isfinite(full[i]) or full[i] >= 1.0:
            words.append(f"{name}: NOT determined by the features used ({', '.join(kinds)})")
        elif not rows:
            words.append(f"{name}: SE {pct(full[i])} ({unit}), shared by several features (no single one is "
                         "indispensable)")
        else:
            parts = [f"{r['feature']} [{FEATURE_ROLE[r['feature']]}] (without it: "
                     f"{pct(r['stderr_without'] if r['stderr_without'] is not None else math.inf)})"
                     for r in rows[:3]]
            words.append(f"{name}: SE {pct(full[i])} ({unit}), pinned by " + "; ".join(parts))
    return pinned, words


def fit_warnings(out: lmfit.minimizer.MinimizerResult, est: Mapping[str, Any], corr: Mapping[str, Mapping[str, float]],
                 ident: dict, fit_stats: Mapping[str, Any] | None = None) -> list[str]:
    """The warnings of a fit, in words: no convergence, a coefficient at its bound or without a standard error,
    strongly correlated coefficients (|r| > 0.95), an improbably large or small chi^2 (``fit_stats``,
    :func:`chi_square_statistics`), directions the features do not identify (singular value < 1).

    Parameters
    ----------
    out : lmfit.minimizer.MinimizerResult
        The optimiser's result.
    est : mapping
        The estimates by name (:class:`calibration.fit.ParameterEstimate`).
    corr : mapping
        Their correlation, ``corr[a][b]`` [-].
    ident : dict
        :func:`identifiability_summary` of the fit.
    fit_stats : mapping, optional
        :func:`chi_square_statistics` of the fit.
    """
    w: list[str] = []
    if not out.success:
        w.append(f"the optimiser did not report convergence: {out.message}")
    for name, e in est.items():
        span = math.log(e.upper / e.lower) if e.log else (e.upper - e.lower)
        pos = math.log(e.value / e.lower) if e.log else e.value - e.lower
        if span > 0 and (pos < 1e-3 * span or pos > (1 - 1e-3) * span):
            w.append(f"{name} = {e.value:.4g} is at its bound ({e.lower:.4g}, {e.upper:.4g}): the data push it out")
        if e.stderr is None:
            w.append(f"{name}: standard error unavailable (singular or ill-conditioned curvature)")
    seen = set()
    for a, row in corr.items():
        for b, c in row.items():
            if a != b and (b, a) not in seen and np.isfinite(c) and abs(c) > 0.95:
                w.append(f"{a} and {b} are strongly correlated ({c:+.3f}): the data determine a combination, "
                         "not each one")
            seen.add((a, b))
    if fit_stats is not None and fit_stats.get("improbable") == "high":
        w.append(f"improbably large chi-square, beyond its {100 * CHI2_RANGE:g} % range: {fit_stats['statement']}. "
                 "The model does not explain the data within their uncertainties (uncertainties too small, or a "
                 "model-form bias): the standard errors are too small by about sqrt(reduced chi-square)")
    elif fit_stats is not None and fit_stats.get("improbable") == "low":
        w.append(f"improbably small chi-square, beyond its {100 * CHI2_RANGE:g} % range: {fit_stats['statement']}. "
                 "The uncertainties look overestimated: the standard errors are conservative")
    for sentence, s in zip(ident["summary"], ident["singular_values"], strict=True):
        if s < 1.0:
            w.append(f"not identifiable: {sentence}")
    return w
