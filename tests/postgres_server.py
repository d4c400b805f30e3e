"""A real PostgreSQL server for the tests: Debian's postgresql package's initdb and pg_ctl, a
cluster in a temporary folder, listening on a free loopback port and on a unix socket in that
folder, stopped and removed by `stop()`. As root (CI) the server runs as the `postgres` user
the package created, since initdb refuses root."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import psycopg

USER = "fdir"
START_TIMEOUT_S = 60
SERVER_USER = "postgres"


def binaries() -> Path:
    """The folder of initdb and pg_ctl: on PATH, else the newest under /usr/lib/postgresql
    (Debian keeps them off PATH)."""
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(found).parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                      key=lambda p: int(Path(p).parent.parent.name.split(".")[0]))
    if not versions:
        raise RuntimeError("no PostgreSQL server binaries (pg_ctl, initdb): install Debian's "
                           "postgresql package (apt-get install postgresql; .ci/run does)")
    return Path(versions[-1]).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    def __init__(self):
        self.bin = binaries()
        self.folder = Path(tempfile.mkdtemp(prefix="fdir-pg-"))
        self.data = self.folder / "data"
        self.port = _free_port()
        self._as = []
        if os.geteuid() == 0:
            owner = pwd.getpwnam(SERVER_USER)
            os.chown(self.folder, owner.pw_uid, owner.pw_gid)
            self._as = ["runuser", "-u", SERVER_USER, "--"]
        self._databases = 0

    def _run(self, *command, timeout_s: float = START_TIMEOUT_S):
        done = subprocess.run([*self._as, *command], capture_output=True, text=True,
                              timeout=timeout_s)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(map(str, command))} failed ({done.returncode}): "
                               f"{done.stderr.strip() or done.stdout.strip()}")

    def start(self) -> PostgresServer:
        self._run(self.bin / "initdb", "-D", self.data, "-U", USER, "--auth=trust",
                  "--encoding=UTF8", "--no-sync", "--no-instructions")
        # durability is not what the tests look at: no fsync keeps a database per test cheap
        options = (f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1"
                   " -c fsync=off -c synchronous_commit=off -c full_page_writes=off")
        self._run(self.bin / "pg_ctl", "-D", self.data, "-l", self.folder / "server.log",
                  "-o", options, "-w", "-t", str(START_TIMEOUT_S), "start")
        return self

    def url(self, dbname: str) -> str:
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{dbname}"

    def new_database(self) -> str:
        """The URL of a new, empty database."""
        self._databases += 1
        name = f"test_{self._databases}"
        with psycopg.connect(self.url("postgres"), autocommit=True) as admin:
            admin.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def stop(self) -> None:
        try:
            if (self.data / "postmaster.pid").exists():
                self._run(self.bin / "pg_ctl", "-D", self.data, "-m", "immediate", "-w",
                          "stop")
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)
