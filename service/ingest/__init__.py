"""Bench-record ingestion: readers (UFF 58/58b, CSV/TXT), validation, and the atomic, idempotent pipeline.

Public API::

    ingest(engine_or_session, path, metadata) -> IngestResult      # one run, one transaction
    ingest_manifest(engine_or_session, directory) -> [ManifestOutcome]
    read_record(path, record=..., node=..., direction=..., fs=..., unit=...) -> Record
    list_records(path) -> [RecordInfo]
    RunMetadata(gear=..., strut_outer_length=..., speed=..., ...)

Errors are :class:`IngestError` subclasses with ``kind`` (``too_large``, ``unsupported_format``,
``invalid_content``, ``invalid_metadata``: HTTP 413/415/422/422) and a specific ``code``.
"""

from service.ingest.errors import (
    FileTooLargeError,
    IngestError,
    InvalidContentError,
    InvalidMetadataError,
    RecordSelectionError,
    UnsupportedFormatError,
)
from service.ingest.pipeline import (
    IDENTITY_FIELDS,
    IngestResult,
    ManifestOutcome,
    ingest,
    ingest_manifest,
    list_runs,
    load_run,
    load_samples,
    prepare,
    read_manifest,
    run_summary,
)
from service.ingest.readers import Record, RecordInfo, list_records, parse_unit, read_record
from service.ingest.validate import ResolvedMetadata, RunMetadata, validate_metadata

__all__ = [
    "IDENTITY_FIELDS", "FileTooLargeError", "IngestError", "IngestResult", "InvalidContentError",
    "InvalidMetadataError", "ManifestOutcome", "Record", "RecordInfo", "RecordSelectionError", "ResolvedMetadata",
    "RunMetadata", "UnsupportedFormatError", "ingest", "ingest_manifest", "list_records", "list_runs", "load_run",
    "load_samples", "parse_unit", "prepare", "read_manifest", "read_record", "run_summary", "validate_metadata",
]
