"""The two databases the alert store runs on, behind one small interface: SQLite (a file, in
WAL mode) and PostgreSQL (a `postgresql://user@host:port/dbname` URL, through psycopg 3).

Each backend gives `db`, on which `execute(sql, args)` and `executemany(sql, rows)` take the
store's SQL with `?` placeholders and return a cursor whose rows are read by column name;
`write()` (one transaction), `exclusive()` (one transaction that no other writer of the store
can interleave with: SQLite's BEGIN IMMEDIATE, a transaction-level advisory lock on
PostgreSQL), `write_within(timeout_s)` (a transaction that gives up after timeout_s waiting
for another's locks), the schema version, and `errors`, the exception classes its failures
raise. Neither is safe for two threads at once: the store holds a lock around every use."""

from __future__ import annotations

import functools
import logging
import os
import sqlite3
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from . import migrations

SCHEMES = ("postgresql", "postgres")
BUSY_TIMEOUT_S = 10.0
CONNECT_TIMEOUT_S = 10
# pg_advisory_xact_lock's key for exclusive(): any constant the store's tables own
EXCLUSIVE_LOCK_KEY = 0x66646972  # "fdir"

log = logging.getLogger("fdir.store")


class StoreMissing(FileNotFoundError):
    """The store does not exist and creating it was not asked for."""


class BadStoreUrl(ValueError):
    """A --db value that starts as a PostgreSQL URL but cannot be one."""


class NotAStore(ValueError):
    """A --db file that is not an SQLite database."""


class StoreUnavailable(ConnectionError):
    """The PostgreSQL server of a store URL cannot be reached or refuses the connection."""


def is_url(db) -> bool:
    """Whether a --db value names a PostgreSQL store rather than a SQLite file."""
    return str(db).split("://", 1)[0].lower() in SCHEMES and "://" in str(db)


def local_name(db) -> Path:
    """The path the files that go with a store are named after (its registry folder, its API
    token): the SQLite file itself, or `<dbname>` in the current folder for PostgreSQL."""
    return Path.cwd() / check_url(str(db))[1] if is_url(db) else Path(db)


def check_url(url: str) -> tuple[str, str]:
    """(the URL without its password, the database name), or BadStoreUrl."""
    hint = "give postgresql://user@host:port/dbname"
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as e:
        raise BadStoreUrl(f"--db {_without_password(url)}: not a PostgreSQL URL ({e}); "
                          f"{hint}") from None
    dbname = parts.path.lstrip("/")
    if not dbname or "/" in dbname:
        raise BadStoreUrl(f"--db {_without_password(url)}: no database name after the host; "
                          f"{hint}")
    if port == 0:
        raise BadStoreUrl(f"--db {_without_password(url)}: port 0; {hint}")
    return _without_password(url), dbname


def _without_password(url: str) -> str:
    try:
        parts = urlsplit(url)
    except ValueError:  # not even a URL: its password, if any, goes by hand
        scheme, sep, rest = url.partition("://")
        userinfo, at, host = rest.rpartition("@")
        return f"{scheme}{sep}{userinfo.split(':', 1)[0]}{at}{host}" if at else url
    if "@" not in parts.netloc:
        return url
    userinfo, host = parts.netloc.rsplit("@", 1)
    user = userinfo.split(":", 1)[0]
    return urlunsplit(parts._replace(netloc=f"{user}@{host}"))


def open_backend(db, create: bool):
    """The backend of a --db value: PostgreSQL for a postgresql:// URL, else a SQLite file."""
    return Postgres(str(db), create) if is_url(db) else Sqlite(Path(db), create)


def _file_identity(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


class Sqlite:
    dialect = "sqlite"
    errors = (sqlite3.Error,)

    def __init__(self, path: Path, create: bool):
        self.where = str(path)
        if path.is_dir():
            raise NotAStore(f"{path} is a directory, not an alert store: give the path of a "
                            "store, or a new file path with --create-db")
        if not create and not path.is_file():
            raise StoreMissing(f"no alert store at {path}: check the path, or pass"
                               " --create-db to start with an empty one")
        if not path.parent.is_dir():
            raise StoreMissing(f"cannot create the alert store {path}: the folder "
                               f"{path.parent} does not exist")
        try:
            self.db = sqlite3.connect(path, check_same_thread=False, timeout=BUSY_TIMEOUT_S)
        except sqlite3.Error as exc:
            raise NotAStore(f"cannot open the alert store {path} ({exc})") from None
        self.db.row_factory = sqlite3.Row
        try:
            self.db.execute("PRAGMA journal_mode=WAL")
        except sqlite3.DatabaseError as exc:
            self.db.close()
            raise NotAStore(f"{path} is not an alert store ({exc}): give the path of a store, "
                            "or a new path with --create-db") from None
        self.db.execute("PRAGMA synchronous=NORMAL")
        self._path, self._identity = path, _file_identity(path)

    def _still_at_its_path(self) -> None:
        """sqlite3.OperationalError if the path no longer names the file opened (moved,
        deleted or replaced since): writes would still reach the open file, where no other
        process looks."""
        try:
            identity = _file_identity(self._path)
        except FileNotFoundError:
            identity = None
        if identity != self._identity:
            raise sqlite3.OperationalError(
                f"{self._path} is no longer the file opened (moved, deleted or replaced "
                f"since): restart this process on the store's path")

    def version(self) -> int:
        return self.db.execute("PRAGMA user_version").fetchone()[0]

    def set_version(self, version: int, about: str) -> None:
        self.db.execute(f"PRAGMA user_version = {int(version)}")

    def columns(self, table: str) -> set[str]:
        return {r["name"] for r in self.db.execute(f"PRAGMA table_info({table})")}

    @contextmanager
    def write(self):
        with self.db:
            yield self.db

    @contextmanager
    def exclusive(self):
        # BEGIN IMMEDIATE takes the write lock at once, so that what is read in the
        # transaction cannot be changed by another process before it is written
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.rollback()
            raise
        self.db.commit()

    @contextmanager
    def write_within(self, timeout_s: float):
        self._still_at_its_path()
        self.db.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1e3)}")
        try:
            with self.db:
                yield self.db
        finally:
            self.db.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1e3)}")

    def close(self) -> None:
        """Refresh the query planner's statistics where they are missing or the tables grew
        much (PRAGMA optimize: without them a filter of GET /alerts can walk the wrong
        index), checkpoint the write-ahead log into the main file, then close. SQLite
        checkpoints by itself only when the last connection to the file closes, and the
        API or a second process often still holds one."""
        try:
            self.db.execute("PRAGMA optimize")
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error as e:
            log.warning("store %s: optimize or checkpoint on close failed: %s", self.where, e)
        self.db.close()


