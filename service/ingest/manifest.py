"""Bench-data directories: ``manifest.json`` (the gear and one entry per run) read into run metadata, and
every run of it ingested (one transaction per run)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from service.ingest.errors import IngestError, InvalidContentError
from service.ingest.metadata import RunMetadata
from service.ingest.persistence import IngestResult, ingest
from service.ingest.preparation import file_sha256
from service.settings import Settings


@dataclass(frozen=True)
class ManifestOutcome:
    """One manifest entry's result: ``result`` or ``error``."""

    label: str
    file: str
    result: IngestResult | None = None
    error: IngestError | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        out: dict[str, Any] = {"label": self.label, "file": self.file}
        if self.result is not None:
            out.update(self.result.to_dict())
        if self.error is not None:
            out["error"] = self.error.to_dict()
        return out


MANIFEST_NAME = "manifest.json"
_MANIFEST_RUN_KEYS = {"strut_outer_length", "speed", "load", "p_L", "p_R", "z_m", "node", "direction", "unit",
                      "quantity", "rim_radius", "mains_frequency"}


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The parsed ``manifest.json`` of a bench-data directory.

    Raises
    ------
    InvalidContentError
        Missing or malformed manifest (``code="manifest"``).
    """
    path = Path(directory) / MANIFEST_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InvalidContentError(f"{path}: no manifest.json in {directory}", code="manifest") from None
    except json.JSONDecodeError as exc:
        raise InvalidContentError(f"{path}: not valid JSON: {exc}", code="manifest") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list) or "gear" not in data:
        raise InvalidContentError(f"{path}: expected an object with 'gear' and a list 'runs'", code="manifest")
    return data


def manifest_entries(directory: str | Path) -> list[tuple[Path, RunMetadata, str | None, dict[str, Any]]]:
    """(file, metadata, expected sha256 or None, raw entry) of every run of a manifest."""
    root = Path(directory)
    manifest = read_manifest(root)
    out = []
    for i, entry in enumerate(manifest["runs"]):
        if not isinstance(entry, dict) or "file" not in entry:
            raise InvalidContentError(f"{root / MANIFEST_NAME}: run {i + 1} has no 'file'", code="manifest")
        label = str(entry.get("id") or Path(entry["file"]).stem)
        notes = None
        if manifest.get("synthetic"):
            seed = entry.get("seed")
            notes = (f"synthetic bench run {label} from {root.name}/{MANIFEST_NAME}"
                     + (f" (seed {seed})" if seed is not None else ""))
        fields = {k: entry[k] for k in _MANIFEST_RUN_KEYS if entry.get(k) is not None}
        channels = _manifest_channels(root / entry["file"], entry.get("channels"))
        meta = RunMetadata(gear=str(manifest["gear"]), sampling_rate=entry.get("fs"), label=label, notes=notes,
                           operator=entry.get("operator"), channels=channels, **fields)
        out.append((root / entry["file"], meta, entry.get("sha256"), entry))
    return out


def _manifest_channels(path: Path, channels: Any) -> list[dict[str, Any]] | None:
    """A manifest entry's ``channels`` (role, position, node, direction per dataset 58) as the channel mapping.

    The entries name each record by UFF node and direction and are matched to the record listing by them (their
    ``record`` is the listing's number, datasets 58 only, in manifests written since; older ones counted the
    geometry dataset too, which node and direction make harmless). None
    (single record, or the file's geometry) when the entry has no channels or the file cannot be listed here
    (its ingestion then reports the problem).
    """
    if not channels or not isinstance(channels, list):
        return None
    from service.ingest.uff import list_records

    try:
        infos = list_records(path)
    except (IngestError, OSError):
        return None
    # a PSV export has a reference record and spectra at the same node and direction: only its vibrometer
    # (response) time record is a channel
    by_point = {(i.node, i.direction): i.number for i in infos if i.kind == "response"}
    out = []
    for c in channels:
        number = by_point.get((c.get("node"), c.get("direction"))) if isinstance(c, dict) else None
        if number is None:
            return None
        out.append({"record": number, "role": c.get("role"), "position": c.get("position")})
    return out


def ingest_manifest(target: Engine | Session, directory: str | Path, *, settings: Settings | None = None,
                    progress: Callable[[str, int, int, str, float], None] | None = None,
                    stop_on_error: bool = False) -> list[ManifestOutcome]:
    """Ingest every run of ``directory/manifest.json`` (one transaction per run).

    Each entry's file is checked against its ``sha256``, its ``quantity`` against the record's, and its
    ``fs`` is passed as the sampling rate (more precise than a UFF header). A failing entry is reported
    in its outcome and the others proceed (unless ``stop_on_error``).

    Parameters
    ----------
    progress : callable, optional
        ``progress(label, index, total, stage, fraction)`` with a 0-based index.
    """
    entries = manifest_entries(directory)
    outcomes: list[ManifestOutcome] = []
    for i, (path, meta, sha, _entry) in enumerate(entries):
        label = meta.label or path.name
        cb = (lambda stage, frac, _l=label, _i=i: progress(_l, _i, len(entries), stage, frac)) if progress else None
        try:
            if not path.is_file():
                raise InvalidContentError(f"{path}: listed in the manifest but missing", code="missing_file")
            if sha and file_sha256(path) != str(sha).lower():
                raise InvalidContentError(f"{path.name}: sha256 differs from the manifest's: the file changed",
                                          code="checksum")
            result = ingest(target, path, meta, settings=settings, progress=cb)
            outcomes.append(ManifestOutcome(label, str(path), result=result))
        except IngestError as exc:
            if stop_on_error:
                raise
            outcomes.append(ManifestOutcome(label, str(path), error=exc))
    return outcomes
