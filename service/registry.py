"""The model registry: trained bundles (models/bundle.py) by name, each with immutable numbered
versions (`name@3`), and two movable aliases, `production` and `shadow`, every move of which
is recorded (who, when, from, to, why) and never changed.

Where things are: the index is in the alert store (service/store.py, tables
`model_versions`, `model_aliases`, `alias_moves`; a SQLite file or a PostgreSQL database);
the files under the registry folder, by default `<db stem>.models/` beside a SQLite store,
`<dbname>.models/` in the current folder for a PostgreSQL one:
* `objects/<sha256[:2]>/<sha256>`, every file once, named by its sha256 and read-only;
* `versions/<name>/<n>/`, a bundle folder of hard links to those objects, which
  `models.bundle.load` reads as any bundle (checking every file's sha256 against the card;
  the card's own sha256 is checked against the index).

Registering vets the bundle first (models/vetting.py): a refused bundle writes nothing. A
version number is taken inside the index's write transaction, so two processes registering at
once get two numbers. Rollback moves an alias back to the version its last move came from.

For a diagnosis that follows an alias: read `alias_move_id(name, alias)` (it grows with every
move of any alias and never repeats), then `resolve(name, alias)`; when the move id differs on
a later read, resolve again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from pathlib import Path

from fdir.models import bundle
from fdir.models.vetting import MAX_BUNDLE_BYTES, RegistryError, vet

from .store import AlertStore, local_name, utc_now

ALIASES = ("production", "shadow")
CLEARABLE = ("shadow",)
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
TEXT_MAX = 500

log = logging.getLogger("fdir.registry")

__all__ = ["ALIASES", "MAX_BUNDLE_BYTES", "Registry", "RegistryError", "default_root"]


def default_root(db_path) -> Path:
    """The registry folder beside a store: `alerts.db` -> `alerts.models/`, and
    `postgresql://.../alerts` -> `alerts.models/` in the current folder."""
    db = local_name(db_path)
    return db.parent / f"{db.stem}.models"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def check_name(name: str) -> str:
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise RegistryError("bad_name", f"model name {name!r}: 1 to 64 letters, digits, '.', "
                            f"'_' or '-', starting with a letter or digit")
    return name


def check_alias(alias: str) -> str:
    if alias not in ALIASES:
        raise RegistryError("unknown_alias", f"alias {alias!r}: one of {', '.join(ALIASES)}")
    return alias


def _text(label: str, value: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > TEXT_MAX \
            or "\x00" in value:
        raise RegistryError(f"bad_{label}", f"the {label} must be 1 to {TEXT_MAX} characters, "
                            f"no NUL, not {value!r}")
    return value.strip()


def read_folder(folder, max_bytes: int = MAX_BUNDLE_BYTES) -> dict[str, bytes]:
    """{name: content} of a bundle folder's files, refusing links, subfolders and more than
    `max_bytes` (read no further than that)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RegistryError("not_a_bundle", f"{folder}: not a folder; give a bundle folder "
                            f"written by `fdir train`")
    files, total = {}, 0
    for entry in sorted(folder.iterdir()):
        if entry.is_symlink() or not entry.is_file():
            raise RegistryError("not_regular", f"{entry}: a bundle holds regular files only, "
                                f"no link nor folder")
        with open(entry, "rb") as f:
            data = f.read(max_bytes - total + 1)
        total += len(data)
        if total > max_bytes:
            raise RegistryError("too_large", f"{folder}: more than the {max_bytes} bytes a "
                                f"bundle may hold")
        files[entry.name] = data
    return files


def _version(row) -> dict:
    return {"name": row["name"], "version": row["version"], "bundle": row["bundle"],
            "card_sha256": row["card_sha256"], "files": json.loads(row["files"]),
            "bytes": row["bytes"], "registered_at": row["registered_at"],
            "registered_by": row["registered_by"]}


def _move(row) -> dict:
    return {"id": row["id"], "name": row["name"], "alias": row["alias"],
            "from_version": row["from_version"], "to_version": row["to_version"],
            "by": row["moved_by"], "at": row["moved_at"], "reason": row["reason"]}


