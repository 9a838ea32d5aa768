"""Gear description: the parameter file (TOML), its validation, variants, and strut stiffness.

A gear file names every parameter of MODEL.md section 5 in SI units, grouped in sections; keys are
unique across sections so that any of them can be overridden by its bare name. See
``data/gears/paper-nlg.toml`` for a commented example.

The optional ``[envelope]`` section declares the range of conditions the gear description is valid for
(strut outer-cylinder length L1, speed, load, tyre pressure); :func:`envelope` completes it with defaults derived
from the geometry and :func:`check_condition` lists the violations of a condition. The operating conditions'
nominal values, ``[envelope]`` ranges and ``[bench]`` properties are bounded by the one table of physical bounds,
:data:`calibration.quantities.BOUNDS`.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import GearFileError
from calibration.quantities import BOUNDS, QUANTITIES

#: Directory of the bundled gear files: ``data/gears`` of the project, installed as package data of the
#: resource package ``shimmylab_data`` (an installed package is a directory on disk: no zip imports).
GEAR_DIR = Path(str(resources.files("shimmylab_data") / "gears")).resolve()


@dataclass(frozen=True)
class Key:
    """Schema entry of one gear-file key.

    ``lo``/``hi`` bound the physically meaningful values (exclusive unless ``lo_inclusive``);
    ``scale`` is the plausible range of magnitudes, used to catch a value typed in the wrong unit
    (E = 210 instead of 210e9).
    """

    section: str
    unit: str
    meaning: str
    lo: float = -math.inf
    hi: float = math.inf
    scale: tuple[float, float] | None = None
    scale_hint: str = ""
    lo_inclusive: bool = False


_POS = 0.0


def _bounded(section: str, quantity: str, meaning: str, hint: str, *, lo_inclusive: bool = False) -> Key:
    """The key of a quantity with physical bounds (:data:`calibration.quantities.BOUNDS`): a value <= 0 (< 0 with
    ``lo_inclusive``, where 0 means an open lower bound) is not physical, and one outside the bounds is refused as
    implausible (the wrong unit, or no such gear)."""
    bounds = BOUNDS[quantity]
    return Key(section, QUANTITIES[quantity].unit, meaning, 0.0, math.inf, (bounds.lo, bounds.hi), hint,
               lo_inclusive=lo_inclusive)


#: Keys that a gear file may leave out, with the value that reproduces the paper's assumption 3
#: (geometry and inertia independent of L1).
OPTIONAL: dict[str, float] = {"dH_dL1": 0.0, "m_low": 0.0, "m_tube": 0.0}
#: Every numeric key of a gear file: section, unit, meaning, admissible range.
SCHEMA: dict[str, Key] = {
    # geometry
    "e": Key("geometry", "m", "mechanical caster (trail)", -5.0, 5.0, (1e-4, 5.0), "m (0.12, not 120 mm)"),
    "delta": Key("geometry", "rad", "rake angle", -math.pi / 2, math.pi / 2, None, "rad in (-pi/2, pi/2)"),
    "H": Key("geometry", "m", "attachment point to tyre contact at the nominal L1", _POS, 50.0, (1e-3, 50.0), "m"),
    "dH_dL1": Key("geometry", "-", "change of H per change of L1 (0: H fixed, paper assumption 3; 1: the "
                  "strut is re-clamped and lowered to the same contact, BENCH.md section 1.2)", -10.0, 10.0),
    "R": Key("geometry", "m", "wheel radius", _POS, 5.0, (1e-3, 5.0), "m (0.362, not 362 mm)"),
    "D": Key("geometry", "m", "wheel centre-plane spacing", _POS, 10.0, (1e-3, 10.0), "m"),
    # inertia
    "I_theta": Key("inertia", "kg m^2", "strut torsional moment of inertia", _POS, 1e6, (1e-7, 1e6),
                   "kg m^2 (0.02 for a bench gear, 100 for an airliner's)"),
    "I_phi": Key("inertia", "kg m^2", "fixed part of the lateral-bending moment of inertia about the attachment",
                 0.0, 1e6, lo_inclusive=True),
    "m_low": Key("inertia", "kg", "mass lumped at the contact height H(L1), adds m_low H^2 to I_phi", 0.0, 1e6,
                 lo_inclusive=True),
    "m_tube": Key("inertia", "kg", "outer-cylinder mass (uniform bar of length L1), adds m_tube L1^2/3 to I_phi",
                  0.0, 1e6, lo_inclusive=True),
    "I_w": Key("inertia", "kg m^2", "spin inertia of one wheel", 0.0, 1e5, lo_inclusive=True),
    # damping
    "C_theta": Key("damping", "N m s/rad", "strut torsional damping", 0.0, 1e8, lo_inclusive=True),
    "C_phi": Key("damping", "N m s/rad", "strut lateral-bending damping", 0.0, 1e8, lo_inclusive=True),
    "C_sh": Key("damping", "N m s/rad", "shimmy damper", 0.0, 1e8, lo_inclusive=True),
    # tyre
    "k_v": Key("tyre", "N/m", "nominal tyre vertical stiffness", _POS, math.inf, (1e2, 1e10), "N/m (4.0e6)"),
    "w": Key("tyre", "m", "tyre width", _POS, 5.0, (1e-3, 5.0), "m (0.245, not 245 mm)"),
    "eta_m": Key("tyre", "rad", "limit slip angle of the aligning moment", _POS, math.pi / 2, None,
                 "rad in (0, pi/2), e.g. 0.1745 for 10 deg"),
    "p_L": _bounded("tyre", "p_L", "left tyre pressure / rated pressure", "ratio, 1 = rated"),
    "p_R": _bounded("tyre", "p_R", "right tyre pressure / rated pressure", "ratio, 1 = rated"),
    # strut (Eqs. 19-20)
    "d1": Key("strut", "m", "outer diameter of the strut outer cylinder", _POS, 5.0, (1e-4, 5.0), "m"),
    "d2": Key("strut", "m", "inner diameter of the strut outer cylinder", 0.0, 5.0, (0.0, 5.0), "m",
              lo_inclusive=True),
    "d3": Key("strut", "m", "diameter of the strut inner cylinder", _POS, 5.0, (1e-4, 5.0), "m"),
    "d4": Key("strut", "m", "equivalent diameter of the wheel rod", _POS, 5.0, (1e-5, 5.0), "m"),
    "L1": _bounded("strut", "strut_outer_length", "nominal length of the strut outer cylinder",
                   "m (1.688, not 1688 mm)"),
    "L2": Key("strut", "m", "length of the strut inner cylinder", 0.0, 50.0, (0.0, 50.0), "m", lo_inclusive=True),
    "L3": Key("strut", "m", "equivalent length of the wheel rod", 0.0, 50.0, (0.0, 50.0), "m", lo_inclusive=True),
    "E": Key("strut", "Pa", "elastic modulus", _POS, math.inf, (1e8, 1e13), "Pa (210e9 for steel, not 210)"),
    "G": Key("strut", "Pa", "shear modulus", _POS, math.inf, (1e8, 1e13), "Pa (80e9 for steel, not 80)"),
    # operating point
    "load": _bounded("operating", "load", "nominal total vertical load on the gear", "N (160e3 for 160 kN)"),
    "speed": _bounded("operating", "speed", "nominal speed", "m/s (50, not 180 km/h)"),
}

#: Optional ``[bench]`` section: the flywheel-bench disturbance and measurement (BENCH.md sections 2-3).
BENCH_SCHEMA: dict[str, Key] = {
    "q": Key("bench", "m", "disturbance level, S_w = q V (BENCH.md section 2)", _POS, 1.0),
    "z_m": _bounded("bench", "z_m", "default vibrometer spot distance below the clamp", "m (0.08 for 8 cm)"),
    "noise_asd": Key("bench", "m/s/sqrt(Hz)", "vibrometer noise density", 0.0, 1.0, lo_inclusive=True),
    "fs": _bounded("bench", "sampling_rate", "default sampling rate of synthetic records", "Hz (2000)"),
    "rim_radius": _bounded("bench", "rim_radius", "flywheel rim radius R_fw (rotation orders V/(2 pi R_fw))",
                           "m (0.3, not 300 mm)"),
    "mains_frequency": _bounded("bench", "mains_frequency", "mains frequency of the bench's lab (50 or 60)",
                                "Hz (50 or 60)"),
}

#: Optional ``[envelope]`` section: the valid range ``[lo, hi]`` of each condition quantity, inclusive (a lower
#: bound of 0 excludes 0: every one of them must be > 0 in the model), within the physical bounds
#: (:data:`calibration.quantities.BOUNDS`). Where a key is not given, :func:`envelope` derives a default (its
#: docstring states the rules).
ENVELOPE_SCHEMA: dict[str, Key] = {
    "strut_outer_length": _bounded("envelope", "strut_outer_length", "strut outer-cylinder length L1", "m",
                                   lo_inclusive=True),
    "speed": _bounded("envelope", "speed", "rolling speed V", "m/s", lo_inclusive=True),
    "load": _bounded("envelope", "load", "total vertical load on the gear F_z", "N", lo_inclusive=True),
    "pressure": _bounded("envelope", "pressure", "tyre pressure / rated pressure (p_L and p_R)", "ratio, 1 = rated",
                         lo_inclusive=True),
}
#: Envelope keys renamed before the first release -> their name now. A gear file with the old key is refused,
#: naming the new one; a stored file (read again by the gear registry) is read with :func:`renamed_keys_read`.
RENAMED_ENVELOPE_KEYS: dict[str, str] = {"strut_length": "strut_outer_length"}
#: Condition field -> the envelope key that bounds it.
CONDITION_ENVELOPE: dict[str, str] = {"strut_outer_length": "strut_outer_length", "speed": "speed", "load": "load",
                                      "p_L": "pressure", "p_R": "pressure"}
#: Keys of the ``[gear]`` section (all text).
GEAR_META: dict[str, str] = {"name": "gear name", "description": "free text",
                             "variant": "default model variant (MODEL.md section 4)"}

#: Model switches (MODEL.md section 4) and their admissible values.
SWITCHES: dict[str, str] = {
    "c_sh": "shimmy damper C_sh adds to torsional damping (0 or 1)",
    "g": "sign of the gyroscopic pair (+1 or -1)",
    "s_H": "sign of H sin(phi) in the right-wheel arm (+1 or -1)",
    "s_L": "sign of the D/2 term in Eq. (3) for wheel L (+1 or -1)",
    "caster": "caster moment of the lateral tyre force in torsion (0 or 1)",
    "k_lambda": "lateral force coefficient of Eq. (7) (> 0)",
    "sig_sqrt": "square-root reading of Eq. (12) (0 or 1)",
}
SWITCH_VALUES: dict[str, tuple[float, ...]] = {
    "c_sh": (0.0, 1.0), "g": (-1.0, 1.0), "s_H": (-1.0, 1.0), "s_L": (-1.0, 1.0),
    "caster": (0.0, 1.0), "sig_sqrt": (0.0, 1.0),
}

#: The three named variants of MODEL.md section 4.
VARIANTS: dict[str, dict[str, float]] = {
    "printed": {"c_sh": 0, "g": 1, "s_H": -1, "s_L": 1, "caster": 0, "k_lambda": 1.0, "sig_sqrt": 0},
    "paper": {"c_sh": 1, "g": -1, "s_H": 1, "s_L": -1, "caster": 0, "k_lambda": 0.3, "sig_sqrt": 0},
    "physical": {"c_sh": 1, "g": -1, "s_H": 1, "s_L": -1, "caster": 1, "k_lambda": 20.0 / 7.0, "sig_sqrt": 0},
}
DEFAULT_VARIANT = "paper"


@dataclass(frozen=True)
class Gear:
    """A validated gear description.

    Attributes
    ----------
    name : str
        Gear name (file stem for bundled gears).
    params : Mapping[str, float]
        Every key of :data:`SCHEMA` [SI units, see the schema].
    variant : str
        Default model variant.
    switches : Mapping[str, float]
        Switch overrides given in the file (on top of the variant).
    description : str
        Free text.
    source : str
        Path of the file it was read from, or ``"<dict>"``.
    text : str
        The exact file content (for provenance).
    bench : Mapping[str, float]
        The optional ``[bench]`` section (BENCH.md sections 2-3): q [m], z_m [m], noise_asd [m/s/sqrt(Hz)], fs [Hz].
    declared_envelope : Mapping[str, tuple[float, float]]
        The ``[envelope]`` ranges the file declares, by key of :data:`ENVELOPE_SCHEMA` (units there); the
        complete envelope, with the derived defaults, is :func:`envelope`.
    cache : dict
        Derived data memoised by the model (e.g. the nominal parameter row); not part of the identity.
    """

    name: str
    params: Mapping[str, float]
    variant: str = DEFAULT_VARIANT
    switches: Mapping[str, float] = field(default_factory=dict)
    description: str = ""
    source: str = "<dict>"
    text: str = ""
    bench: Mapping[str, float] = field(default_factory=dict)
    declared_envelope: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def sha256(self) -> str:
        """Hash of the file content [hex], the gear's identity in provenance records."""
        return hashlib.sha256(self.text.encode()).hexdigest()

    def switch_values(self, variant: str | None = None) -> dict[str, float]:
        """Switches of ``variant`` (default: the gear's) with the file's overrides applied."""
        name = variant or self.variant
        if name not in VARIANTS:
            raise GearFileError("variant", f"unknown variant {name!r}; expected one of {', '.join(VARIANTS)}")
        out = dict(VARIANTS[name])
        out.update(self.switches)
        return out

    def with_overrides(self, **values: float) -> Gear:
        """A copy with some keys or switches replaced (validated like the file).

        ``values`` maps gear-file keys or switches to new values [the key's SI unit, as in the file].
        """
        params = dict(self.params)
        switches = dict(self.switches)
        for key, value in values.items():
            if key in SCHEMA:
                params[key] = _check_value(key, value, self.source)
            elif key in SWITCHES:
                switches[key] = _check_switch(key, value, self.source)
            else:
                raise GearFileError(key, f"unknown key {key!r}; expected a gear-file key or switch ({known_keys()})")
        _check_cross(params, self.source)
        return Gear(self.name, params, self.variant, switches, self.description, self.source, self.text,
                    self.bench, self.declared_envelope)


