"""A bundle folder as one archive, for uploading it to the registry over HTTP: `pack` writes a
tar of the folder's files, `unpack` reads a tar (plain or gzip) or a zip into {file name:
content} without writing anything to disk. Refused (`RegistryError`, reason `bad_archive` or
`too_large`): a path that is absolute or climbs out (`..`), a link (symbolic or hard), a
device, a subfolder other than one top folder holding the whole bundle, a name twice, and
more than `max_bytes` unpacked (counted from the headers before anything is read).
"""

from __future__ import annotations

import io
import stat
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

from fdir.models.vetting import RegistryError

MEDIA_TYPES = {"application/x-tar": "tar", "application/gzip": "tar",
               "application/zip": "zip"}


def pack(folder) -> bytes:
    """A tar of the folder's regular files, flat (no link is followed)."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for entry in sorted(Path(folder).iterdir()):
            if entry.is_symlink() or not entry.is_file():
                raise RegistryError("not_regular", f"{entry}: a bundle holds regular files "
                                    f"only, no link nor folder")
            tar.add(entry, arcname=entry.name, recursive=False)
    return buffer.getvalue()


def _name(raw: str) -> tuple[str, ...]:
    """The parts of a member's path, refusing one that is absolute or climbs out."""
    path = PurePosixPath(raw.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts:
        raise RegistryError("bad_archive", f"{raw!r}: a path outside the bundle (absolute or "
                            f"with '..') is refused")
    return tuple(p for p in path.parts if p != ".")


def _flat(members: list[tuple[tuple[str, ...], bool]]) -> list[str]:
    """File names of (path parts, is a folder) members: the bundle is flat, or wholly in one
    top folder."""
    files = [parts for parts, folder in members if not folder]
    if not files or not all(files):
        raise RegistryError("bad_archive", "the archive holds no file, or one without a name")
    tops = {parts[0] for parts in files}
    strip = 1 if files and len(tops) == 1 and all(len(p) == 2 for p in files) else 0
    for parts, folder in members:
        if folder and len(parts) > strip:
            raise RegistryError("bad_archive", f"{'/'.join(parts)}: a bundle has no subfolder")
    names = []
    for parts in files:
        if len(parts) != 1 + strip:
            raise RegistryError("bad_archive", f"{'/'.join(parts)}: a bundle has no subfolder")
        names.append(parts[-1])
    if len(set(names)) != len(names):
        raise RegistryError("bad_archive", "a file name appears twice in the archive")
    return names


def _grow(total: int, size: int, max_bytes: int) -> int:
    total += size
    if total > max_bytes:
        raise RegistryError("too_large", f"the archive unpacks to more than the {max_bytes} "
                            f"bytes a bundle may hold")
    return total


def _tar(data: bytes, max_bytes: int) -> dict[str, bytes]:
    members, contents, total = [], [], 0
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:*") as tar:
            for member in tar:  # checked one at a time: iterating skips the data read
                parts = _name(member.name)
                if not (member.isfile() or member.isdir()):
                    raise RegistryError("bad_archive", f"{member.name!r}: a link or device; "
                                        f"a bundle holds regular files only")
                members.append((parts, member.isdir()))
                if member.isfile():
                    total = _grow(total, member.size, max_bytes)
                    contents.append(tar.extractfile(member).read())
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise RegistryError("bad_archive", f"not a readable tar archive, plain or gzip "
                            f"({str(exc).splitlines()[-1].strip(' -')})") from None
    return dict(zip(_flat(members), contents))


def _zip(data: bytes, max_bytes: int) -> dict[str, bytes]:
    members, contents, total = [], [], 0
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            infos = archive.infolist()
            for info in infos:
                parts = _name(info.filename)
                mode = info.external_attr >> 16
                if mode and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                    raise RegistryError("bad_archive", f"{info.filename!r}: a link or device; "
                                        f"a bundle holds regular files only")
                members.append((parts, info.is_dir()))
                if not info.is_dir():
                    total = _grow(total, info.file_size, max_bytes)
            contents = [archive.read(info) for info in infos if not info.is_dir()]
    except (zipfile.BadZipFile, RuntimeError, NotImplementedError, EOFError, OSError) as exc:
        raise RegistryError("bad_archive", f"not a readable zip archive ({exc})") from None
    return dict(zip(_flat(members), contents))


def unpack(data: bytes, media_type: str, max_bytes: int) -> dict[str, bytes]:
    """{file name: content} of a bundle archive of `media_type` (one of MEDIA_TYPES)."""
    kind = MEDIA_TYPES[media_type]
    return _tar(data, max_bytes) if kind == "tar" else _zip(data, max_bytes)