@functools.lru_cache(maxsize=512)
def _placeholders(sql: str) -> str:
    return sql.replace("%", "%%").replace("?", "%s")


class _PostgresSql:
    """The store's SQL on a psycopg connection: `?` placeholders become `%s`."""

    def __init__(self, conn):
        self.conn = conn

    def execute(self, sql: str, args=()):
        return self.conn.execute(_placeholders(sql), args)

    def executemany(self, sql: str, rows):
        cursor = self.conn.cursor()
        cursor.executemany(_placeholders(sql), rows)
        return cursor


class Postgres:
    dialect = "postgresql"

    def __init__(self, url: str, create: bool):
        import psycopg

        self.where, self.dbname = check_url(url)
        self._url = url
        self.errors = (psycopg.Error,)
        self._conn = self._connect()
        self._db = _PostgresSql(self._conn)
        if not create and not self.exists():
            self.close()
            raise StoreMissing(f"no alert store in the database {self.dbname} of {self.where}:"
                               " check the URL, or pass --create-db to create its tables")

    def _connect(self):
        import psycopg
        from psycopg.conninfo import conninfo_to_dict
        from psycopg.rows import dict_row

        try:
            given = conninfo_to_dict(self._url)
            timeout = {} if "connect_timeout" in given else {"connect_timeout": CONNECT_TIMEOUT_S}
            return psycopg.connect(self._url, autocommit=True, row_factory=dict_row,
                                   application_name="fdir", **timeout)
        except psycopg.ProgrammingError as e:
            raise BadStoreUrl(f"--db {self.where}: {_one_line(e)}; give "
                              f"postgresql://user@host:port/dbname") from None
        except psycopg.OperationalError as e:
            raise StoreUnavailable(f"cannot connect to the PostgreSQL store {self.where}: "
                                   f"{_one_line(e)}; check the URL and that the server "
                                   f"runs") from None

    @property
    def db(self) -> _PostgresSql:
        """The connection, made again if the last one broke (a server restart): the
        statement that met the break failed, the next ones run."""
        if self._conn.broken:
            log.warning("store %s: connection lost, connecting again", self.where)
            self._conn = self._connect()
            self._db = _PostgresSql(self._conn)
        return self._db

    def version(self) -> int:
        db = self.db
        if db.execute("SELECT to_regclass('schema_migrations') AS t").fetchone()["t"] is None:
            return 0
        return db.execute("SELECT COALESCE(MAX(version), 0) AS v FROM schema_migrations"
                          ).fetchone()["v"]

    def set_version(self, version: int, about: str) -> None:
        db = self.db
        db.execute("CREATE TABLE IF NOT EXISTS schema_migrations (version BIGINT PRIMARY KEY,"
                   " about TEXT NOT NULL, applied_at TIMESTAMPTZ NOT NULL DEFAULT now())")
        db.execute("INSERT INTO schema_migrations (version, about) VALUES (?, ?)",
                   (version, about))

    def columns(self, table: str) -> set[str]:
        return set()  # ADD COLUMN IF NOT EXISTS does not need them

    def exists(self) -> bool:
        return self.version() > 0

    @contextmanager
    def write(self):
        db = self.db
        with db.conn.transaction():
            yield db

    @contextmanager
    def exclusive(self):
        db = self.db
        with db.conn.transaction():
            db.execute("SELECT pg_advisory_xact_lock(?)", (EXCLUSIVE_LOCK_KEY,))
            yield db

    @contextmanager
    def write_within(self, timeout_s: float):
        db = self.db
        with db.conn.transaction():
            db.execute(f"SET LOCAL lock_timeout = {max(1, int(timeout_s * 1e3))}")
            yield db

    def close(self) -> None:
        self._conn.close()


def migrate(backend) -> None:
    """Apply the migrations the store has not had yet, in order, in one transaction that no
    other process migrating the same store can interleave with."""
    if backend.version() >= migrations.SCHEMA_VERSION:
        return
    with backend.exclusive() as db:
        done = backend.version()
        for migration in migrations.MIGRATIONS:
            if migration.version <= done:
                continue
            for step in migration.steps:
                columns = backend.columns(step.table) \
                    if isinstance(step, migrations.AddColumn) else None
                for sql in migrations.statements(step, backend.dialect, columns):
                    db.execute(sql)
            backend.set_version(migration.version, migration.about)
            # a new store is made by the same steps, but only an upgrade is news
            (log.info if done else log.debug)(
                "store %s: schema migrated to version %d (%s)", backend.where,
                migration.version, migration.about)


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())
