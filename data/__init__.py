"""Bundled data of shimmylab, installed as the resource package ``shimmylab_data`` (pyproject.toml maps this
directory to it): the gear files ``gears/*.toml`` and the synthetic bench dataset ``bench/`` (its README).

Read them through :mod:`importlib.resources`, e.g. ``importlib.resources.files("shimmylab_data") / "gears"``
(see :data:`calibration.gear.GEAR_DIR`, :data:`service.bootstrap.BENCH_DIR`), never by a path relative
to the source tree: in a wheel install there is no source tree.
"""
