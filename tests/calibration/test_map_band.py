"""Boundaries along a map axis and their band under a calibration's spread."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.map_band import crossings_along_x


def test_crossings_of_a_linear_field_are_exact():
    """A least damping linear in x crosses zero where the line does, between nodes, with its direction."""
    x = np.linspace(0.0, 10.0, 11)
    c = np.array([2.35, 7.9, 4.0])                    # one boundary per row, one of them on a node
    z = -(x[None, :] - c[:, None]) * 0.01             # stable below c, unstable above
    out = crossings_along_x(x, z)
    for (pos, dirs), ci in zip(out, c, strict=True):
        assert pos == pytest.approx([ci], rel=1e-12)
        assert list(dirs) == [1]


def test_crossings_both_ways_and_gaps():
    """Stable -> unstable -> stable gives two boundaries of opposite direction; a NaN node hides its edges."""
    x = np.linspace(0.0, 1.0, 101)
    z = (x - 0.3) * (x - 0.7)                         # negative (unstable) between 0.3 and 0.7
    (pos, dirs), = crossings_along_x(x, z[None, :])
    assert pos == pytest.approx([0.3, 0.7], abs=1e-9)
    assert list(dirs) == [1, -1]
    z2 = z.copy()
    z2[30] = np.nan                                   # the node at the first boundary is unknown
    (pos2, _), = crossings_along_x(x, z2[None, :])
    assert pos2 == pytest.approx([0.7], abs=1e-9)