def known_keys() -> str:
    """Comma-separated list of every overridable name."""
    return ", ".join([*SCHEMA, *SWITCHES])


def _check_value(key: str, value: Any, source: str, spec: Key | None = None) -> float:
    spec = spec or SCHEMA[key]
    where = f"{source}: [{spec.section}] {key}"
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise GearFileError(key, f"{where} = {value!r}: expected a number in {spec.unit} ({spec.meaning})")
    v = float(value)
    if not math.isfinite(v):
        raise GearFileError(key, f"{where} = {v}: expected a finite number in {spec.unit}")
    lo_ok = v >= spec.lo if spec.lo_inclusive else v > spec.lo
    if not lo_ok or not v < spec.hi:
        lo_b = "[" if spec.lo_inclusive else "("
        raise GearFileError(
            key, f"{where} = {v:g} is not physical: {spec.meaning} must lie in {lo_b}{spec.lo:g}, {spec.hi:g}) "
                 f"{spec.unit}" + (f"; expected {spec.scale_hint}" if spec.scale_hint else ""))
    if spec.scale is not None and v != 0.0 and not spec.scale[0] <= abs(v) <= spec.scale[1]:
        raise GearFileError(
            key, f"{where} = {v:g} is outside the plausible range {spec.scale[0]:g}..{spec.scale[1]:g} "
                 f"{spec.unit} for the {spec.meaning}: wrong unit? expected {spec.scale_hint}")
    return v


