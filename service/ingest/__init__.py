"""Bench-record ingestion: readers (UFF 58/58b, CSV/TXT), validation, and the atomic, idempotent pipeline.

Public API::

    ingest(engine_or_session, path, metadata) -> IngestResult      # one run, one transaction
    ingest_manifest(engine_or_session, directory) -> [ManifestOutcome]
    read_record(path, record=..., node=..., direction=..., fs=..., unit=...) -> Record
    list_records(path) -> [RecordInfo]
    RunMetadata(gear=..., strut_outer_length=..., speed=..., ...)

Errors are :class:`IngestError` subclasses with ``kind`` (``too_large``, ``unsupported_format``,
``invalid_content``, ``invalid_metadata``) and a specific ``code``; the REST API maps the kinds to HTTP
statuses (:mod:`service.api.errors`).

Modules, by responsibility:

- :mod:`~service.ingest.errors`: the typed errors (kind, code, field);
- :mod:`~service.ingest.units`: unit labels -> quantity and SI factor;
- :mod:`~service.ingest.record`: the :class:`Record` every reader returns, format detection, sampling rate;
- :mod:`~service.ingest.uff_listing`: what a UFF dataset 58 header says (code tables, signal kind), the record
  listing and the selection of one record;
- :mod:`~service.ingest.uff`: UFF 58/58b files (pyuff): their records listed, one record read;
- :mod:`~service.ingest.text`: CSV/TXT records;
- :mod:`~service.ingest.readers`: :func:`read_record`, the dispatcher over the two readers;
- :mod:`~service.ingest.validate`: file and sample checks; :mod:`~service.ingest.metadata`: the run metadata;
- :mod:`~service.ingest.preparation`: a file and its metadata checked, read and hashed (no database);
- :mod:`~service.ingest.persistence`: the atomic, idempotent write of a prepared run (:func:`ingest`);
- :mod:`~service.ingest.manifest`: bench-data directories (``manifest.json``) ingested run by run;
- :mod:`~service.ingest.queries`: stored runs read back (run, samples, features, summary).
"""

from service.ingest.errors import (
    FileTooLargeError,
    IngestError,
    InvalidContentError,
    InvalidMetadataError,
    RecordSelectionError,
    UnsupportedFormatError,
)
from service.ingest.manifest import ManifestOutcome, ingest_manifest, read_manifest
from service.ingest.metadata import ResolvedMetadata, RunMetadata, validate_metadata
from service.ingest.persistence import IngestResult, ingest
from service.ingest.preparation import IDENTITY_FIELDS, prepare
from service.ingest.queries import list_runs, load_run, load_samples, run_summary
from service.ingest.readers import read_record
from service.ingest.record import Record
from service.ingest.uff import RecordInfo, list_records
from service.ingest.units import parse_unit

__all__ = [
    "IDENTITY_FIELDS", "FileTooLargeError", "IngestError", "IngestResult", "InvalidContentError",
    "InvalidMetadataError", "ManifestOutcome", "Record", "RecordInfo", "RecordSelectionError", "ResolvedMetadata",
    "RunMetadata", "UnsupportedFormatError", "ingest", "ingest_manifest", "list_records", "list_runs", "load_run",
    "load_samples", "parse_unit", "prepare", "read_manifest", "read_record", "run_summary", "validate_metadata",
]
