"""Starts a real `dacoop serve --sim` (the gateway with its loopback simulated fleet) on a
free port for the tests, and stops it by its PID.

The binary is $DACOOP_BIN, else the checkout's target/release/dacoop (`cargo build
--release` first).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator, List, Optional

import httpx
import pytest

REPO = Path(__file__).resolve().parents[3]


def dacoop_bin() -> Path:
    env = os.environ.get("DACOOP_BIN")
    # Absolute: the server runs in a directory of its own.
    path = (Path(env) if env else REPO / "target" / "release" / "dacoop").resolve()
    if not path.exists():
        pytest.exit(f"no dacoop binary at {path}: run `cargo build --release` or set DACOOP_BIN", 2)
    return path


class Server:
    """A running `dacoop serve --sim`."""

    def __init__(self, tmp: Path, extra: List[str], token: Optional[str] = None):
        self.dir = tmp
        # The built-in fleet and config; its recordings land in `tmp` (its working
        # directory).
        args = [str(dacoop_bin()), "serve", "--sim", "--bind", "127.0.0.1:0", *extra]
        if token:
            args += ["--token", token]
        self.log = open(tmp / "serve.log", "wb")
        self.proc = subprocess.Popen(args, cwd=tmp, stdout=subprocess.PIPE, stderr=self.log)
        self.url = self._url()
        self._ready()

    def _url(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().decode()
        m = re.search(r"(http://127\.0\.0\.1:\d+)/", line)
        if not m:
            self.stop()
            raise RuntimeError(f"dacoop serve did not say where it serves: {line!r}; log: {self.dir / 'serve.log'}")
        return m.group(1)

    def _ready(self, within: float = 60.0) -> None:
        deadline = time.monotonic() + within
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"dacoop serve exited ({self.proc.returncode}); log: {self.dir / 'serve.log'}")
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"dacoop serve not healthy within {within} s")

    def stop(self) -> int:
        """SIGTERM (it lands the fleet and exits), bounded; SIGKILL past the bound."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("serve"), [])
    yield s
    s.stop()


@pytest.fixture
def own_server(tmp_path: Path) -> Iterator[Server]:
    """A server of the test's own, for what leaves a mark on its fleet (an emergency stop
    locks a Crazyflie's supervisor until it is restarted)."""
    s = Server(tmp_path, [])
    yield s
    s.stop()


@pytest.fixture(scope="session")
def token_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("serve-token"), [], token="s3cret-token")
    yield s
    s.stop()


def pytest_report_header(config: pytest.Config) -> str:
    return f"dacoop binary: {dacoop_bin()} (python {sys.version.split()[0]})"
