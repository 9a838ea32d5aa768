"""The use cases of runs (:mod:`service.runs`) on SQLite: one filter for every listing (gear, L1 within a tolerance
or between bounds, speed bounds, a quality flag, the order and the page), the streamed export, the L1 values
measured per gear, the lookups of a run and a channel, and the spectrum titles composed once."""

from __future__ import annotations

import pytest

from service import runs
from service.db import session_scope
from service.errors import NotFoundError
from service.plots.spectrum import spectrum_title
from service.runs import ChannelNotFoundError, RunFilter, RunNotFoundError
from tests.service.db_support import bundled_sqlite, ingest_conditions
from tests.service.records import dataset, velocity, write_uff

#: (label, L1 [m], V [m/s]) of the stored runs, in id order.
CONDITIONS = [("A", 0.12, 5.0), ("B", 0.15, 5.0), ("C", 0.15, 10.0), ("D", 0.17, 8.0)]


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    _, engine = bundled_sqlite(tmp, "runs.db")
    ids = ingest_conditions(engine, write_uff(tmp / "run.uff", [dataset(velocity(4))]), CONDITIONS)
    yield engine, ids
    engine.dispose()


def _labels(engine, f: RunFilter) -> list[str]:
    with session_scope(engine) as session:
        return [r["label"] for r in runs.list_runs(session, f)["items"]]


def test_the_default_listing_is_every_run_by_id(stored):
    engine, ids = stored
    with session_scope(engine) as session:
        page = runs.list_runs(session, RunFilter())
    assert (page["total"], page["limit"], page["offset"]) == (4, 100, 0)
    assert [r["run_id"] for r in page["items"]] == sorted(ids.values())
    assert list(page) == ["total", "limit", "offset", "items"]


@pytest.mark.parametrize("f, expected", [
    (RunFilter(strut_outer_length=0.15), ["B", "C"]),
    (RunFilter(strut_outer_length=0.1502), ["B", "C"]),  # within the default 0.5 mm
    (RunFilter(strut_outer_length=0.151), []),
    (RunFilter(strut_outer_length=0.151, strut_outer_length_tol=0.002), ["B", "C"]),
    (RunFilter(strut_outer_length_min=0.13, strut_outer_length_max=0.16), ["B", "C"]),
    (RunFilter(strut_outer_length_min=0.15), ["B", "C", "D"]),  # bounds are inclusive
    (RunFilter(speed_min=6.0), ["C", "D"]),
    (RunFilter(speed_max=5.0, strut_outer_length_max=0.13), ["A"]),
    (RunFilter(gear="bench-uav"), ["A", "B", "C", "D"]),
    (RunFilter(gear="no-such-gear"), []),
])
def test_filters(stored, f, expected):
    engine, _ = stored
    assert _labels(engine, f) == expected


def test_sort_and_page(stored):
    engine, _ = stored
    assert _labels(engine, RunFilter(sort="strut_outer_length", descending=True)) == ["D", "C", "B", "A"]  # ties by id
    assert _labels(engine, RunFilter(sort="speed")) == ["A", "B", "D", "C"]
    assert _labels(engine, RunFilter(sort="label", descending=True, limit=2, offset=1)) == ["C", "B"]
    with session_scope(engine) as session:
        page = runs.list_runs(session, RunFilter(limit=3, offset=3))
    assert page["total"] == 4 and len(page["items"]) == 1
    with pytest.raises(ValueError, match="sort 'strut'"):
        RunFilter(sort="strut")


def test_the_flag_filter_splits_the_runs(stored):
    """``none`` and ``any`` partition the runs; a named flag keeps the runs whose current features have it."""
    engine, _ = stored
    with session_scope(engine) as session:
        every = runs.list_runs(session, RunFilter())["items"]
        clean = runs.list_runs(session, RunFilter(flag="none", sort="fd"))["items"]
        flagged = runs.list_runs(session, RunFilter(flag="any", sort="fd"))["items"]
        assert sorted(r["run_id"] for r in clean + flagged) == [r["run_id"] for r in every]
        assert all(not r["flags"] for r in clean) and all(r["flags"] for r in flagged)
        for name in {f for r in every for f in r["flags"]}:
            named = runs.list_runs(session, RunFilter(flag=name))["items"]
            assert [r["run_id"] for r in named] == [r["run_id"] for r in every if name in r["flags"]]