def _check_switch(key: str, value: Any, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise GearFileError(key, f"{source}: [switches] {key} = {value!r}: expected a number ({SWITCHES[key]})")
    v = float(value)
    allowed = SWITCH_VALUES.get(key)
    if allowed is not None and v not in allowed:
        raise GearFileError(key, f"{source}: [switches] {key} = {v:g}: expected one of "
                                 f"{', '.join(f'{a:g}' for a in allowed)} ({SWITCHES[key]})")
    if key == "k_lambda" and not (math.isfinite(v) and v > 0):
        raise GearFileError(key, f"{source}: [switches] k_lambda = {v:g}: expected a positive number")
    return v


def _check_cross(params: Mapping[str, float], source: str) -> None:
    if params["I_phi"] + params["m_low"] * params["H"] ** 2 + params["m_tube"] * params["L1"] ** 2 / 3 <= 0:
        raise GearFileError("I_phi", f"{source}: [inertia] I_phi = {params['I_phi']:g} kg m^2: the bending inertia "
                                     "I_phi + m_low H^2 + m_tube L1^2/3 must be > 0")
    if params["d2"] >= params["d1"]:
        raise GearFileError("d2", f"{source}: [strut] d2 = {params['d2']:g} m must be smaller than "
                                  f"d1 = {params['d1']:g} m (inner diameter of a hollow cylinder)")


def gear_from_dict(data: Mapping[str, Any], *, name: str | None = None, source: str = "<dict>",
                   text: str = "") -> Gear:
    """Validate a parsed gear file.

    Parameters
    ----------
    data : mapping
        The parsed TOML (sections of keys in SI units, see ``data/gears/paper-nlg.toml``).
    name : str, optional
        The gear's name; default the file's ``[meta] name``.
    source : str
        Where the data came from (a path), for messages.
    text : str
        The file's text, kept for its sha256 and for storage.

    Raises
    ------
    GearFileError
        Naming the first offending key and what is expected.
    """
    if not isinstance(data, Mapping):
        raise GearFileError("", f"{source}: expected a TOML table at the top level")
    sections = {s.section for s in SCHEMA.values()}
    extra = ("switches", "bench", "envelope")
    unknown_sections = set(data) - sections - {"gear", *extra}
    if unknown_sections:
        bad = sorted(unknown_sections)[0]
        if not isinstance(data[bad], Mapping):
            home = f"; it belongs in [{SCHEMA[bad].section}]" if bad in SCHEMA else ""
            raise GearFileError(bad, f"{source}: unknown key {bad!r} outside any section{home}")
        raise GearFileError(bad, f"{source}: unknown section [{bad}]; expected "
                                 f"{', '.join(['gear', *sorted(sections), *extra])}")
    for section in ("gear", *extra):
        if not isinstance(data.get(section, {}), Mapping):
            raise GearFileError(section, f"{source}: [{section}] must be a table")
    meta = data.get("gear", {})
    for key, value in meta.items():
        if key not in GEAR_META:
            raise GearFileError(key, f"{source}: unknown key {key!r} in [gear]; expected one of "
                                     f"{', '.join(GEAR_META)}")
        if not isinstance(value, str):
            raise GearFileError(key, f"{source}: [gear] {key} = {value!r}: expected text ({GEAR_META[key]})")
    params: dict[str, float] = {}
    for section in sorted(sections):
        table = data.get(section, {})
        if not isinstance(table, Mapping):
            raise GearFileError(section, f"{source}: [{section}] must be a table")
        for key in table:
            if key not in SCHEMA or SCHEMA[key].section != section:
                home = f" (it belongs in [{SCHEMA[key].section}])" if key in SCHEMA else ""
                raise GearFileError(key, f"{source}: unknown key {key!r} in [{section}]{home}")
    for key, spec in SCHEMA.items():
        table = data.get(spec.section, {})
        if key not in table and key in OPTIONAL:
            params[key] = OPTIONAL[key]
            continue
        if key not in table:
            raise GearFileError(key, f"{source}: missing key [{spec.section}] {key}: "
                                     f"{spec.meaning} in {spec.unit}")
        params[key] = _check_value(key, table[key], source)
    _check_cross(params, source)
    switches: dict[str, float] = {}
    for key, value in data.get("switches", {}).items():
        if key not in SWITCHES:
            raise GearFileError(key, f"{source}: unknown switch {key!r} in [switches]; "
                                     f"expected one of {', '.join(SWITCHES)}")
        switches[key] = _check_switch(key, value, source)
    bench: dict[str, float] = {}
    for key, value in data.get("bench", {}).items():
        if key not in BENCH_SCHEMA:
            raise GearFileError(key, f"{source}: unknown key {key!r} in [bench]; expected one of "
                                     f"{', '.join(BENCH_SCHEMA)}")
        bench[key] = _check_value(key, value, source, BENCH_SCHEMA[key])
    declared = _check_envelope(data.get("envelope", {}), params, source)
    variant = meta.get("variant", DEFAULT_VARIANT)
    if variant not in VARIANTS:
        raise GearFileError("variant", f"{source}: [gear] variant = {variant!r}: expected one of "
                                       f"{', '.join(VARIANTS)}")
    gear_name = name or str(meta.get("name") or Path(source).stem)
    return Gear(gear_name, params, variant, switches, str(meta.get("description", "")), source, text, bench,
                declared)


#: The nominal value(s) of the gear file that each envelope range must contain.
_NOMINAL_OF = {"strut_outer_length": ("L1",), "speed": ("speed",), "load": ("load",), "pressure": ("p_L", "p_R")}


def _check_envelope(table: Mapping[str, Any], params: Mapping[str, float],
                    source: str) -> dict[str, tuple[float, float]]:
    """The declared ``[envelope]`` ranges, validated: ``key = [lo, hi]`` with 0 <= lo < hi, in the key's unit,
    containing the file's own nominal value (``L1``, ``speed``, ``load``, ``p_L``/``p_R``)."""
    out: dict[str, tuple[float, float]] = {}
    for key, value in table.items():
        spec = ENVELOPE_SCHEMA.get(key)
        if key in RENAMED_ENVELOPE_KEYS and spec is None:
            new = RENAMED_ENVELOPE_KEYS[key]
            raise GearFileError(key, f"{source}: [envelope] {key} is now called {new} ({ENVELOPE_SCHEMA[new].meaning} "
                                     f"[{ENVELOPE_SCHEMA[new].unit}]); rename the key to {new}")
        if spec is None:
            raise GearFileError(key, f"{source}: unknown key {key!r} in [envelope]; expected one of "
                                     f"{', '.join(ENVELOPE_SCHEMA)}")
        where = f"{source}: [envelope] {key}"
        if not isinstance(value, list) or len(value) != 2:
            raise GearFileError(key, f"{where} = {value!r}: expected [lo, hi] in {spec.unit} ({spec.meaning})")
        lo, hi = (_check_value(key, v, source, spec) for v in value)
        if not lo < hi:
            raise GearFileError(key, f"{where} = [{lo:g}, {hi:g}] {spec.unit}: expected lo < hi")
        for nominal in _NOMINAL_OF[key]:
            v = params[nominal]
            if not (lo < v if lo == 0.0 else lo <= v) or v > hi:
                raise GearFileError(key, f"{where} = [{lo:g}, {hi:g}] {spec.unit} does not contain the file's own "
                                         f"{nominal} = {v:g} {spec.unit}")
        out[key] = (lo, hi)
    return out


def renamed_keys_read(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """A parsed gear file with the renamed ``[envelope]`` keys (:data:`RENAMED_ENVELOPE_KEYS`) under their name now,
    for reading a file stored before the rename (the gear registry's rows keep their exact text and hash); a new
    file with an old key is refused by :func:`gear_from_dict`. ``data`` itself is not changed."""
    table = data.get("envelope") if isinstance(data, Mapping) else None
    if not isinstance(table, Mapping) or not any(k in table for k in RENAMED_ENVELOPE_KEYS):
        return data
    renamed = {RENAMED_ENVELOPE_KEYS.get(k, k): v for k, v in table.items()}
    return {**data, "envelope": renamed}


def resolve_gear_path(name_or_path: str | Path) -> Path:
    """``name_or_path``, a bundled gear name (``paper-nlg``) or a path to a TOML file -> the file's path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or len(p.parts) > 1:
        if not p.is_file():
            raise GearFileError("gear", f"gear file {str(p)!r} not found")
        return p
    candidate = GEAR_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        names = ", ".join(sorted(x.stem for x in GEAR_DIR.glob("*.toml")))
        raise GearFileError("gear", f"unknown gear {str(name_or_path)!r}; bundled gears: {names} "
                                    "(or give a path to a .toml file)")
    return candidate


def load_gear(name_or_path: str | Path) -> Gear:
    """Load and validate a gear file by ``name_or_path``: a bundled name or a path to a TOML file."""
    path = resolve_gear_path(name_or_path)
    text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GearFileError("", f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise GearFileError("", f"{path}: not valid TOML for a gear file: arrays or tables nested too deeply") from None
    stem = path.stem if path.parent.resolve() == GEAR_DIR else None
    return gear_from_dict(data, name=stem, source=str(path), text=text)


def bundled_gears() -> list[str]:
    """Names of the gear files under ``data/gears``."""
    return sorted(p.stem for p in GEAR_DIR.glob("*.toml"))


# ---------------------------------------------------------------------------------------------
# Strut stiffness (Eqs. 19-20) and the geometry that follows the strut length.
# These accept floats (returning floats, for speed at single points) or array_likes (returning arrays).

def _num(x: Any) -> Any:
    return x if isinstance(x, float) else np.asarray(x, dtype=float)


def lateral_stiffness(strut_outer_length: Any, d1: Any, d2: Any, d3: Any, L2: Any, E: Any) -> np.ndarray:
    """Lateral bending stiffness of the strut, Eq. (19) of the paper.

    K_phi = 1 / [ L1^3 / (3 E pi (d1^4 - d2^4) / 64) + L2^3 / (3 E pi d3^4 / 64) ]

    Parameters
    ----------
    strut_outer_length : array_like
        Outer-cylinder length L1 [m].
    d1, d2 : array_like
        Outer and inner diameter of the outer cylinder [m].
    d3 : array_like
        Diameter of the inner cylinder [m].
    L2 : array_like
        Length of the inner cylinder [m].
    E : array_like
        Elastic modulus [Pa].

    Returns
    -------
    numpy.ndarray
        K_phi [N/m], used by the model directly as [N m/rad] (MODEL.md section 3).
    """
    L1, d1, d2, d3, L2, E = (_num(a) for a in (strut_outer_length, d1, d2, d3, L2, E))
    i_outer = np.pi * (d1**4 - d2**4) / 64.0
    i_inner = np.pi * d3**4 / 64.0
    return 1.0 / (L1**3 / (3.0 * E * i_outer) + L2**3 / (3.0 * E * i_inner))


def torsional_stiffness(strut_outer_length: Any, d1: Any, d2: Any, d4: Any, L3: Any, G: Any) -> np.ndarray:
    """Torsional stiffness of the strut, Eq. (20) of the paper.

    K_theta = 1 / [ L1 / (G pi (d1^4 - d2^4) / 32) + L3 / (G pi d4^4 / 32) ]

    Parameters
    ----------
    strut_outer_length : array_like
        Outer-cylinder length L1 [m].
    d1, d2 : array_like
        Outer and inner diameter of the outer cylinder [m].
    d4 : array_like
        Equivalent diameter of the wheel rod [m].
    L3 : array_like
        Equivalent length of the wheel rod [m].
    G : array_like
        Shear modulus [Pa].

    Returns
    -------
    numpy.ndarray
        K_theta [N m/rad].
    """
    L1, d1, d2, d4, L3, G = (_num(a) for a in (strut_outer_length, d1, d2, d4, L3, G))
    j_outer = np.pi * (d1**4 - d2**4) / 32.0
    j_rod = np.pi * d4**4 / 32.0
    return 1.0 / (L1 / (G * j_outer) + L3 / (G * j_rod))


def contact_height(H: Any, dH_dL1: Any, L1_nominal: Any, strut_outer_length: Any) -> np.ndarray:
    """Attachment-to-contact height H(L1) = H + dH_dL1 (L1 - L1_nominal) [m] (BENCH.md section 1.2).

    With ``dH_dL1 = 0`` (the paper's assumption 3) H does not depend on the strut length.

    Parameters
    ----------
    H : array_like
        Height at the nominal outer-cylinder length [m].
    dH_dL1 : array_like
        Change of H per change of L1 [-].
    L1_nominal, strut_outer_length : array_like
        Nominal and actual outer-cylinder length [m].
    """
    return _num(H) + _num(dH_dL1) * (_num(strut_outer_length) - _num(L1_nominal))


def bending_inertia(I_phi: Any, m_low: Any, m_tube: Any, H: Any, strut_outer_length: Any) -> np.ndarray:
    """Lateral-bending inertia about the attachment, I_phi + m_low H^2 + m_tube L1^2/3 [kg m^2].

    (BENCH.md section 1.2; with m_low = m_tube = 0 it is the fixed I_phi of the paper's Table 1.)

    Parameters
    ----------
    I_phi : array_like
        Fixed part [kg m^2].
    m_low : array_like
        Mass lumped at the contact height [kg].
    m_tube : array_like
        Outer-cylinder mass, a uniform bar from the attachment [kg].
    H : array_like
        Contact height [m].
    strut_outer_length : array_like
        L1 [m].
    """
    H, L1 = _num(H), _num(strut_outer_length)
    return _num(I_phi) + _num(m_low) * H**2 + _num(m_tube) * L1**2 / 3.0


def strut_stiffness(gear: Gear, strut_outer_length: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """(K_phi [N/m], K_theta [N m/rad]) of ``gear`` at outer-cylinder length(s) [m], Eqs. (19)-(20).

    ``strut_outer_length`` [m] (scalar or array) defaults to the gear's nominal L1.
    """
    p = gear.params
    L1 = p["L1"] if strut_outer_length is None else strut_outer_length
    return (lateral_stiffness(L1, p["d1"], p["d2"], p["d3"], p["L2"], p["E"]),
            torsional_stiffness(L1, p["d1"], p["d2"], p["d4"], p["L3"], p["G"]))


# ---------------------------------------------------------------------------------------------
# Envelope: the range of conditions a gear description is valid for.

#: Default envelope of a gear file without ``[envelope]`` (rules in :func:`envelope`).
DEFAULT_STRUT_FRACTION = (0.5, 1.5)
DEFAULT_SPEED_FACTOR = 4.0
DEFAULT_LOAD_FACTOR = 4.0
DEFAULT_PRESSURE = (0.5, 1.5)


@dataclass(frozen=True)
class Range:
    """A valid range ``[lo, hi]`` of one condition quantity (a lower bound of 0 excludes 0).

    Attributes
    ----------
    key : str
        Envelope key (:data:`ENVELOPE_SCHEMA`).
    lo, hi : float
        Bounds [the key's unit].
    unit : str
        Unit of the bounds.
    declared : bool
        True when the gear file's ``[envelope]`` gives it, False for a derived default.
    rule : str
        Where it comes from: the gear file, or the rule that derived it.
    """

    key: str
    lo: float
    hi: float
    unit: str
    declared: bool
    rule: str

    def contains(self, value: float) -> bool:
        """Whether ``lo <= value <= hi`` (``0 < value`` when lo is 0); ``value`` [unit of the range]."""
        return (value > self.lo if self.lo == 0.0 else value >= self.lo) and value <= self.hi

    def text(self) -> str:
        """The range in words, e.g. ``0.11..0.17 m`` or ``(0, 280] N``."""
        unit = "" if self.unit == "-" else f" {self.unit}"
        return (f"(0, {self.hi:g}]" if self.lo == 0.0 else f"{self.lo:g}..{self.hi:g}") + unit

    def as_dict(self) -> dict[str, Any]:
        """JSON shape: ``{"lo", "hi", "unit", "declared", "rule"}``."""
        return {"lo": self.lo, "hi": self.hi, "unit": self.unit, "declared": self.declared, "rule": self.rule}


@dataclass(frozen=True)
class Envelope:
    """The complete envelope of a gear: one :class:`Range` per key of :data:`ENVELOPE_SCHEMA`."""

    gear: str
    ranges: Mapping[str, Range]

    def __getitem__(self, key: str) -> Range:
        return self.ranges[key]

    def text(self) -> str:
        """All ranges in words: ``strut_outer_length 0.11..0.17 m, speed 5..20 m/s, ...``."""
        return ", ".join(f"{k} {r.text()}" for k, r in self.ranges.items())

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """JSON shape: ``{key: Range.as_dict()}``."""
        return {k: r.as_dict() for k, r in self.ranges.items()}


@dataclass(frozen=True)
class Violation:
    """A condition quantity outside the gear's envelope (or outside the tyre model's domain).

    Attributes
    ----------
    field : str
        The condition field at fault (``strut_outer_length``, ``speed``, ``load``, ``p_L``, ``p_R``).
    key : str
        The envelope key that bounds it (``strut_outer_length``, ``speed``, ``load``, ``pressure``).
    value : float
        The offending value (the extreme one of an array) [unit of the key].
    range : Range | None
        The envelope range; None for the tyre-domain check.
    message : str
        What is wrong, with the envelope.
    """

    field: str
    key: str
    value: float
    range: Range | None
    message: str

    def as_dict(self) -> dict[str, Any]:
        """JSON shape."""
        return {"field": self.field, "key": self.key, "value": self.value, "message": self.message,
                "envelope": self.range.as_dict() if self.range is not None else None}


def envelope(gear: Gear) -> Envelope:
    """The envelope of ``gear``: the declared ``[envelope]`` ranges, completed by defaults.

    Default rules, for a key the gear file does not declare (nominal values are the file's own):

    - ``strut_outer_length`` [m]: 0.5 to 1.5 x the nominal L1, narrowed so that the contact height
      H(L1) = H + dH_dL1 (L1 - L1_nominal) (BENCH.md section 1.2) stays at least the wheel radius R: the
      strut cannot be shortened or extended past the point where the attachment would sit below the axle.
    - ``speed`` [m/s]: (0, 4 x the nominal speed] (the paper's gear: 50 m/s nominal, 0-200 m/s in Table 1).
    - ``pressure`` [-]: 0.5 to 1.5 x rated, widened to contain the file's p_L and p_R. The tyre laws of
      Eqs. (12)-(17) are fits about the rated pressure; their coefficients stay positive for 0.03 < p < 1.89.
    - ``load`` [N]: (0, 4 x the nominal load], capped at the total load 2 F_zi at which the relaxation length
      of Eq. (12), (2.8 - 0.8 p)(1 - 2.25 F_zi / (k_vi R)) w, vanishes at rated pressure
      (k_vi = (0.813 - 0.024) k_v, Eq. 14), and never below the nominal load.

    A default's upper bound is at most the quantity's physical bound (:data:`calibration.quantities.BOUNDS`; the
    rule says so where it applies), so that the envelope lies within the model's domain.

    Returns
    -------
    Envelope
        Each range says whether the file declared it and, if not, the rule.
    """
    cached = gear.cache.get("envelope")
    if cached is not None:
        return cached
    p = gear.params
    units = {k: s.unit for k, s in ENVELOPE_SCHEMA.items()}
    ranges: dict[str, Range] = {}

    def put(key: str, lo: float, hi: float, rule: str) -> None:
        if key in gear.declared_envelope:
            dlo, dhi = gear.declared_envelope[key]
            ranges[key] = Range(key, dlo, dhi, units[key], True, "declared in the gear file's [envelope]")
        else:
            top = BOUNDS[key].hi  # an envelope key is the quantity's public name
            if hi > top:
                hi, rule = max(top, lo), f"{rule}, at most the physical bound {top:g} {units[key]}"
            ranges[key] = Range(key, float(lo), float(hi), units[key], False, rule)

    L1n = p["L1"]
    lo, hi = DEFAULT_STRUT_FRACTION[0] * L1n, DEFAULT_STRUT_FRACTION[1] * L1n
    slope = p["dH_dL1"]
    if slope > 0:
        lo = max(lo, L1n + (p["R"] - p["H"]) / slope)
    elif slope < 0:
        hi = min(hi, L1n + (p["R"] - p["H"]) / slope)
    put("strut_outer_length", lo, max(hi, lo),
        f"default: {DEFAULT_STRUT_FRACTION[0]:g}..{DEFAULT_STRUT_FRACTION[1]:g} x the nominal L1 = {L1n:g} m, with "
        f"the contact height H(L1) >= R = {p['R']:g} m")
    put("speed", 0.0, DEFAULT_SPEED_FACTOR * p["speed"],
        f"default: (0, {DEFAULT_SPEED_FACTOR:g} x the nominal speed {p['speed']:g} m/s]")
    put("pressure", min(DEFAULT_PRESSURE[0], p["p_L"], p["p_R"]), max(DEFAULT_PRESSURE[1], p["p_L"], p["p_R"]),
        f"default: {DEFAULT_PRESSURE[0]:g}..{DEFAULT_PRESSURE[1]:g} x rated (the fitted tyre laws, Eqs. 12-17)")
    k_v_rated = (0.813 - 0.024) * p["k_v"]
    f_sigma = 2.0 * k_v_rated * p["R"] / 2.25
    put("load", 0.0, max(min(DEFAULT_LOAD_FACTOR * p["load"], f_sigma), p["load"]),
        f"default: (0, {DEFAULT_LOAD_FACTOR:g} x the nominal load {p['load']:g} N], at most {f_sigma:.4g} N "
        "where the relaxation length of Eq. (12) vanishes at rated pressure")
    out = Envelope(gear.name, {k: ranges[k] for k in ENVELOPE_SCHEMA})
    gear.cache["envelope"] = out
    return out


def _condition_value(condition: Any, name: str) -> Any:
    if isinstance(condition, Mapping):
        return condition.get(name)
    return getattr(condition, name, None)


def check_condition(gear: Gear, condition: Any) -> list[Violation]:
    """The violations of ``gear``'s :func:`envelope` by a condition; an empty list when it lies inside.

    Parameters
    ----------
    gear : Gear
        The gear.
    condition : Mapping or object
        ``strut_outer_length`` [m], ``speed`` [m/s], ``load`` [N], ``p_L``, ``p_R`` [-] as keys or attributes
        (e.g. a :class:`calibration.predict.Condition`); None or absent means the gear's nominal value (inside
        by construction). Values may be arrays (a map's axis): the extreme values are checked.

    Returns
    -------
    list[Violation]
        One per offending field, with a message that gives the envelope; and one ``load`` violation when the
        tyre relaxation length of Eq. (12) is not positive at the condition's load and pressures (the model's
        tyre domain, whatever the envelope).
    """
    env = envelope(gear)
    out: list[Violation] = []
    values: dict[str, float] = {}
    for name, key in CONDITION_ENVELOPE.items():
        raw = _condition_value(condition, name)
        if raw is None:
            values[name] = gear.params[{"strut_outer_length": "L1"}.get(name, name)]
            continue
        a = np.asarray(raw, dtype=float)
        if a.size == 0:
            continue
        rng = env[key]
        lo_v, hi_v = float(np.nanmin(a)), float(np.nanmax(a))
        values[name] = hi_v if name in ("load",) else lo_v
        for v in dict.fromkeys((lo_v, hi_v)):
            if not rng.contains(v) or not math.isfinite(v):
                out.append(Violation(name, key, v, rng, f"{name} = {v:g} {rng.unit} is outside the envelope of gear "
                                     f"{gear.name!r}: {key} {rng.text()} ({rng.rule})"))
                break
    if not any(v.key in ("load", "pressure") for v in out):
        tyre = _tyre_violation(gear, values)
        if tyre is not None:
            out.append(replace(tyre, message=f"{tyre.message}. Envelope of gear {gear.name!r}: {env.text()}"))
    return out


def _tyre_violation(gear: Gear, values: Mapping[str, float]) -> Violation | None:
    """The ``load`` violation of the tyre law at ``values`` (``load`` [N], ``p_L``, ``p_R`` [-]), or None: the
    relaxation length of Eq. (12) is positive only for F_zi < k_vi R / 2.25."""
    p = gear.params
    for side in ("p_L", "p_R"):
        k_vi = (0.813 * values[side] - 0.024) * p["k_v"]
        f_zi = values["load"] / 2.0
        if k_vi <= 0 or 2.25 * f_zi / (k_vi * p["R"]) >= 1.0:
            return Violation("load", "load", values["load"], None,
                             f"load = {values['load']:g} N with {side} = {values[side]:g}: the tyre relaxation length "
                             "of Eq. (12) is not positive (F_zi >= k_vi R / 2.25); the model's tyre laws do not apply")
    return None


#: Condition field -> the gear-file key that holds its nominal value.
CONDITION_KEY: dict[str, str] = {"strut_outer_length": "L1", "speed": "speed", "load": "load", "p_L": "p_L",
                                 "p_R": "p_R"}


def physical_range(field_name: str) -> Range:
    """The physical bounds of a condition field, whatever the envelope: its row of the one bounds table,
    :data:`calibration.quantities.BOUNDS` (the gear file's nominal value obeys the same bounds).

    Parameters
    ----------
    field_name : str
        ``strut_outer_length``, ``speed``, ``load``, ``p_L`` or ``p_R``.

    Returns
    -------
    Range
        ``[lo, hi]``, inclusive [the quantity's unit], keyed by the envelope key that bounds the field.
    """
    bounds = BOUNDS[field_name]
    return Range(CONDITION_ENVELOPE[field_name], bounds.lo, bounds.hi, QUANTITIES[field_name].unit, False,
                 f"physical bounds of {field_name}")


def check_domain(gear: Gear, condition: Any) -> list[Violation]:
    """The violations of the model's physical domain by a condition, which no extrapolation may leave: each
    quantity within :func:`physical_range`, and a positive tyre relaxation length (Eq. 12) at the highest load and
    the lowest pressures.

    Parameters
    ----------
    gear : Gear
        The gear.
    condition : Mapping or object
        As for :func:`check_condition` (None or absent: the gear's nominal value; arrays: the extreme values).

    Returns
    -------
    list[Violation]
        One per offending field (``range`` the physical range; None for the tyre law); empty inside the domain.
    """
    out: list[Violation] = []
    values: dict[str, float] = {}
    for name, key in CONDITION_KEY.items():
        raw = _condition_value(condition, name)
        a = np.asarray(gear.params[key] if raw is None else raw, dtype=float)
        if a.size == 0:
            a = np.asarray(gear.params[key], dtype=float)
        rng = physical_range(name)
        lo_v, hi_v = float(np.min(a)), float(np.max(a))
        values[name] = hi_v if name == "load" else lo_v
        for v in dict.fromkeys((lo_v, hi_v)):
            if not math.isfinite(v) or not rng.contains(v):
                out.append(Violation(name, rng.key, v, rng, f"{name} = {v:g} {rng.unit} is outside the {rng.rule}: "
                                     f"{rng.text()}; no extrapolation goes that far"))
                break
    if not out:
        tyre = _tyre_violation(gear, values)
        if tyre is not None:
            out.append(replace(tyre, message=f"{tyre.message}; no extrapolation goes that far"))
    return out
