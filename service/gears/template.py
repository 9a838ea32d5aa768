"""A commented gear file made from an existing gear (:func:`template`): every key with its unit and meaning, the
envelope, the switches and the bench, under a new name."""

from __future__ import annotations

import json
from typing import Any

from calibration.gear import BENCH_SCHEMA, ENVELOPE_SCHEMA, OPTIONAL, SCHEMA, SWITCHES, Gear, envelope
from service.gears.validation import check_name


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    v = float(value)
    text = f"{v:.12g}"
    return text if float(text) == v else repr(v)


def template(gear: Gear, name: str = "my-gear") -> str:
    """A commented gear file with ``gear``'s values under a new ``name``: every key with its unit and meaning,
    the envelope (declared, or the derived default commented out with its rule), switches and bench.

    The output validates to the same parameters as ``gear`` (:func:`calibration.gear.gear_from_dict`).
    """
    check_name(name)
    w = max(len(k) for k in [*SCHEMA, *BENCH_SCHEMA, *SWITCHES, *ENVELOPE_SCHEMA]) + 3

    def line(key: str, value: Any, comment: str, commented: bool = False) -> str:
        text = f"{key} = {_toml_value(value)}"
        return f"{'# ' if commented else ''}{text:<{w + 14}} # {comment}"

    out = [
        f"# {name}.toml -- a gear file for shimmylab, made by `shimmylab gears new --from {gear.name}`.",
        f"# The values are those of {gear.name}: replace them with your gear's. SI units throughout (m, kg, s, N, Pa,",
        "# rad).",
        "# Every key is required unless marked optional. Keys are unique across sections. Register the file with",
        "# `shimmylab gears add FILE` or `curl -X POST --data-binary @FILE -H 'Content-Type: application/toml' "
        ".../api/v1/gears`.",
        "",
        "[gear]",
        line("name", name, "gear name: letters, digits, _ . -"),
        line("description", f"(describe your gear; made from {gear.name})", "free text"),
        line("variant", gear.variant, "default model variant: paper | printed | physical (MODEL.md section 4)"),
    ]
    section = None
    for key, spec in SCHEMA.items():
        if spec.section != section:
            section = spec.section
            out += ["", f"[{section}]"]
        optional = f"optional, default {OPTIONAL[key]:g}; " if key in OPTIONAL else ""
        hint = f"; expected {spec.scale_hint}" if spec.scale_hint and spec.scale_hint != spec.unit else ""
        out.append(line(key, gear.params[key], f"{spec.unit}, {optional}{spec.meaning}{hint}"))
    env = envelope(gear)
    out += ["", "[envelope]                   # optional: valid range [lo, hi] of the conditions; a key left out "
                "gets the derived default"]
    for key, spec in ENVELOPE_SCHEMA.items():
        r = env[key]
        rule = f"as declared by {gear.name}" if r.declared else r.rule
        out.append(line(key, [r.lo, r.hi], f"{spec.unit}, {spec.meaning}; {rule}", commented=not r.declared))
    out += ["", "[switches]                   # optional: overrides of the variant's switches (MODEL.md section 4)"]
    for key, meaning in SWITCHES.items():
        value = gear.switches.get(key, gear.switch_values()[key])
        out.append(line(key, value, meaning, commented=key not in gear.switches))
    if gear.bench:
        out += ["", "[bench]                      # optional: the flywheel bench (BENCH.md sections 2-3)"]
        for key, spec in BENCH_SCHEMA.items():
            if key in gear.bench:
                out.append(line(key, gear.bench[key], f"{spec.unit}, {spec.meaning}"))
    return "\n".join(out) + "\n"
