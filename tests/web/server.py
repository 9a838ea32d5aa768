"""A real dashboard server for the browser tests and the screenshot script: a SQLite database in a temporary
directory with the bundled gears, the bundled bench runs but one (the browser uploads it), one bundled scan
run (lateral + torsion channels), one fast calibration (2 parameters) and a key of each role;
``uvicorn service.app:create_app --factory`` on a free loopback port as a subprocess (as
``tests/service/cli/test_serve.py`` does)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from service.auth import create_key
from service.bootstrap import BENCH_DIR
from service.db import make_engine
from service.gears import register_bundled
from service.ingest import ingest
from service.ingest.manifest import manifest_entries
from service.jobs.execute import run_calibration_job
from service.jobs.requests import create_job
from service.migrate import upgrade

ROOT = Path(__file__).resolve().parents[2]
#: The bundled record the browser uploads (not in the prepared database).
UPLOAD_LABEL = "H2-V15"
#: The bundled runs in the prepared database (L1 = 0.17 m and 0.11 m; few, to start fast).
PREPARED_LABELS = ("H1-V05", "H1-V10", "H1-V15", "H1-V20", "H3-V10", "H3-V20")
#: The bundled scan run in the prepared database (data/bench/scan: a lateral and a torsion channel).
SCAN_LABEL = "H2-V10"
#: The fit of the prepared calibration and of the browser's recalibration (fast, well determined).
FAST_VARY = ("k_lambda", "c_theta")


@dataclass
class Server:
    """A running dashboard: its base URL, database URL, keys by role, the scan run's id and the uvicorn
    process."""

    base: str
    url: str
    keys: dict[str, str]
    proc: subprocess.Popen
    log: Path
    scan_run_id: int
    upload_file: Path = field(default=BENCH_DIR / f"{UPLOAD_LABEL}.uff")

    def stop(self) -> None:
        """Terminate uvicorn (SIGTERM, then kill after 10 s)."""
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare_database(directory: Path, *, labels: tuple[str, ...] = PREPARED_LABELS,
                     scan_label: str = SCAN_LABEL) -> tuple[str, dict, int]:
    """Migrate a new SQLite database, register the gears, ingest the bundled runs ``labels`` and the bundled
    scan run ``scan_label``, calibrate once (:data:`FAST_VARY`) and create a reader, an uploader and an admin
    key; (URL, keys, the scan run's id)."""
    url = f"sqlite:///{directory / 'dashboard.db'}"
    upgrade(url)
    engine = make_engine(url)
    try:
        register_bundled(engine)
        for path, meta, _sha, _entry in manifest_entries(BENCH_DIR):
            if meta.label in labels:
                ingest(engine, path, meta)
        scan_run_id = next(ingest(engine, path, meta).run_id for path, meta, _sha, _entry
                           in manifest_entries(BENCH_DIR / "scan") if meta.label == scan_label)
        job = create_job(engine, {"gear": "bench-uav", "vary": list(FAST_VARY)}, kind="calibration", source="api")
        status = run_calibration_job(engine, job)
        assert status == "succeeded", status
        keys = {role: create_key(engine, role=role, name=f"browser {role}").key for role in ("reader", "uploader",
                                                                                            "admin")}
    finally:
        engine.dispose()
    return url, keys, scan_run_id


def start_server(directory: Path, timeout: float = 60.0) -> Server:
    """Prepare the database and start uvicorn on a free port; wait until ``/health`` answers.

    The model's kernels are compiled here first (numba's on-disk cache, which the server then loads), as
    ``shimmylab serve`` does at its start: on a fresh checkout the server's first prediction would otherwise
    compile them inside a page's wait."""
    from service.compute_limit import warm_up

    warm_up()
    url, keys, scan_run_id = prepare_database(directory)
    port = free_port()
    log = directory / "uvicorn.log"
    env = {**os.environ, "SHIMMYLAB_DATABASE_URL": url, "SHIMMYLAB_RATE_LIMIT_PER_MINUTE": "0",
           "SHIMMYLAB_UPLOAD_RATE_LIMIT_PER_MINUTE": "0", "SHIMMYLAB_JOB_PROGRESS_INTERVAL_S": "0.2",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory", "--host",
                                 "127.0.0.1", "--port", str(port), "--log-level", "warning"], env=env, cwd=directory,
                                stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    server = Server(base=base, url=url, keys=keys, proc=proc, log=log, scan_run_id=scan_run_id)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"uvicorn exited: {log.read_text()[-3000:]}")
        try:
            if httpx.get(f"{base}/health", timeout=2).status_code < 500:
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"uvicorn did not answer within {timeout} s: {log.read_text()[-3000:]}")
