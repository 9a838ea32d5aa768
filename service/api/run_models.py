"""The models of the runs routes (:mod:`service.api.runs`, :mod:`service.api.samples`): a run, its channels and
features, a page of runs, spectra, an exclusion, an upload's answer and a file's record listing.

Units: SI throughout (m, m/s, N, Hz, s).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.api.types import CountsFirst, Page


class FeaturesOut(BaseModel):
    """Spectral features of a run (BENCH.md section 5), on velocity."""

    algorithm_version: str = Field(description="feature algorithm (`calibration.features.ALGORITHM_VERSION`)")
    frequency_hz: float | None = Field(description="dominant frequency f_d [Hz]")
    frequency_std: float | None = Field(description="standard uncertainty of f_d [Hz]; null for an `edge` record")
    amplitude: float | None = Field(description="band-RMS velocity amplitude A_d [m/s]")
    amplitude_std: float | None = Field(description="standard uncertainty of A_d [m/s]")
    zeta: float | None = Field(description="peak damping feature ζ_d [-]; null when the peak is unresolved")
    zeta_std: float | None = Field(description="standard uncertainty of ζ_d [-]")
    resolved: bool = Field(description="true when the peak is resolved (ζ_d defined)")
    flags: list[str] = Field(description="quality flags of the analysis, e.g. `clipping`, `non_stationary`")
    n_segments: int = Field(description="Welch segments averaged [-]")


class ExclusionOut(BaseModel):
    """Why a run is excluded from new calibrations."""

    at: str = Field(description="when (RFC 3339, UTC)")
    by: str | None = Field(description="the API key's name (or `cli`)")
    reason: str | None = Field(description="why")


class ExclusionIn(BaseModel):
    """The reason for excluding a run."""

    model_config = ConfigDict(extra="forbid")

    reason: str = Field(min_length=1, max_length=2000, pattern=r"\S", description="why the run is excluded, e.g. "
                        "`load mistyped: 1e300 N`")


class BendingOut(BaseModel):
    """Bending-peak features of a lateral channel (BENCH.md section 9.3)."""

    available: bool = Field(description="false: no bending features (`reason` says why, e.g. fs too low)")
    reason: str | None = Field(None, description="why the bending features are unavailable")
    flags: list[str] = Field(default_factory=list, description="`bending_unavailable`, `zeta_at_bound`")
    frequency_hz: float | None = Field(None, description="bending frequency f_b [Hz]")
    frequency_std: float | None = Field(None, description="standard uncertainty of f_b [Hz]")
    amplitude: float | None = Field(None, description="band-RMS velocity amplitude A_b over f_b ± 0.02 f_b [m/s]")
    amplitude_std: float | None = Field(None, description="standard uncertainty of A_b [m/s]")
    zeta: float | None = Field(None, description="bending damping ζ_b [-]")
    zeta_std: float | None = Field(None, description="standard uncertainty of ζ_b [-]")


class LineOut(BaseModel):
    """A deterministic line taken out of a channel's record before its features were read."""

    frequency_hz: float = Field(description="mean frequency of the line [Hz]")
    amplitude: float = Field(description="amplitude of the sinusoid as velocity (peak) [m/s]")
    source: str = Field(description="`rim k=3` (flywheel rim order), `wheel k=1`, `mains k=2` or `detected`")
    ratio: float = Field(description="whole-record periodogram over the continuous spectrum at the line [-]")


class TachoOut(BaseModel):
    """What the channel's once-per-revolution tacho reference record says of the flywheel."""

    revolution_hz: float = Field(description="mean revolution rate of the flywheel [Hz]")
    speed: float | None = Field(None, description="2 π R_fw × revolution rate [m/s] (null without R_fw)")
    wander: float = Field(description="RMS of the per-revolution speed about its mean, relative [-]")
    pulses: int = Field(description="pulses found [-]")


class ConditioningOut(BaseModel):
    """What was taken out of a channel's record before its features were read (``calibration.features.lines``)."""

    lines: list[LineOut] = Field(default_factory=list, description="lines subtracted: rotation orders, mains, "
                                                                   "detected lines")
    kept_tones: list[float] = Field(default_factory=list, description="unexplained tones kept as the structure's "
                                                                      "own (a limit cycle) and their harmonics [Hz]")
    dropouts: int = Field(0, description="speckle drop-outs found (holds and bursts) [-]")
    dropout_samples: int = Field(0, description="samples replaced by interpolation [-]")
    drift: float = Field(0.0, description="slope of the drift removed [record unit per s] (0: none significant)")
    tacho: TachoOut | None = Field(None, description="the tacho reading, when the channel has a reference record")
    flags: list[str] = Field(default_factory=list, description="`dropouts`, `speed_mismatch` (tacho speed and "
                                                              "stated speed differ by more than 1 %)")


