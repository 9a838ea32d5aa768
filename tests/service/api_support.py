"""Helpers of the REST API tests: test records, keys in headers, a live uvicorn server (imported by the test
modules; the fixtures are in ``tests/service/conftest.py``)."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import uvicorn
from fastapi import FastAPI

from service.bench_data import write_uff58b

#: Sampling rate [Hz] and length [s] of the test records: 35 000 samples, 6 Welch segments, ~280 kB as 58b.
FS = 1000
DURATION = 35.0
#: The size limit of the test app [bytes].
MAX_UPLOAD = 2 * 1024 * 1024
META = {"gear": "bench-uav", "strut_outer_length": "0.17", "speed": "10"}


@dataclass(frozen=True)
class Records:
    """Synthetic bench records of the bench gear at L1 = 0.17 m, V = 10 m/s (``calibration.synth``)."""

    samples: np.ndarray
    directory: Path

    def uff58b(self, name: str = "run.uff", scale: float = 1.0) -> Path:
        """The record (times ``scale``) as a UFF 58b file; distinct scales give distinct bytes."""
        path = self.directory / name
        if not path.exists():
            write_uff58b(path, self.samples * scale, FS)
        return path

    def csv(self, name: str = "run.csv", unit: str = "mm/s") -> Path:
        """The record as CSV (time [s], velocity [unit]), values with repr (lossless)."""
        factor = {"m/s": 1.0, "mm/s": 1e3}[unit]
        path = self.directory / name
        if not path.exists():
            data = self.samples * factor
            lines = [f"time [s],velocity [{unit}]"]
            lines += [f"{i / FS!r},{v!r}" for i, v in enumerate(data.tolist())]
            path.write_text("\n".join(lines) + "\n")
        return path


def auth(key: str) -> dict[str, str]:
    """Request headers with the key."""
    return {"X-API-Key": key}


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """The app under uvicorn in a background thread, on 127.0.0.1 and a free port."""

    def __init__(self, app: FastAPI) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on",
                                timeout_keep_alive=30, limit_concurrency=None)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-test", daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)


