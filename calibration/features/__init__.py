"""The bench features of a record: the model-free measurement definitions (BENCH.md sections 4, 5, 9.3, 11).

One definition of every feature, applied to a measured record and, through the expected Welch estimate, to a
prediction of the bench forward model (:mod:`calibration.bench`): measurement and prediction share every
detail. Nothing here knows the shimmy model; the package imports only :mod:`calibration.errors`, numpy,
scipy and numba. SI units throughout [Hz, m/s, (m/s)^2/Hz, -].

Modules (what each owns)
    ``welch``
        The Welch estimate of a record (:func:`welch_segments`, :func:`welch_psd`: 10 s Hann segments, 50 %
        overlap, 0.1-60 Hz, displacement and acceleration converted to velocity; BENCH.md 5.1, 6) and its
        expectation for a model PSD through the Hann kernel (:func:`expected_welch`, :func:`hann_kernel`;
        BENCH.md 4). :class:`SpectrumError`, the error of the whole feature extraction.
    ``peak``
        The peak fit of BENCH.md 5.2 step 2: a kernel-convolved SDOF peak on a log-linear background,
        re-centred 2 to 5 passes, each polished by Newton's steps to its minimum (:class:`PeakFit`).
    ``main_peak``
        The main-peak features f_d, A_d, zeta_d of the 2-50 Hz band with their jackknife uncertainties and
        quality flags (:func:`measure_features`, :func:`features_from_psd`, :class:`Features`; BENCH.md 5.2,
        5.3), their first-order sensitivity to the spectrum (:func:`feature_sensitivity`), and the stored
        definition (:data:`ALGORITHM_VERSION`, :data:`ANALYSIS_PARAMS`).
    ``bending``
        The bending-peak features f_b, A_b, zeta_b of a lateral record, 100-500 Hz (:func:`measure_bending`,
        :func:`bending_from_psd`, :class:`BendingFeatures`; BENCH.md 9.3).
    ``lines``
        Rotation orders, mains lines, drift and drop-outs taken out of a record before its features are read
        (:func:`clean_record`, :class:`BenchLines`, :class:`Conditioning`; BENCH.md 11).
    ``channels``
        Every channel of a multi-channel run: checked (:func:`check_channels`), cleaned and measured
        (:func:`measure_channels`, :class:`ChannelFeatures`), and the correlation of all their features
        from the joint jackknife replicates (:func:`feature_correlation`, :data:`FEATURE_SLOTS`).
    ``sensitivity``
        The implicit-function theorem on a least-squares fit (:func:`minimiser_sensitivity`): how a fit's
        minimiser moves with its data, which the feature sensitivities use.

The names below are re-exported from those modules; the private helpers and the numerical settings of the
fits stay in their modules (``calibration.features.peak.X_SCALE``, ...).
"""

from __future__ import annotations

from calibration.features.bending import (
    BENDING_BAND,
    BENDING_PARAMS,
    BendingFeatures,
    BendingFit,
    bending_bins,
    bending_from_psd,
    bending_grid,
    bending_segments,
    bending_sensitivity,
    expected_welch_bending,
    measure_bending,
)
from calibration.features.channels import (
    CHANNEL_ROLES,
    FEATURE_SLOTS,
    ChannelError,
    ChannelFeatures,
    ChannelRecord,
    check_channels,
    feature_correlation,
    measure_channels,
)
from calibration.features.lines import (
    CONDITIONING_PARAMS,
    BenchLines,
    Conditioning,
    Line,
    LineError,
    Tacho,
    clean_record,
    find_dropouts,
    read_tacho,
)
from calibration.features.main_peak import (
    ALGORITHM_VERSION,
    AMPLITUDE_BAND_MIN,
    AMPLITUDE_BAND_REL,
    ANALYSIS_PARAMS,
    FLAGS,
    PEAK_BAND,
    Features,
    amplitude_sensitivity,
    feature_sensitivity,
    features_from_psd,
    measure_features,
    unresolved_features,
)
from calibration.features.peak import PeakFit, fit_inside
from calibration.features.sensitivity import minimiser_sensitivity
from calibration.features.welch import (
    F_MAX,
    MIN_SEGMENTS,
    QUANTITIES,
    SEGMENT_DURATION,
    SpectrumError,
    expected_welch,
    expected_welch_grid,
    hann_kernel,
    hann_kernel_weights,
    welch_psd,
    welch_segments,
)

__all__ = [
    # welch
    "F_MAX", "MIN_SEGMENTS", "QUANTITIES", "SEGMENT_DURATION", "SpectrumError", "expected_welch",
    "expected_welch_grid", "hann_kernel", "hann_kernel_weights", "welch_psd", "welch_segments",
    # peak
    "PeakFit", "fit_inside",
    # main_peak
    "ALGORITHM_VERSION", "AMPLITUDE_BAND_MIN", "AMPLITUDE_BAND_REL", "ANALYSIS_PARAMS", "FLAGS", "PEAK_BAND",
    "Features", "amplitude_sensitivity", "feature_sensitivity", "features_from_psd", "measure_features",
    "unresolved_features",
    # bending
    "BENDING_BAND", "BENDING_PARAMS", "BendingFeatures", "BendingFit", "bending_bins", "bending_from_psd",
    "bending_grid", "bending_segments", "bending_sensitivity", "expected_welch_bending", "measure_bending",
    # lines
    "CONDITIONING_PARAMS", "BenchLines", "Conditioning", "Line", "LineError", "Tacho", "clean_record",
    "find_dropouts", "read_tacho",
    # channels
    "CHANNEL_ROLES", "FEATURE_SLOTS", "ChannelError", "ChannelFeatures", "ChannelRecord", "check_channels",
    "feature_correlation", "measure_channels",
    # sensitivity
    "minimiser_sensitivity",
]