class ChannelFeaturesOut(BaseModel):
    """A channel's features: main (lateral, torsion), bending (lateral), what was taken out of its record
    first, and all flags."""

    main: FeaturesOut | None = Field(None, description="f_d, A_d, ζ_d (BENCH.md 5); null for `other` channels")
    bending: BendingOut | None = Field(None, description="f_b, A_b, ζ_b (BENCH.md 9.3); lateral channels only")
    conditioning: ConditioningOut | None = Field(None, description="lines, drift and drop-outs taken out of the "
                                                 "record before the features were read (null: stored before)")
    flags: list[str] = Field(default_factory=list, description="flags of the channel's features")


class ChannelOut(BaseModel):
    """One channel of a run: which record, which spot, its features."""

    number: int = Field(description="1-based channel number in the run")
    role: str = Field(description="`lateral` (z_m φ′), `torsion` (r θ′) or `other` (stored, not fitted)")
    position: float | None = Field(description="z_m below the clamp (lateral) or r from the steering axis "
                                   "(torsion) [m]")
    primary: bool = Field(description="the run's primary channel (its samples are the run's samples download)")
    record: int = Field(description="1-based record number in the file (dataset 58 or value column)")
    node: int | None = Field(description="UFF response node")
    direction: int | None = Field(description="UFF response direction")
    quantity: str = Field(description="`velocity`, `displacement` or `acceleration`")
    unit: str = Field(description="unit of the stored samples")
    n_samples: int = Field(description="number of samples [-]")
    sha256: str = Field(description="sha256 of the stored samples' bytes [hex]")
    features: ChannelFeaturesOut


class RunOut(BaseModel):
    """A stored run: its test condition, record facts, features and quality flags."""

    run_id: int = Field(description="run id")
    label: str | None = Field(description="short label, e.g. `H1-V05`")
    gear: str | None = Field(description="gear name")
    gear_version: int | None = Field(None, description="the gear file's version the run was measured against")
    strut_outer_length: float = Field(description="strut outer-cylinder free length L1 [m]")
    speed: float = Field(description="flywheel surface speed V [m/s]")
    load: float = Field(description="total vertical load on both wheels F_z [N]")
    p_L: float = Field(description="left tyre pressure / rated pressure [-]")
    p_R: float = Field(description="right tyre pressure / rated pressure [-]")
    z_m: float = Field(description="vibrometer spot distance below the clamp [m]")
    quantity: str = Field(description="`velocity`, `displacement` or `acceleration`")
    unit: str = Field(description="unit of the stored samples, as the file gave it (e.g. `mm/s`)")
    si_scale: float = Field(description="factor from the stored samples to SI (m/s, m or m/s²) [SI unit / unit]")
    sampling_rate: float = Field(description="sampling rate fs [Hz]")
    n_samples: int = Field(description="number of samples [-]")
    duration: float = Field(description="record length [s]")
    start_time: str | None = Field(description="start of the record, ISO 8601 UTC")
    operator: str | None = Field(description="who measured")
    notes: str | None = Field(description="notes")
    source_filename: str = Field(description="uploaded file name")
    source_format: str = Field(description="`uff58`, `uff58b`, `csv` or `txt`")
    source_sha256: str = Field(description="sha256 of the file's bytes [hex]")
    record_number: int = Field(description="1-based record number in the file")
    defaults: list[str] = Field(description="metadata fields taken from the gear file's defaults")
    features: FeaturesOut | None = Field(description="spectral features (current algorithm)")
    flags: list[str] = Field(description="quality flags (of the features and of ingestion)")
    excluded: bool = Field(False, description="true: excluded from new calibrations (kept, and still named by "
                           "the calibrations that used it)")
    exclusion: ExclusionOut | None = Field(None, description="who excluded it, when and why; null when included")
    channels: list[ChannelOut] = Field(default_factory=list, description="the run's channels (the first lateral "
                                       "one is the primary: the fields above describe it)")
    channel_rule: str = Field("single", description="how records were mapped to roles: `single`, `explicit` or "
                              "the geometry rule in words")
    rim_radius: float | None = Field(None, description="flywheel rim radius R_fw [m] (run metadata, else the gear's "
                                     "[bench] rim_radius); null when unknown or stored before it existed")
    mains_frequency: float | None = Field(None, description="mains frequency [Hz] (run metadata, else the gear's "
                                          "[bench], else the setting); null for runs stored before it existed")