def test_a_run_with_two_features_rows_is_listed_once_by_its_current_row(tmp_path):
    """Features re-extracted with other analysis parameters add a row of the same algorithm version: the filter
    and the order read the newest row (the one the run's summary shows), and the run is listed, counted and
    paged once."""
    from service import tables

    _, engine = bundled_sqlite(tmp_path, "two.db")
    ids = ingest_conditions(engine, write_uff(tmp_path / "run.uff", [dataset(velocity(4))]), CONDITIONS[:3])
    with session_scope(engine) as session:
        old = session.execute(tables.Features.__table__.select().where(
            tables.Features.run_id == ids["B"])).mappings().one()
        row = {c: v for c, v in old.items() if c not in ("id", "created_at")}
        session.execute(tables.Features.__table__.insert().values(
            {**row, "params_sha256": "f" * 64, "flags": ["clipping"], "frequency_hz": 99.0}))
    with session_scope(engine) as session:
        flagged = runs.list_runs(session, RunFilter(flag="any", sort="fd", descending=True))
        clean = runs.list_runs(session, RunFilter(flag="none", sort="fd"))
        by_fd = runs.list_runs(session, RunFilter(sort="fd", descending=True, limit=2))
    assert [r["label"] for r in flagged["items"]] == ["B"] and flagged["total"] == 1
    assert flagged["items"][0]["flags"] == ["clipping"]
    assert sorted(r["label"] for r in clean["items"]) == ["A", "C"] and clean["total"] == 2
    assert by_fd["total"] == 3 and [r["label"] for r in by_fd["items"]][0] == "B"   # read at 99 Hz, once
    assert len({r["run_id"] for r in by_fd["items"]}) == 2
    engine.dispose()


def test_the_export_streams_the_same_runs_in_chunks(stored):
    engine, _ = stored
    f = RunFilter(speed_max=8.0, offset=1)
    with session_scope(engine) as session:
        listed = runs.list_runs(session, f)["items"]
    assert [r["label"] for r in runs.export_runs(engine, f, chunk=1)] == [r["label"] for r in listed] == ["B", "D"]
    assert [r["label"] for r in runs.export_runs(engine, f, limit=1)] == ["B"]
    assert [r["run_id"] for r in runs.export_runs(engine, RunFilter(), chunk=3)] == [
        r["run_id"] for r in runs.export_runs(engine, RunFilter(), chunk=100)]


def test_tested_lengths_per_gear(stored):
    engine, _ = stored
    with session_scope(engine) as session:
        assert runs.tested_lengths(session) == {"bench-uav": [0.12, 0.15, 0.17]}


def test_lookups_raise_domain_errors(stored):
    engine, ids = stored
    with session_scope(engine) as session:
        assert runs.run_detail(session, ids["B"])["label"] == "B"
        with pytest.raises(RunNotFoundError, match="run 999999 not found") as err:
            runs.run_detail(session, 999999)
        assert isinstance(err.value, LookupError) and err.value.field == "run_id"
        with pytest.raises(ChannelNotFoundError, match=r"has no channel 9 \(it has 1\)") as err:
            runs.channel_samples(session, ids["B"], 9)
        assert err.value.field == "number" and err.value.code == "not_found"
        assert isinstance(err.value, NotFoundError)
        samples = runs.channel_samples(session, ids["B"], 1)
        assert samples.stem == f"run-{ids['B']}-channel-1-samples" and samples.samples.size == 35_000


def test_spectrum_titles(stored):
    """The run's and the channel's picture titles, as the routes composed them by hand."""
    engine, ids = stored
    with session_scope(engine) as session:
        spec = runs.run_spectrum(session, ids["C"])
        run = spec.run
        assert spectrum_title(run) == {
            "gear": "bench-uav", "run": f"run {run.id} (C)",
            "condition": f"$L_1$ = 0.15 m, $V$ = 10 m/s, $F_z$ = {run.load:g} N, $p_L$/$p_R$ = {run.p_L:g}/"
                         f"{run.p_R:g}, velocity record at 1000 Hz, 35 s"}
        ch = runs.run_channel(run, 1)
        pos = "" if ch.position is None else f" at {ch.position:g} m"
        assert spectrum_title(run, ch) == {
            "gear": "bench-uav", "run": f"run {run.id} (C), channel 1: lateral{pos}",
            "condition": "$L_1$ = 0.15 m, $V$ = 10 m/s, record 1, velocity at 1000 Hz"}
        body = spec.body()
        assert body["run_id"] == run.id and body["strut_outer_length"] == 0.15 and body["speed"] == 10.0
        assert len(body["psd"]["frequency"]) == len(body["psd"]["psd"]) > 0
        assert spec.png().startswith(b"\x89PNG")
