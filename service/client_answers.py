"""The answers of the typed client (:mod:`service.client`) with their tables: the API's own pydantic response
models (:mod:`service.api`), subclassed only to add ``to_frame()``, and the map and limit-cycle documents.

``to_frame()`` builds a pandas DataFrame of the columns of :mod:`service.tables_export`, the same as the exports
``format=csv`` (units in the names: ``speed_m_s``).
"""

from __future__ import annotations

from typing import Any

from service import tables_export as tx
from service.api.calibrations import CalibrationDetail
from service.api.predictions import PredictionBatchOut, PredictionOut
from service.api.runs import RunOut, RunPage, UploadOut


class Runs(RunPage):
    """Runs (``GET /runs``, every page) with their table."""

    def to_frame(self, per: str = "run") -> Any:
        """One row per run (``per="run"``: condition, record, primary-channel features) or per channel
        (``per="channel"``), the columns of ``GET /runs?format=csv&per=...``."""
        docs = [r.model_dump(mode="json") for r in self.items]
        return runs_frame(docs, per)


class Run(RunOut):
    """One run with its table."""

    def to_frame(self, per: str = "channel") -> Any:
        """The run's channels, one row each (``per="run"``: the run as one row)."""
        return runs_frame([self.model_dump(mode="json")], per)


class Upload(UploadOut):
    """The run an upload stored (``created`` false: the same bytes and metadata were stored before)."""

    def to_frame(self, per: str = "channel") -> Any:
        """The run's channels, one row each (``per="run"``: the run as one row)."""
        return runs_frame([self.model_dump(mode="json")], per)


def runs_frame(docs: list[dict[str, Any]], per: str) -> Any:
    """The DataFrame of runs (``RunOut`` JSON documents): one row per run (``per="run"``) or per channel."""
    if per == "run":
        return tx.frame(tx.RUN_COLUMNS, tx.run_rows(docs))
    if per == "channel":
        return tx.frame(tx.CHANNEL_COLUMNS, tx.channel_rows(docs))
    raise ValueError(f"per = {per!r}: expected 'run' or 'channel'")


#: The tables of a calibration (those of the export ``table=``).
CALIBRATION_TABLES = tx.CALIBRATION_TABLES


class Calibration(CalibrationDetail):
    """A calibration (``GET /calibrations/{id}``) with its tables."""

    def to_frame(self, table: str = "coefficients") -> Any:
        """``coefficients`` (fitted value ± stderr, and the fixed ones, with their unit), ``covariance`` (every
        pair of fitted ones: correlation and covariance) or ``residuals`` (normalised, per run, channel and
        feature): the columns of ``GET /calibrations/{id}?format=csv&table=...``."""
        if table not in CALIBRATION_TABLES:
            raise ValueError(f"table = {table!r}: expected one of {', '.join(CALIBRATION_TABLES)}")
        cols, rows = CALIBRATION_TABLES[table]
        return tx.frame(cols, rows(self.model_dump(mode="json")))


class Prediction(PredictionOut):
    """A prediction at one condition, with its table (one row)."""

    def to_frame(self) -> Any:
        """One row: the columns of ``POST /predictions?format=csv``."""
        return tx.frame(tx.PREDICTION_COLUMNS, [self.model_dump(mode="json")])


class Predictions(PredictionBatchOut):
    """Predictions at several conditions, in order, with their table."""

    def to_frame(self) -> Any:
        """One row per prediction: the columns of ``POST /predictions?format=csv``."""
        return tx.frame(tx.PREDICTION_COLUMNS, [p.model_dump(mode="json") for p in self.items])


class StabilityMap:
    """A stability map (``GET /stability-map`` JSON, kept as the document in :attr:`data`) with its long table."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_frame(self) -> Any:
        """One row per grid node: the two axes (named with their units), the class and the least damping, the
        columns of ``GET /stability-map?format=csv``."""
        return tx.frame(tx.map_columns(self.data), tx.map_rows(self.data))


class LimitCycles:
    """Limit-cycle branches (``GET /limit-cycles`` JSON, kept as the document in :attr:`data`) with their long
    table."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_frame(self) -> Any:
        """One row per orbit: branch, mode, speed [m/s], period [s], frequency [Hz], the amplitudes of theta and
        phi [rad] and of the vibrometer velocity [m/s], stable."""
        return tx.frame(tx.cycle_columns(self.data), tx.cycle_rows(self.data))
