"""``docs/python.md`` and ``docs/lab-session.py`` run against a real server (uvicorn in a thread, SQLite, jobs
in-process): the page's ``python`` blocks in order in one namespace, the session's ``# %%`` cells as a script;
then their DataFrames are checked against the API's JSON (names, shapes, dtypes, the same numbers)."""

from __future__ import annotations

import re
import runpy

import numpy as np
import pytest

from service import tables_export as tx
from service.app import create_app
from service.auth import create_key
from service.db import make_engine
from service.migrate import upgrade
from tests.service.api_support import LiveServer
from tests.service.jobs_support import ROOT, fast_settings

PAGE = ROOT / "docs" / "python.md"
SESSION = ROOT / "docs" / "lab-session.py"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """An empty server (SQLite) and an uploader key."""
    url = f"sqlite:///{tmp_path_factory.mktemp('docs') / 'docs.db'}"
    upgrade(url)
    engine = make_engine(url)
    key = create_key(engine, role="uploader", name="docs").key
    with LiveServer(create_app(fast_settings(url), engine=engine)) as live:
        yield live.url, key
    engine.dispose()


@pytest.fixture
def env(server, monkeypatch, tmp_path):
    url, key = server
    monkeypatch.setenv("SHIMMYLAB_URL", url)
    monkeypatch.setenv("SHIMMYLAB_API_KEY", key)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    return url, key


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", PAGE.read_text(encoding="utf-8"), flags=re.S)


@pytest.mark.slow
def test_python_page_runs_against_a_server(env):
    import httpx

    url, key = env
    blocks = python_blocks()
    assert len(blocks) >= 8
    ns: dict = {"__name__": "docs_python"}
    for k, block in enumerate(blocks):
        try:
            exec(compile(block, f"{PAGE.name}[block {k + 1}]", "exec"), ns)
        except Exception as exc:
            raise AssertionError(f"block {k + 1} of {PAGE.name} failed:\n{block}") from exc
    headers = {"X-API-Key": key}
    # the runs frame: the API's JSON, column by column
    body = httpx.get(f"{url}/api/v1/runs", params={"gear": "bench-uav"}, headers=headers).json()
    runs = ns["runs"]
    assert list(runs.columns) == [c.name for c in tx.RUN_COLUMNS] and len(runs) == body["total"]
    assert runs["speed_m_s"].tolist() == [r["speed"] for r in body["items"]]
    assert runs["frequency_Hz"].tolist() == [r["features"]["frequency_hz"] for r in body["items"]]
    # the prediction grid: one row per condition, the JSON's numbers
    frame, cal = ns["frame"], ns["cal"]
    conds = [{"strut_outer_length": L, "speed": V} for L in (0.12, 0.15) for V in (8.0, 12.0)]
    items = httpx.post(f"{url}/api/v1/predictions", json={"gear": "bench-uav", "calibration": str(cal.id),
                                                          "conditions": conds}, headers=headers,
                       timeout=120).json()["items"]
    assert frame.shape == (4, len(tx.PREDICTION_COLUMNS))
    assert frame["frequency_Hz"].dtype == np.float64 and frame["stable"].dtype == bool
    assert frame["frequency_Hz"].tolist() == [i["predicted"]["frequency_hz"] for i in items]
    assert frame["frequency_std_Hz"].tolist() == [i["predicted"]["frequency_std"] for i in items]
    # the in-memory calibration recovered the synthetic truth's coefficients within 3 standard errors
    result = ns["result"]
    from calibration.synth import nominal_truth

    truth = nominal_truth(ns["gear"])
    for name, est in result.parameters.items():
        assert abs(est.value - getattr(truth, name)) < 3 * est.stderr, (name, est.value, getattr(truth, name))


@pytest.mark.slow
def test_lab_session_runs_against_a_server(env):
    import httpx

    url, key = env
    ns = runpy.run_path(str(SESSION), run_name="__main__")
    grid, cal = ns["grid"], ns["cal"]
    lengths = ns["LENGTHS"]
    assert list(grid.columns) == [c.name for c in tx.PREDICTION_COLUMNS] and grid.shape[0] == len(lengths)
    assert grid["strut_outer_length_m"].tolist() == [float(f"{L:.6g}") for L in lengths]
    items = httpx.post(f"{url}/api/v1/predictions", json={
        "gear": "bench-uav", "calibration": str(cal.id), "conditions": [
            {"strut_outer_length": float(L), "speed": ns["SPEED"]} for L in lengths]},
        headers={"X-API-Key": key}, timeout=120).json()["items"]
    for col, key_ in (("frequency_Hz", "frequency_hz"), ("amplitude_m_s", "amplitude"),
                      ("amplitude_std_m_s", "amplitude_std")):
        assert grid[col].tolist() == [i["predicted"][key_] for i in items], col
    assert grid["torsional_damping_ratio"].dtype == np.float64
    assert ns["FIGURE"].is_file() and ns["FIGURE"].stat().st_size > 5000
    channels = ns["channels"]
    assert set(channels["role"]) == {"lateral", "torsion"}


def test_public_api_resolves_and_imports_lazily():
    """Every public name of ``calibration`` is its module's object; ``import calibration`` loads no numba."""
    import importlib
    import subprocess
    import sys

    import calibration

    for name in calibration.__all__:
        assert getattr(calibration, name) is getattr(importlib.import_module(calibration._EXPORTS[name]), name)
    with pytest.raises(AttributeError):
        calibration.not_a_name  # noqa: B018
    out = subprocess.run([sys.executable, "-c", "import sys, calibration; print('numba' in sys.modules)"],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_readme_python_example_runs_and_says_what_it_prints(capsys):
    """The README's Python example (no server) runs, and its comments state what it prints."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1
    exec(compile(blocks[0], "README.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "False"
    assert out[1].startswith("torsional destabilising 1.34 m/s") and out[2].startswith("torsional stabilising 14.38")
    theta, stable = out[3].split()
    assert round(float(theta), 3) == 0.063 and stable == "True"
