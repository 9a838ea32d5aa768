"""``shimmylab predict`` checks the condition against the gear's envelope as the REST API does: outside it the
command refuses with the API's message (one line, exit code 2) unless ``--extrapolate``, and then the answer is
marked extrapolated and equals the API's."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from service.app import create_app
from service.cli import app
from service.conditions import OutsideEnvelopeError
from service.db import make_engine
from tests.service.cli.cli_support import run_main
from tests.service.jobs_support import fast_settings

#: Below the bench gear's tested strut lengths (envelope 0.11-0.17 m), at a speed inside its envelope.
OUTSIDE = {"strut_outer_length": 0.09, "speed": 12.0}


def _predict(url: str, *extra: str):
    return CliRunner().invoke(app, ["predict", "--gear", "bench-uav", "--strut-outer-length", "0.09", "--speed", "12",
                                    "--url", url, "--json", *extra])


def _rest(url: str, **params: object):
    engine = make_engine(url)
    try:
        with TestClient(create_app(fast_settings(url), engine=engine)) as client:
            return client.get("/api/v1/predictions", params={"gear": "bench-uav", **OUTSIDE, **params})
    finally:
        engine.dispose()


def test_predict_outside_the_envelope_is_refused_with_the_api_message(calibrated_url, capsys):
    rest = _rest(calibrated_url)
    assert rest.status_code == 422 and rest.json()["error"]["code"] == "outside_envelope", rest.text
    out = _predict(calibrated_url)
    assert isinstance(out.exception, OutsideEnvelopeError), (out.output, out.exception)
    assert out.exception.field == rest.json()["error"]["field"] == "strut_outer_length"
    # the same message, with the command line's way to ask for extrapolation
    assert str(out.exception) == rest.json()["error"]["message"].replace("extrapolate=true", "--extrapolate")
    assert "strut_outer_length = 0.09 m is outside the envelope of gear 'bench-uav'" in str(out.exception)
    code, err = run_main(["predict", "--gear", "bench-uav", "--strut-outer-length", "0.09", "--speed", "12",
                          "--url", calibrated_url], capsys)
    assert code == 2 and err.startswith("error: strut_outer_length = 0.09 m is outside") and \
        "--extrapolate" in err and "Traceback" not in err, err


def test_predict_with_extrapolate_answers_as_the_api(calibrated_url):
    out = _predict(calibrated_url, "--extrapolate")
    assert out.exit_code == 0, (out.output, out.exception)
    doc = json.loads(out.stdout)
    rest = _rest(calibrated_url, extrapolate="true")
    assert rest.status_code == 200, rest.text
    api = rest.json()
    assert doc["extrapolated"] is True and api["extrapolated"] is True
    assert doc["calibration_id"] == api["calibration_id"] and doc["stable"] == api["stable"]
    assert [c["speed"] for c in doc["critical_speeds"]] == pytest.approx([c["speed"] for c in api["critical_speeds"]],
                                                                         rel=1e-9)
    human = CliRunner().invoke(app, ["predict", "--gear", "bench-uav", "--strut-outer-length", "0.09", "--speed", "12",
                                     "--url", calibrated_url, "--extrapolate"])
    assert human.exit_code == 0 and "EXTRAPOLATED outside the gear's envelope" in human.stdout, human.output
