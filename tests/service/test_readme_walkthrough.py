"""The gear walkthrough of ``docs/walkthrough-gear.md`` (the README's), run against a real ``shimmylab serve``.

The commands are read from the page's ``sh`` blocks, so the page cannot drift: shell commands (``cp``,
``sed``, ``shimmylab bench synth``) run as they are in a scratch directory; each ``curl`` is parsed and sent
as the same request with httpx (method, headers, ``--data-binary @file``, ``-F`` form fields and files,
``-G -d`` query, ``-d`` JSON body); ``NAME=$(curl ... | jq -r .field)`` keeps the field, and
``until [ "$(curl ... | jq -r .field)" = value ]`` polls. The walkthrough: register my-gear, upload three
runs, calibrate, predict at an untested strut length; then one value changed is version 2 and the first
calibration still names version 1.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.service.jobs_support import ROOT, Proc, free_port, wait_http

DOC = ROOT / "docs" / "walkthrough-gear.md"


def doc_commands() -> list[str]:
    """The commands of the page's ``sh`` blocks, in order (comments dropped)."""
    blocks = re.findall(r"```sh\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    out = []
    for block in blocks:
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


class Curl:
    """A ``curl`` command of the page, as an httpx request."""

    def __init__(self, text: str, env: dict[str, str], cwd: Path) -> None:
        words = shlex.split(_expand(text, env))
        assert words[0] == "curl", text
        self.method: str | None = None
        self.url = ""
        self.headers: dict[str, str] = {}
        self.content: bytes | None = None
        self.form: dict[str, str] = {}
        self.files: dict[str, tuple[str, bytes]] = {}
        self.data: list[str] = []
        get = False
        it = iter(words[1:])
        for w in it:
            if w == "-s":
                continue
            if w == "-X":
                self.method = next(it)
            elif w == "-H":
                k, _, v = next(it).partition(":")
                self.headers[k.strip()] = v.strip()
            elif w == "--data-binary":
                self.content = (cwd / next(it).removeprefix("@")).read_bytes()
            elif w == "-F":
                k, _, v = next(it).partition("=")
                if v.startswith("@"):
                    self.files[k] = (Path(v[1:]).name, (cwd / v[1:]).read_bytes())
                else:
                    self.form[k] = v
            elif w == "-d":
                self.data.append(next(it))
            elif w == "-G":
                get = True
            elif w.startswith("http"):
                self.url = w
            else:
                raise AssertionError(f"curl option {w!r} not understood by the walkthrough test: {text}")
        self.params = dict(d.split("=", 1) for d in self.data) if get else None
        if self.data and not get:
            self.content = "&".join(self.data).encode()
        self.method = self.method or ("POST" if (self.content or self.files or self.form) and not get else "GET")

    def send(self) -> httpx.Response:
        return httpx.request(self.method, self.url, headers=self.headers, content=self.content,
                             data=self.form or None, files=self.files or None, params=self.params, timeout=120)


def _expand(text: str, env: dict[str, str]) -> str:
    return re.sub(r"\$(\w+)", lambda m: env[m.group(1)], text)


def _jq(body: dict, path: str) -> str:
    value = body
    for key in path.strip(".").split("."):
        value = value[key]
    return str(value)


@pytest.mark.slow
def test_gear_walkthrough_against_a_real_server(tmp_path):
    commands = doc_commands()
    serve = next(c for c in commands if c.startswith("shimmylab serve"))
    port = free_port()
    args = shlex.split(serve)[1:]
    args[args.index("--port") + 1] = str(port)
    url = f"sqlite:///{tmp_path / 'walk.db'}"
    server = Proc(args, {"SHIMMYLAB_DATABASE_URL": url, "SHIMMYLAB_API_KEY_CACHE_S": "0", "PYTHONUNBUFFERED": "1"},
                  tmp_path, "serve")
    work = tmp_path / "work"
    work.mkdir()
    shell_env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
                 "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    try:
        wait_http(f"http://127.0.0.1:{port}/health", server, timeout=120)
        key = re.search(r"first admin API key \(shown once; keep it\): (shm_\S+)", server.output()[0])
        assert key, server.output()
        env = {"BASE": f"http://127.0.0.1:{port}/api/v1", "KEY": key.group(1)}
        answers: list[tuple[str, httpx.Response]] = []
        for cmd in commands:
            if cmd.startswith(("shimmylab serve", "export ")):
                continue
            if m := re.fullmatch(r"(\w+)=\$\((curl .*) \| jq -r (\.[\w.]+)\)", cmd):
                r = Curl(m.group(2), env, work).send()
                assert r.status_code < 300, (cmd, r.text)
                env[m.group(1)] = _jq(r.json(), m.group(3))
                answers.append((cmd, r))
            elif m := re.fullmatch(r'until \[ "\$\((curl .*) \| jq -r (\.[\w.]+)\)" = (\w+) \]; do sleep \d+; done',
                                   cmd):
                end = time.monotonic() + 300
                while (got := _jq(Curl(m.group(1), env, work).send().json(), m.group(2))) != m.group(3):
                    assert got not in ("failed", "skipped") and time.monotonic() < end, (cmd, got)
                    time.sleep(0.5)
            elif cmd.startswith("curl "):
                r = Curl(cmd, env, work).send()
                assert r.status_code < 300, (cmd, r.text)
                answers.append((cmd, r))
            else:
                subprocess.run(["bash", "-c", cmd], cwd=work, env=shell_env, check=True, timeout=600,
                               capture_output=True)
        posts = [r.json() for c, r in answers if "/gears" in c and "POST" in c]
        uploads = [r.json() for c, r in answers if "/runs" in c]
        cals = [r.json() for c, r in answers if "/calibrations/" in c]
        prediction = next(r.json() for c, r in answers if "/predictions" in c)
        # 1. registered: version 1 of my-gear, with the envelope of the file
        assert [(p["name"], p["version"], p["created"]) for p in posts] == [("my-gear", 1, True), ("my-gear", 2, True)]
        assert posts[0]["envelope"]["strut_outer_length"]["lo"] == 0.11
        # 2. three runs against version 1
        assert len(uploads) == 3 and {(u["gear"], u["gear_version"]) for u in uploads} == {("my-gear", 1)}
        # 3. the calibration names its gear version
        assert cals[0]["status"] == "succeeded" and (cals[0]["gear"], cals[0]["gear_version"]) == ("my-gear", 1)
        assert sorted(cals[0]["runs"]) == sorted(u["run_id"] for u in uploads)
        # 4. a prediction at the untested 0.125 m, from that calibration, inside the envelope
        assert prediction["calibration_id"] == int(env["CAL"]) and prediction["gear_version"] == 1
        assert prediction["condition"]["strut_outer_length"] == 0.125 and prediction["extrapolated"] is False
        assert prediction["critical_speeds"] is not None and prediction["predicted"]["frequency_std"] > 0
        # 5. one value changed: version 2; the first calibration still names version 1
        assert (cals[-1]["id"], cals[-1]["gear_version"]) == (int(env["CAL"]), 1)
        gear = httpx.get(f"{env['BASE']}/gears/my-gear", timeout=30).json()
        assert [v["version"] for v in gear["versions"]] == [1, 2]
        assert gear["versions"][0]["calibrations"] == 1 and gear["versions"][1]["calibrations"] == 0
        assert "m_low = 1.6" in gear["content"]
    finally:
        code = server.stop()
        assert code in (0, -signal.SIGTERM), server.output()