class Registry:
    """The registry folder `root` indexed in `store`."""

    def __init__(self, root, store: AlertStore, max_bundle_bytes: int = MAX_BUNDLE_BYTES):
        self.root = Path(root)
        self.store = store
        self.max_bundle_bytes = int(max_bundle_bytes)
        self._owns_store = False

    @classmethod
    def open(cls, db_path, root=None, create: bool = False, **kwargs) -> Registry:
        """The registry of the store at `db_path` (which must exist unless `create`), its
        folder `root` or the default one beside the store; close() closes the store."""
        registry = cls(default_root(db_path) if root is None else root,
                       AlertStore(db_path, create=create), **kwargs)
        registry._owns_store = True
        return registry

    def close(self):
        if self._owns_store:
            self.store.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- reading ------------------------------------------------------------------------------

    def _aliases(self, name: str) -> dict:
        rows = self.store.query("SELECT alias, version FROM model_aliases WHERE name = ?",
                                (name,))
        current = {r["alias"]: r["version"] for r in rows}
        return {alias: current.get(alias) for alias in ALIASES}

    def models(self) -> list[dict]:
        """Every model: name, number of versions, latest version, aliases."""
        rows = self.store.query("SELECT name, COUNT(*) AS versions, MAX(version) AS latest,"
                                " MIN(registered_at) AS since FROM model_versions"
                                " GROUP BY name ORDER BY name")
        return [{"name": r["name"], "versions": r["versions"], "latest": r["latest"],
                 "registered_since": r["since"], "aliases": self._aliases(r["name"])}
                for r in rows]

    def versions(self, name: str) -> list[dict]:
        rows = self.store.query("SELECT * FROM model_versions WHERE name = ? ORDER BY version",
                                (check_name(name),))
        if not rows:
            raise RegistryError("unknown_model", f"no model {name!r} in the registry "
                                f"(`fdir models list` names them)")
        return [_version(r) for r in rows]

    def model(self, name: str) -> dict:
        """A model's versions and aliases."""
        return {"name": name, "versions": self.versions(name), "aliases": self._aliases(name)}

    def version(self, name: str, version: int) -> dict:
        rows = self.store.query("SELECT * FROM model_versions WHERE name = ? AND version = ?",
                                (check_name(name), int(version)))
        if not rows:
            known = [v["version"] for v in self.versions(name)]
            raise RegistryError("unknown_version", f"no version {version} of {name!r} "
                                f"(versions: {', '.join(map(str, known))})")
        return _version(rows[0])

    def path(self, name: str, version: int) -> Path:
        """The bundle folder of `name@version`, its card checked against the index."""
        entry = self.version(name, version)
        folder = self.root / "versions" / name / str(entry["version"])
        try:
            card = (folder / bundle.CARD).read_bytes()
        except FileNotFoundError:
            raise bundle.BundleError(f"{folder}: {name}@{version} is in the index but its "
                                     f"files are missing from the registry folder "
                                     f"{self.root}") from None
        if _sha256(card) != entry["card_sha256"]:
            raise bundle.BundleError(f"{folder / bundle.CARD}: sha256 differs from the "
                                     f"index's; the registry folder was changed")
        return folder

    def card(self, name: str, version: int) -> dict:
        return json.loads((self.path(name, version) / bundle.CARD).read_text())

    def load(self, name: str, version: int) -> bundle.Bundle:
        """`name@version`, loaded and checked (card against the index, files against it)."""
        return bundle.load(self.path(name, version))

    def alias_version(self, name: str, alias: str = "production") -> int | None:
        """The version the alias points to (None: nowhere), its files not checked."""
        rows = self.store.query("SELECT version FROM model_aliases WHERE name = ? AND alias = ?",
                                (check_name(name), check_alias(alias)))
        return rows[0]["version"] if rows else None

    def resolve(self, name: str, alias: str = "production") -> tuple[int, Path] | None:
        """(version, bundle folder) the alias points to, or None if it points nowhere."""
        version = self.alias_version(name, alias)
        return None if version is None else (version, self.path(name, version))

    def alias_move_id(self, name: str, alias: str = "production") -> int:
        """The id of the alias's last move (0: never moved); a larger id means it moved."""
        rows = self.store.query("SELECT MAX(id) AS id FROM alias_moves WHERE name = ?"
                                " AND alias = ?", (check_name(name), check_alias(alias)))
        return rows[0]["id"] or 0

    def history(self, name: str, alias: str | None = None) -> list[dict]:
        """Every move of the model's aliases (or of one), oldest first."""
        self.versions(name)
        where, args = "name = ?", [name]
        if alias is not None:
            where, args = where + " AND alias = ?", args + [check_alias(alias)]
        rows = self.store.query(f"SELECT * FROM alias_moves WHERE {where} ORDER BY id", args)
        return [_move(r) for r in rows]

    # --- writing ------------------------------------------------------------------------------

    def register(self, folder, name: str, by: str) -> dict:
        """Vet the bundle folder and store it as the next version of `name`."""
        return self.register_files(read_folder(folder, self.max_bundle_bytes), name, by)

    def register_files(self, files: dict[str, bytes], name: str, by: str) -> dict:
        """Vet a bundle given as {file name: content} and store it as the next version of
        `name`; a refused bundle (RegistryError) leaves the registry as it was."""
        check_name(name)
        by = _text("by", by)
        card = vet(files, self.max_bundle_bytes)
        hashes = {n: _sha256(d) for n, d in files.items()}
        with self.store.transaction() as db:
            number = db.execute("SELECT COALESCE(MAX(version), 0) + 1 AS n FROM model_versions"
                                " WHERE name = ?", (name,)).fetchone()["n"]
            folder = self.root / "versions" / name / str(number)
            try:
                self._write(files, hashes, folder)
                db.execute("INSERT INTO model_versions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                           (name, number, f"{card['name']}@{card['version']}",
                            hashes[bundle.CARD], json.dumps(hashes, sort_keys=True),
                            sum(map(len, files.values())), utc_now(), by))
            except BaseException:
                shutil.rmtree(folder, ignore_errors=True)
                raise
        log.info("registered %s@%d (%s) by %s", name, number,
                 f"{card['name']}@{card['version']}", by)
        return self.version(name, number)

    def _object(self, sha256: str) -> Path:
        return self.root / "objects" / sha256[:2] / sha256

    def _write(self, files: dict[str, bytes], hashes: dict[str, str], folder: Path) -> None:
        for name, data in files.items():
            target = self._object(hashes[name])
            if target.is_file() and _sha256(target.read_bytes()) == hashes[name]:
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(f".{target.name}.partial")
            partial.write_bytes(data)
            partial.chmod(0o444)
            os.replace(partial, target)
        if folder.exists():
            # the number is free in the index: a folder left by a registration that crashed
            log.warning("replacing %s, left by an unfinished registration", folder)
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        for name in files:
            os.link(self._object(hashes[name]), folder / name)

    def move(self, name: str, alias: str, version: int, by: str, reason: str) -> dict:
        """Point `alias` of `name` at `version`; returns the move recorded (or, if it points
        there already, its last move: nothing is recorded)."""
        check_alias(alias)
        by, reason = _text("by", by), _text("reason", reason)
        self.version(name, version)
        self._servable(name, version)
        with self.store.transaction() as db:
            return self._moved(db, name, alias, int(version), by, reason)

    def _servable(self, name: str, version: int) -> None:
        """RegistryError unless `name@version`'s stored copy loads: an alias never moves to a
        version every diagnosis would refuse (files changed in the registry folder)."""
        try:
            self.load(name, version)
        except bundle.BundleError as exc:
            raise RegistryError("corrupt_version", f"{name}@{version} cannot be served: its "
                                f"stored copy does not load ({' '.join(str(exc).split())}); "
                                f"register the bundle again") from None

    def _moved(self, db, name, alias, to_version, by, reason) -> dict:
        current = db.execute("SELECT version, move_id FROM model_aliases WHERE name = ? AND"
                             " alias = ?", (name, alias)).fetchone()
        if current is not None and current["version"] == to_version:
            return _move(db.execute("SELECT * FROM alias_moves WHERE id = ?",
                                    (current["move_id"],)).fetchone())
        move_id = db.execute(
            "INSERT INTO alias_moves (name, alias, from_version, to_version, moved_by, moved_at,"
            " reason) VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING id",
            (name, alias, None if current is None else current["version"], to_version, by,
             utc_now(), reason)).fetchone()["id"]
        if to_version is None:
            db.execute("DELETE FROM model_aliases WHERE name = ? AND alias = ?", (name, alias))
        else:
            db.execute("INSERT INTO model_aliases VALUES (?, ?, ?, ?) ON CONFLICT (name, alias)"
                       " DO UPDATE SET version = excluded.version, move_id = excluded.move_id",
                       (name, alias, to_version, move_id))
        moved = _move(db.execute("SELECT * FROM alias_moves WHERE id = ?",
                                 (move_id,)).fetchone())
        log.info("%s of %s moved from %s to %s by %s: %s", alias, name, moved["from_version"],
                 to_version, by, reason)
        return moved

    def rollback(self, name: str, alias: str, by: str,
                 reason: str = "rollback to the version before") -> dict:
        """Move `alias` back to the version its last move came from."""
        check_alias(alias)
        by, reason = _text("by", by), _text("reason", reason)
        self.versions(name)
        last_sql = ("SELECT * FROM alias_moves WHERE name = ? AND alias = ?"
                    " ORDER BY id DESC LIMIT 1")
        before = self.store.query(last_sql, (name, alias))
        if before and before[0]["from_version"] is not None:
            self._servable(name, before[0]["from_version"])  # outside: it reads the store
        with self.store.transaction() as db:
            last = db.execute(last_sql, (name, alias)).fetchone()
            if last is None or last["from_version"] is None:
                raise RegistryError("no_previous", f"{alias} of {name} has pointed at no "
                                    f"version before this one: nothing to roll back to")
            if not before or last["id"] != before[0]["id"]:
                raise RegistryError("alias_moved", f"{alias} of {name} moved while rolling "
                                    f"back; look at its history and roll back again")
            return self._moved(db, name, alias, last["from_version"], by, reason)

    def clear(self, name: str, alias: str, by: str, reason: str) -> dict:
        """Point `alias` (shadow only) nowhere; the move is recorded with to_version None."""
        check_alias(alias)
        if alias not in CLEARABLE:
            raise RegistryError("cannot_clear", f"{alias} can be moved, not cleared")
        by, reason = _text("by", by), _text("reason", reason)
        self.versions(name)
        with self.store.transaction() as db:
            current = db.execute("SELECT 1 FROM model_aliases WHERE name = ? AND alias = ?",
                                 (name, alias)).fetchone()
            if current is None:
                raise RegistryError("not_set", f"{alias} of {name} points at no version")
            return self._moved(db, name, alias, None, by, reason)
