"""Start the labeling service as a real subprocess (``selfsup3d serve``) and talk to it.

The experiment and the end-to-end tests use the service exactly as a fleet would: over HTTP, on
a loopback port, with its own SQLite store. Nothing here imports the service's server code.
"""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import BinaryIO

import httpx

__all__ = ["ServiceProcess", "free_port"]


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``with ServiceProcess(data_dir, model) as svc:`` — a running service on a free port.

    Attributes:
        url: base URL, e.g. ``http://127.0.0.1:54321``.
        api_key: the (random) key of the tenant ``experiment``.
        cpus: CPU cores the service and every thread it starts are pinned to (None: any),
            as ``taskset`` would (benchmarks of replicas).
    """

    def __init__(
        self,
        data_dir: str | os.PathLike,
        model: str | os.PathLike | None = None,
        tenant: str = "experiment",
        log_path: str | os.PathLike | None = None,
        startup_timeout: float = 60.0,
        env: dict[str, str] | None = None,
        workers: int = 1,
        cpus: set[int] | None = None,
    ):
        self.data_dir = Path(data_dir)
        self.model = Path(model) if model else None
        self.tenant = tenant
        self.api_key = secrets.token_urlsafe(16)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = Path(log_path) if log_path else self.data_dir / "service.log"
        self.startup_timeout = startup_timeout
        self.extra_env = env or {}
        self.workers = workers
        self.cpus = cpus
        self._proc: subprocess.Popen | None = None
        self._log: BinaryIO | None = None

    def start(self) -> ServiceProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "selfsup3d.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--data-dir", str(self.data_dir)]
        cmd += ["--log-level", "warning"]
        if self.model is not None:
            cmd += ["--model", str(self.model)]
        if self.workers != 1:
            cmd += ["--workers", str(self.workers)]
        env = {
            **os.environ,
            **self.extra_env,
            "SELFSUP3D_API_KEYS": f"{self.api_key}:{self.tenant}",
        }
        self._log = open(self.log_path, "ab")  # closed in stop()
        pin = None
        if self.cpus:  # in the child before exec: every thread it starts inherits it
            cpus = set(self.cpus)
            pin = lambda: os.sched_setaffinity(0, cpus)  # noqa: E731
        self._proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env, preexec_fn=pin
        )
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                self.stop()
                tail = self.log_path.read_text(errors="replace")[-2000:]
                raise RuntimeError(f"service exited with {self._proc.returncode}:\n{tail}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"service on {self.url} not ready after {self.startup_timeout} s")

    @property
    def pid(self) -> int | None:
        """The server's process id (None before start)."""
        return None if self._proc is None else self._proc.pid

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
