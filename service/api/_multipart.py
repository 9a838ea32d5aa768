"""Streaming ``multipart/form-data`` reader for uploads: the file part goes to a temporary file in chunks.

Starlette's own form parsing reads the whole body before the route runs, so a size limit could only be
enforced afterwards. :func:`receive_upload` reads the request stream itself (python-multipart's push
parser), writes the file part to disk in chunks of ``chunk_bytes`` (in a worker thread) and stops with
413 as soon as the file exceeds the limit, with or without a ``Content-Length``. The body is never held in
memory: at most one chunk of the file and the small text fields are.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import anyio
import python_multipart
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import parse_options_header
from starlette.requests import ClientDisconnect, Request

from service.api.errors import ApiError

#: Allowance for the text fields and the multipart framing on top of the file's size limit [bytes].
FORM_OVERHEAD = 256 * 1024
#: Largest text field [bytes] and most text fields accepted.
MAX_FIELD_BYTES = 64 * 1024
MAX_FIELDS = 64
#: Longest part header (name or value) [bytes].
MAX_HEADER_BYTES = 8 * 1024


class _TooLargeError(Exception):
    pass


class _BadFormError(Exception):
    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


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


def _new_file(filename: str | None, tmp_dir: str | None) -> Path:
    """An empty file named like the upload in a new private temporary directory (readers see its name)."""
    directory = Path(tempfile.mkdtemp(prefix="shimmylab-upload-", dir=tmp_dir))
    path = directory / safe_filename(filename)
    path.touch()
    return path


def _decode(raw: bytes, what: str) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise _BadFormError(f"{what} is not valid UTF-8") from None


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
        Size limit of the file [bytes]: 413 as soon as it is exceeded.
    chunk_bytes : int
        Write granularity [bytes].
    tmp_dir : str, optional
        Directory of the temporary file.

    Raises
    ------
    ApiError
        415 not multipart, 413 over the limit, 400 malformed multipart, 422 a bad or repeated file part.
    """
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise ApiError(415, "unsupported_media_type",
                       f"expected a multipart/form-data body (the file as part {file_field!r} and the metadata as "
                       f"form fields), got {ctype.decode('latin-1') or 'no Content-Type'}", field="Content-Type")
    boundary = params.get(b"boundary")
    if not boundary:
        raise ApiError(400, "bad_request", "multipart/form-data without a boundary", field="Content-Type")
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > max_file_bytes + FORM_OVERHEAD:
        raise ApiError(413, "too_large", f"the request is {int(length):,} bytes; the size limit of a record file is "
                       f"{max_file_bytes:,} bytes (setting SHIMMYLAB_MAX_UPLOAD_BYTES)", field=file_field)

    upload = Upload()
    buffer = bytearray()
    fh = None
    state: dict[str, object] = {"name": None, "is_file": False, "header": b"", "value": b"", "disp": b"",
                                "data": bytearray(), "files": 0, "n_fields": 0, "ended": False}

    def on_part_begin() -> None:
        state.update(name=None, is_file=False, disp=b"", data=bytearray())

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["header"] = state["header"] + data[start:end]  # type: ignore[operator]
        if len(state["header"]) > MAX_HEADER_BYTES:  # type: ignore[arg-type]
            raise _BadFormError("a part header name is too long")

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] = state["value"] + data[start:end]  # type: ignore[operator]
        if len(state["value"]) > MAX_HEADER_BYTES:  # type: ignore[arg-type]
            raise _BadFormError("a part header is too long")

    def on_header_end() -> None:
        if bytes(state["header"]).lower() == b"content-disposition":  # type: ignore[arg-type]
            state["disp"] = state["value"]
        state["header"], state["value"] = b"", b""

    def on_headers_finished() -> None:
        _, options = parse_options_header(bytes(state["disp"]))  # type: ignore[arg-type]
        if b"name" not in options:
            raise _BadFormError("a multipart part without a name in its Content-Disposition")
        name = _decode(options[b"name"], "a part name")
        state["name"] = name
        if name == file_field:
            state["files"] = int(state["files"]) + 1  # type: ignore[call-overload]
            if state["files"] != 1:
                raise _BadFormError(f"more than one {file_field!r} part: upload one record file per request",
                                    file_field)
            state["is_file"] = True
            raw_name = options.get(b"filename", b"")
            upload.filename = safe_filename(_decode(raw_name, "the file name")) if raw_name else None
        else:
            state["n_fields"] = int(state["n_fields"]) + 1  # type: ignore[call-overload]
            if state["n_fields"] > MAX_FIELDS:
                raise _BadFormError(f"more than {MAX_FIELDS} form fields")

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if state["is_file"]:
            upload.size += end - start
            if upload.size > max_file_bytes:
                raise _TooLargeError()
            buffer.extend(data[start:end])
        else:
            part = state["data"]
            assert isinstance(part, bytearray)
            if len(part) + end - start > MAX_FIELD_BYTES:
                raise _BadFormError(f"form field {state['name']!r} is over {MAX_FIELD_BYTES // 1024} KiB",
                               str(state["name"]))
            part.extend(data[start:end])

    def on_part_end() -> None:
        if not state["is_file"]:
            name = str(state["name"])
            if name in upload.fields:
                upload.repeated.append(name)
            upload.fields[name] = _decode(bytes(state["data"]), f"form field {name!r}")  # type: ignore[arg-type]

    def on_end() -> None:
        state["ended"] = True

    callbacks = {"on_end": on_end, "on_part_begin": on_part_begin, "on_part_data": on_part_data,
                 "on_part_end": on_part_end,
                 "on_header_field": on_header_field, "on_header_value": on_header_value,
                 "on_header_end": on_header_end, "on_headers_finished": on_headers_finished}
    parser = python_multipart.MultipartParser(boundary, callbacks)  # type: ignore[arg-type]

    async def flush() -> None:
        nonlocal fh
        if not buffer:
            return
        if fh is None:
            upload.path = _new_file(upload.filename, tmp_dir)
            fh = open(upload.path, "wb")  # noqa: SIM115 - closed in the finally below
        data = bytes(buffer)
        buffer.clear()
        await anyio.to_thread.run_sync(fh.write, data)

    try:
        try:
            async for chunk in request.stream():
                parser.write(chunk)
                if len(buffer) >= chunk_bytes:
                    await flush()
            parser.finalize()
            if not state["ended"]:
                raise _BadFormError("the body ended before the closing boundary (an interrupted upload?)")
            await flush()
        finally:
            if fh is not None:
                fh.close()
    except _TooLargeError:
        upload.cleanup()
        raise ApiError(413, "too_large", f"the file is over the size limit of {max_file_bytes:,} bytes (setting "
                       "SHIMMYLAB_MAX_UPLOAD_BYTES)", field=file_field) from None
    except _BadFormError as exc:
        upload.cleanup()
        raise ApiError(422 if exc.field == file_field else 400, "bad_request" if exc.field != file_field
                       else "invalid_request", f"malformed multipart body: {exc}", field=exc.field) from None
    except (FormParserError, ValueError) as exc:
        upload.cleanup()
        raise ApiError(400, "bad_request", f"malformed multipart body: {exc}") from None
    except ClientDisconnect:
        upload.cleanup()
        raise
    except BaseException:
        upload.cleanup()
        raise
    if state["files"] == 1 and upload.path is None:  # an empty file part: an empty file
        upload.path = _new_file(upload.filename, tmp_dir)
    return upload