class UploadOut(RunOut):
    """The run of an upload: ``created`` false when the same bytes and metadata were stored before."""

    created: bool = Field(description="true: stored by this request (201); false: an existing run (200)")


class RunPage(Page[RunOut], CountsFirst):
    """A page of runs."""

    total: int = Field(description="runs matching the filters [-]")
    offset: int = Field(description="runs skipped [-]")


class PsdOut(BaseModel):
    """The reduced velocity PSD of the analysis band."""

    frequency: list[float] = Field(description="frequencies [Hz]")
    psd: list[float] = Field(description="velocity power spectral density [(m/s)²/Hz]")


class SpectrumOut(BaseModel):
    """A run's spectrum: the reduced PSD and the features detected in it."""

    run_id: int
    gear: str | None
    strut_outer_length: float = Field(description="L1 [m]")
    speed: float = Field(description="V [m/s]")
    features: FeaturesOut
    psd: PsdOut


class ChannelSpectrumOut(BaseModel):
    """A channel's spectrum: the Welch PSD of the main band (0.1-60 Hz) and, for a lateral channel with a
    bending peak, of the bending band (95-525 Hz), with the stored features."""

    run_id: int
    channel: ChannelOut
    psd: PsdOut = Field(description="main band 0.1-60 Hz")
    bending_psd: PsdOut | None = Field(description="bending band 95-525 Hz (lateral channels with fs > 1050 Hz)")


# ------------------------------------------------------------------------------------------- inspect


class RecordListingOut(BaseModel):
    """One record of a file, as listed for mapping (header only)."""

    record: int = Field(description="1-based record number (dataset 58, in file order)")
    point: int = Field(description="scan point number (UFF response node)")
    direction: int = Field(description="UFF response direction")
    direction_label: str = Field(description="`+Y`, `-Z`, ...")
    label: str = Field(description="the record's label (UFF ID line 1), e.g. `Vib  Velocity`")
    kind: Literal["response", "reference", "spectrum", "frf", "coherence", "other"] = Field(
        description="signal kind: `response` (a vibrometer time record: the only kind a vibration channel can be), "
                    "`reference` (a reference time record: tacho or force), `spectrum`, `frf`, `coherence`, `other`")
    kind_name: str = Field(description="the kind in words")
    function_type: int = Field(description="UFF function type (1 = time response, 2 = auto spectrum, ...)")
    function_name: str = Field(description="the function type in words")
    quantity: str = Field(description="the ordinate's quantity, e.g. `velocity`, `voltage`")
    unit: str = Field(description="the ordinate's unit label")
    n_samples: int = Field(description="number of values [-]")
    step: float = Field(description="abscissa increment [s for a time record, Hz for a spectrum]")
    step_unit: str = Field(description="`s` or `Hz`")
    vibration: bool = Field(description="true: can be mapped to a vibration role (a response time record)")
    reference_record: int | None = Field(description="the reference time record at the same point, if any (carried "
                                         "with the channel)")
    role: Literal["lateral", "torsion", "other"] | None = Field(
        description="the role the clamp-frame geometry rule gives it; null where the rule does not apply")
    position: float | None = Field(description="its position by the geometry rule [m]: z_m below the clamp "
                                   "(lateral) or r from the steering axis (torsion); null where the rule does not "
                                   "apply")
    coordinates: list[float] | None = Field(description="the point's (x, y, z) in the file's geometry [m], if any")


class InspectOut(BaseModel):
    """A file's records, for choosing the channel mapping of an upload (nothing is stored)."""

    filename: str = Field(description="the uploaded file's name")
    format: Literal["uff", "text"] = Field(description="`uff` or `text` (a text file's records are its value "
                                           "columns: not listed)")
    n_records: int = Field(description="records (datasets 58) in the file [-]")
    records: list[RecordListingOut]
    points: list[int] = Field(description="scan points with a vibrometer (response) time record")
    geometry: Literal["none", "clamp", "scanning_head"] = Field(
        description="the file's geometry (dataset 15/2411): `clamp` (the geometry rule applies: roles and positions "
                    "pre-filled), `scanning_head` (a 2-D scanning-head frame: give the mapping), or `none`")
    rule: str | None = Field(description="the geometry rule in words, when it applies")
