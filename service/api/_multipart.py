"""Upload reception: Starlette's multipart parser over a byte-counting request stream.

``request.form()`` cannot bound a file part (its ``max_part_size`` applies to text fields only) and reads the
whole body before the route sees it. :func:`receive_upload` feeds Starlette's own
:class:`~starlette.formparsers.MultiPartParser` from a stream that counts the bytes and stops with 413 as soon
as the body exceeds the file limit plus :data:`FORM_OVERHEAD` (with or without a ``Content-Length``); a file
part over the limit by less than that allowance gets the same 413 once parsed. Starlette spools the file part
to disk past 1 MiB (writes in a worker thread); it is then copied to a file named like the upload, because
the readers take the format from the file name. Two things are added to Starlette's parser: a body that ends
before the closing boundary (an interrupted upload) is refused, and one file part at most is accepted.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

import anyio
from python_multipart.multipart import parse_options_header
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from service.api.errors import ApiError

#: Allowance for the text fields and the multipart framing on top of the file's size limit [bytes].
FORM_OVERHEAD = 256 * 1024
#: Largest text field [bytes] and most text fields accepted.
MAX_FIELD_BYTES = 64 * 1024
MAX_FIELDS = 64


@dataclass
class Upload:
    """A received upload: the file on disk (delete it with :meth:`cleanup`) and the text fields.

    Attributes
    ----------
    path : Path | None
        Temporary file with the file part's bytes (None when the form had no file part).
    filename : str | None
        The client's file name (no directories).
    size : int
        Bytes of the file part [bytes].
    fields : dict
        Text fields by name (the last value of a repeated field wins; ``repeated`` lists them).
    """

    path: Path | None = None
    filename: str | None = None
    size: int = 0
    fields: dict[str, str] = field(default_factory=dict)
    repeated: list[str] = field(default_factory=list)

    def cleanup(self) -> None:
        """Delete the temporary file and its directory."""
        if self.path is not None:
            shutil.rmtree(self.path.parent, ignore_errors=True)
            self.path = None


def safe_filename(name: str | None) -> str:
    """The client's file name reduced to a safe base name (no directories, no control characters)."""
    base = os.path.basename((name or "").replace("\\", "/")).strip()
    base = re.sub(r"[^\w.+-]+", "_", base).strip("._") or "upload"
    return base[-200:]


class _Parser(MultiPartParser):
    """Starlette's parser, noting whether the closing boundary arrived."""

    ended = False

    def on_end(self) -> None:
        self.ended = True


def _too_large(limit: int, file_field: str) -> ApiError:
    return ApiError(413, "too_large", f"the file is over the size limit of {limit:,} bytes (setting "
                    "SHIMMYLAB_MAX_UPLOAD_BYTES)", field=file_field)


def _save(part: UploadFile, tmp_dir: str | None, chunk_bytes: int) -> Path:
    """Copy the spooled file part to a file named like the upload in a new private temporary directory."""
    directory = Path(tempfile.mkdtemp(prefix="shimmylab-upload-", dir=tmp_dir))
    path = directory / safe_filename(part.filename)
    part.file.seek(0)
    with open(path, "wb") as out:
        shutil.copyfileobj(part.file, out, chunk_bytes)
    return path


async def receive_upload(request: Request, *, file_field: str, max_file_bytes: int, chunk_bytes: int = 1 << 20,
                         tmp_dir: str | None = None) -> Upload:
    """Read a multipart request: the ``file_field`` part to a temporary file, other parts as text.

    Parameters
    ----------
    request : Request
        The request (its body is consumed here).
    file_field : str
        Name of the file part.
    max_file_bytes : int
        Size limit of the file [bytes]: 413 while streaming once the body is over it plus :data:`FORM_OVERHEAD`.
    chunk_bytes : int
        Granularity of the copy to the named temporary file [bytes].
    tmp_dir : str, optional
        Directory of the temporary file.

    Raises
    ------
    ApiError
        415 not multipart, 413 over the limit, 400 malformed multipart, 422 a bad or repeated file part or a text
        field over :data:`MAX_FIELD_BYTES` (naming it).
    """
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise ApiError(415, "unsupported_media_type",
                       f"expected a multipart/form-data body (the file as part {file_field!r} and the metadata as "
                       f"form fields), got {ctype.decode('latin-1') or 'no Content-Type'}", field="Content-Type")
    if not params.get(b"boundary"):
        raise ApiError(400, "bad_request", "multipart/form-data without a boundary", field="Content-Type")
    body_limit = max_file_bytes + FORM_OVERHEAD
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > body_limit:
        raise ApiError(413, "too_large", f"the request is {int(length):,} bytes; the size limit of a record file is "
                       f"{max_file_bytes:,} bytes (setting SHIMMYLAB_MAX_UPLOAD_BYTES)", field=file_field)

    async def counted() -> AsyncIterator[bytes]:
        seen = 0
        async for chunk in request.stream():
            seen += len(chunk)
            if seen > body_limit:
                raise _too_large(max_file_bytes, file_field)
            yield chunk

    parser = _Parser(request.headers, counted(), max_files=2, max_fields=MAX_FIELDS, max_part_size=MAX_FIELD_BYTES)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        part = getattr(getattr(parser, "_current_part", None), "field_name", None) or None
        if part and "exceeded maximum size" in exc.message:  # a text field over MAX_FIELD_BYTES: too long a value
            raise ApiError(422, "too_long", f"form field {part[:60]!r} is over {MAX_FIELD_BYTES // 1024} KiB",
                           field=part[:60]) from None
        raise ApiError(400, "bad_request", f"malformed multipart body: {exc.message}", field=part) from None
    upload = Upload()
    try:
        if not parser.ended:
            raise ApiError(400, "bad_request", "malformed multipart body: the body ended before the closing boundary "
                           "(an interrupted upload?)")
        files: list[UploadFile] = []
        for name, value in form.multi_items():
            if isinstance(value, UploadFile):
                if name != file_field:
                    raise ApiError(422, "invalid_request", f"form field {name!r} is a file; only {file_field!r} is",
                                   field=name)
                files.append(value)
            else:
                if name in upload.fields:
                    upload.repeated.append(name)
                upload.fields[name] = value
        if len(files) > 1:
            raise ApiError(422, "invalid_request", f"more than one {file_field!r} part: upload one record file per "
                           "request", field=file_field)
        if files:
            part = files[0]
            upload.size = part.size or 0
            if upload.size > max_file_bytes:
                raise _too_large(max_file_bytes, file_field)
            upload.filename = safe_filename(part.filename) if part.filename else None
            upload.path = await anyio.to_thread.run_sync(_save, part, tmp_dir, chunk_bytes)
    except BaseException:
        upload.cleanup()
        raise
    finally:
        await form.close()
    return upload
