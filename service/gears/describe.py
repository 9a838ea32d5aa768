"""Quantities derived from a gear file, without the database: the strut stiffness, contact height and bending
inertia over the envelope's L1 range, and the nominal modes (:func:`derived`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from calibration.gear import Gear, bending_inertia, contact_height, envelope, strut_stiffness

#: Strut lengths at which :func:`derived` tabulates the stiffness over the envelope's L1 range [-].
STIFFNESS_POINTS = 7


def derived(gear: Gear) -> dict[str, Any]:
    """Quantities derived from a gear file: strut stiffness over the envelope's L1 range, the nominal modes.

    - ``strut``: K_phi [N/m, used as N m/rad] and K_theta [N m/rad] by Eqs. (19)-(20), the contact height
      H(L1) [m] and the bending inertia I_phi(L1) [kg m^2] (BENCH.md section 1.2) at :data:`STIFFNESS_POINTS`
      strut lengths evenly spaced over the envelope's ``strut_outer_length`` range, and at the nominal L1.
    - ``nominal_modes``: eigenvalues [1/s] and shimmy modes (frequency [Hz], damping ratio [-], torsional
      fraction [-]) of the linearisation at straight rolling (MODEL.md section 7) at the gear's default
      condition (nominal L1, speed, load, pressures) and default variant.
    """
    from calibration.model import model_parameters
    from calibration.stability import modes

    p = gear.params
    env = envelope(gear)
    rng = env["strut_outer_length"]
    lengths = np.unique(np.append(np.linspace(rng.lo, rng.hi, STIFFNESS_POINTS), p["L1"]))
    k_phi, k_theta = strut_stiffness(gear, lengths)
    H = contact_height(p["H"], p["dH_dL1"], p["L1"], lengths)
    I_phi = bending_inertia(p["I_phi"], p["m_low"], p["m_tube"], H, lengths)
    condition = {"strut_outer_length": p["L1"], "speed": p["speed"], "load": p["load"], "p_L": p["p_L"],
                 "p_R": p["p_R"]}
    point = modes(model_parameters(gear)).point()
    return {
        "strut": [{"strut_outer_length": float(L), "K_phi": float(kp), "K_theta": float(kt), "H": float(h),
                   "I_phi": float(i), "nominal": bool(L == p["L1"])}
                  for L, kp, kt, h, i in zip(lengths, k_phi, k_theta, H, I_phi, strict=True)],
        "nominal_condition": condition,
        "variant": gear.variant,
        "nominal_modes": point,
    }

