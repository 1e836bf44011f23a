"""A test page run in headless Chromium (SwiftShader WebGL), served from a folder: the three.js
render tests of test_engines.py and test_engine_residual.py."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

CHROMIUM = shutil.which("chromium")


def run_page(serve: Path, page: str, budget_ms: int = 60000, timeout: int = 300) -> dict:
    """Serve ``serve`` on a free local port, open ``page`` (a path and query below it) in
    headless Chromium, and return the JSON the page leaves in its ``<pre id="result">``
    (asserting it reports no ``failure``)."""
    server = subprocess.Popen(
        [sys.executable, "-m", "http.server", "0", "--bind", "127.0.0.1", "-d", str(serve)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        port = server.stdout.readline().split("port ")[1].split()[0]
        result = subprocess.run(
            [
                CHROMIUM or "chromium", "--headless=new", "--no-sandbox",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                f"--virtual-time-budget={budget_ms}", "--dump-dom",
                f"http://127.0.0.1:{port}/{page}",
            ],
            capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip
    finally:
        server.terminate()
        server.wait()
    text = result.stdout.split('<pre id="result">')[1].split("</pre>")[0]
    report = json.loads(text)
    assert "failure" not in report, report
    return report
