"""Output folders a navdata command owns: atomic writes, an ownership record, a write log, and a lock.

The guarantees every command that writes a dataset relies on:
- **atomic writes**: a file is written under a temporary name beside its target, then renamed over it;
- **ownership**: an output folder carries `.navdata/owner.json`; every file and folder the tool creates in it is
  logged in `.navdata/written.log` *before* it is created, so a kill at any instant leaves nothing unlogged.
  Removal (`--overwrite`, stale shards, temporary files left by a kill) deletes only logged paths, and only inside
  the folder, never through a symbolic link;
- **one run at a time**: `.navdata/lock` is an advisory `fcntl` lock held for the whole run; a dead holder's lock
  is free again, since the kernel drops it with the process.

A test hook makes kill-anywhere testable: with `NAVDATA_KILL_AT_WRITE=N` set, the process kills itself with
SIGKILL at its N-th write point (each atomic write has two: its temporary file complete, then renamed).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import signal
import socket
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

OWNER_DIR = ".navdata"
OWNER_FILE = f"{OWNER_DIR}/owner.json"
WRITTEN_LOG = f"{OWNER_DIR}/written.log"
LOCK_FILE = f"{OWNER_DIR}/lock"
_KILL_ENV = "NAVDATA_KILL_AT_WRITE"
_write_points = 0


class OutputRefused(ValueError):
    """The output folder cannot be used as asked (one line for the user)."""


class OutputBusy(OutputRefused):
    """Another navdata run holds the output folder's lock."""


def _write_point() -> None:
    """Count a write point; the test hook kills the process at the chosen one."""
    global _write_points
    target = os.environ.get(_KILL_ENV)
    if not target:
        return
    _write_points += 1
    if _write_points == int(target):
        os.kill(os.getpid(), signal.SIGKILL)


def _owning_root(path: Path) -> Path | None:
    """The nearest folder above `path` with an ownership record, or None. A symbolic link between that folder and
    `path` is refused: a write must never leave the output through one."""
    chain = []
    for folder in path.parents:
        if (folder / OWNER_FILE).is_file():
            for inner in chain:
                if inner.is_symlink():
                    raise OutputRefused(f"{inner}: is a symbolic link inside the output {folder}; refusing to "
                                        "write through it")
            return folder
        chain.append(folder)
    return None


def _log(root: Path, entries: Iterable[tuple[str, str]]) -> None:
    """Append `(kind, relative path)` lines to the write log in one write (O_APPEND: safe across processes)."""
    text = "".join(f"{kind}\t{rel}\n" for kind, rel in entries)
    if text:
        fd = os.open(root / WRITTEN_LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, text.encode())
        finally:
            os.close(fd)


def claim_path(path: Path, *, tree_pattern: str | None = None) -> None:
    """Log `path` (and the folders that must be created for it) as the tool's before it is written. With
    `tree_pattern`, `path` is a folder whose files matching that regular expression (relative to it) are ours: an
    answer cache whose writer cannot know the log. Outside an owned folder this does nothing."""
    path = Path(path)
    root = _owning_root(path)
    if root is None:
        return
    entries = [("dir", folder.relative_to(root).as_posix()) for folder in reversed(path.parents)
               if folder != root and root in folder.parents and not folder.exists()]
    rel = path.relative_to(root).as_posix()
    entries.append(("tree", f"{rel}\t{tree_pattern}") if tree_pattern else ("file", rel))
    _log(root, entries)
    if tree_pattern is None:
        path.parent.mkdir(parents=True, exist_ok=True)


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it replaces `path` in one rename.

    The temporary name carries host and pid: on storage shared by several machines, a unit that Ray runs again
    elsewhere while a lost node still runs it never writes into the other's temporary file."""
    claim_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{socket.gethostname()}-{os.getpid()}")
    try:
        yield tmp
        _write_point()
        os.replace(tmp, path)
        _write_point()
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_text_capped(path: Path, limit: int) -> str:
    """A UTF-8 text file of at most `limit` bytes; a larger one (or a device) is a ValueError, never read whole."""
    with Path(path).open("rb") as f:
        raw = f.read(limit + 1)
    if len(raw) > limit:
        raise ValueError(f"{path}: larger than {limit} bytes")
    return raw.decode("utf-8")


def parse_json(text: str) -> Any:
    """`json.loads`, where nesting too deep for the parser is a JSONDecodeError like any other bad JSON."""
    try:
        return json.loads(text)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", text[:64], 0) from None


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------------------------
# What the tool wrote, and removing it (and nothing else)


def _temp_name(name: str) -> re.Pattern[str]:
    """The temporary names `atomic_path` (and the answer cache) may leave beside a file called `name`."""
    return re.compile(rf"\.{re.escape(name)}\.tmp-.+")


def _written(root: Path) -> tuple[list[str], list[str], list[tuple[str, str]]]:
    """Logged files, folders and pattern trees, each once, in the order first logged."""
    files: dict[str, None] = {}
    dirs: dict[str, None] = {}
    trees: dict[tuple[str, str], None] = {}
    try:
        lines = (root / WRITTEN_LOG).read_text().splitlines()
    except FileNotFoundError:
        lines = []
    for line in lines:
        kind, _, rest = line.partition("\t")
        if kind == "file":
            files[rest] = None
        elif kind == "dir":
            dirs[rest] = None
        elif kind == "tree":
            rel, _, pattern = rest.partition("\t")
            trees[(rel, pattern)] = None
    return list(files), list(dirs), list(trees)


def _inside(root: Path, rel: str) -> Path | None:
    """`root/rel` if it stays inside `root` with no symbolic link on the way (the last part included)."""
    if not rel or rel.startswith("/") or ".." in Path(rel).parts:
        return None
    path = root
    for part in Path(rel).parts:
        path = path / part
        if path.is_symlink():
            return None
    return path


def _unlink_file(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        if path.is_file() and not path.is_symlink():
            path.unlink()


def remove_temporaries(root: Path) -> int:
    """Delete every temporary file a write the tool logged may have left (a kill between write and rename)."""
    files, _, trees = _written(root)
    removed = 0
    by_folder: dict[str, set[str]] = {}
    for rel in files:
        folder, _, name = rel.rpartition("/")
        by_folder.setdefault(folder, set()).add(name)
    for folder, names in by_folder.items():
        directory = _inside(root, folder) if folder else root
        if directory is None or not directory.is_dir():
            continue
        patterns = [_temp_name(n) for n in names]
        for entry in os.scandir(directory):
            if entry.name.startswith(".") and any(p.fullmatch(entry.name) for p in patterns):
                _unlink_file(Path(entry.path))
                removed += 1
    for rel, pattern in trees:
        for path in _tree_files(root, rel, pattern):
            if ".tmp-" in path.name:
                _unlink_file(path)
                removed += 1
    return removed


def _tree_files(root: Path, rel: str, pattern: str) -> Iterator[Path]:
    top = _inside(root, rel)
    if top is None or not top.is_dir():
        return
    regex = re.compile(pattern)
    for folder, subdirs, names in os.walk(top):  # os.walk does not follow links to folders
        subdirs[:] = [d for d in subdirs if not (Path(folder) / d).is_symlink()]
        for name in names:
            path = Path(folder) / name
            if regex.fullmatch(path.relative_to(top).as_posix()):
                yield path


def remove_written(root: Path, *, under: str = "", keep: Iterable[Path] = ()) -> None:
    """Delete what the write log says the tool wrote in `root` (only below `under`, if given), except `keep`;
    then the folders it created, where empty. Files the tool did not write stay, and so do their folders."""
    files, dirs, trees = _written(root)
    kept = {Path(p) for p in keep}
    prefix = f"{under.rstrip('/')}/" if under else ""
    for rel in files:
        if rel.startswith(prefix) and (path := _inside(root, rel)) is not None and path not in kept:
            _unlink_file(path)
            for entry in _siblings(path):
                _unlink_file(entry)
    for rel, pattern in trees:
        if (rel + "/").startswith(prefix):
            for path in list(_tree_files(root, rel, pattern)):
                _unlink_file(path)
    for rel in sorted({rel for rel, _ in trees if (rel + "/").startswith(prefix)}, key=len, reverse=True):
        _remove_empty_tree(root, rel)
    for rel in sorted(dirs, key=lambda d: d.count("/"), reverse=True):
        if (rel + "/").startswith(prefix) and (path := _inside(root, rel)) is not None:
            with contextlib.suppress(OSError):
                path.rmdir()  # only if empty: a user's file keeps its folder


def _siblings(path: Path) -> Iterator[Path]:
    """Temporary files left beside `path`."""
    pattern = _temp_name(path.name)
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for entry in os.scandir(path.parent):
            if pattern.fullmatch(entry.name):
                yield Path(entry.path)


def _remove_empty_tree(root: Path, rel: str) -> None:
    top = _inside(root, rel)
    if top is None or not top.is_dir():
        return
    for folder, _, _ in sorted(os.walk(top), key=lambda w: len(w[0]), reverse=True):
        if not Path(folder).is_symlink():
            with contextlib.suppress(OSError):
                Path(folder).rmdir()


# ---------------------------------------------------------------------------------------------------------------
# Claiming an output folder


def _first_file(out: Path, limit: int = 10_000) -> Path:
    """A file somewhere in `out` (else its first entry), to name in a refusal; the search is bounded."""
    for seen, (folder, subdirs, names) in enumerate(os.walk(out)):
        subdirs.sort()
        if names:
            return Path(folder) / sorted(names)[0]
        if seen > limit:
            break
    return sorted(out.iterdir())[0]


class OwnedOutput:
    """An output folder claimed by one run of a command: ownership record written, lock held until `release`."""

    def __init__(self, root: Path, command: str, lock: IO[str], created: bool, fresh: bool,
                 record: dict[str, Any]) -> None:
        self.root, self.command, self.record = root, command, record
        self.created = created  # this run made the folder
        self.fresh = fresh  # this run wrote its ownership record: the folder was new or empty
        self._lock = lock

    def release(self) -> None:
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def reset(self, command: str) -> None:
        """Remove everything the tool wrote here (`--overwrite`) and record that `command` now owns the folder."""
        remove_written(self.root)
        (self.root / WRITTEN_LOG).unlink(missing_ok=True)
        self.command, self.record = command, {"tool": "navdata", "command": command}
        _write_record(self.root, self.record)

    def discard(self) -> None:
        """Undo a run that found the folder new or empty and produced nothing: remove what it wrote, the record,
        and the folder if it made it."""
        remove_written(self.root)
        self.release()
        for name in (WRITTEN_LOG, LOCK_FILE, OWNER_FILE):
            (self.root / name).unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            (self.root / OWNER_DIR).rmdir()
            if self.created:
                self.root.rmdir()

    def __enter__(self) -> OwnedOutput:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def _write_record(out: Path, record: dict[str, Any]) -> None:
    staged = out / OWNER_DIR / f".owner.json.tmp-{os.getpid()}"
    staged.write_text(json.dumps(record, sort_keys=True) + "\n")
    os.replace(staged, out / OWNER_FILE)  # a kill never leaves a half-written record


def read_owner(out: Path) -> dict[str, Any] | None:
    try:
        record = json.loads((out / OWNER_FILE).read_text())
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and record.get("tool") == "navdata" else None


def claim_output(out: Path, command: str, *, subfolders: Iterable[str] = ()) -> OwnedOutput:
    """Take `out` for one run of `command`: refuse a file, a non-empty folder navdata did not write (naming a file
    in it), a symbolic link where the tool writes a subfolder, or a folder another run holds; create it when
    missing, write the ownership record and hold the lock. The caller decides what a record of another command or
    recipe means."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputRefused(f"{out}: exists and is not a directory")
    for name in (OWNER_DIR, *subfolders):
        if (out / name).is_symlink():
            raise OutputRefused(f"{out / name}: is a symbolic link; navdata writes only inside {out}, never "
                                "through a link (replace it with a real folder)")
    record = read_owner(out) if out.exists() else None
    if out.exists() and record is None and any(out.iterdir()):
        found = _first_file(out)
        raise OutputRefused(f"{out}: not empty and not written by navdata (it holds {found}); choose an empty or "
                            "new --out (--overwrite replaces only what navdata wrote)")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    (out / OWNER_DIR).mkdir(exist_ok=True)
    lock = open(out / LOCK_FILE, "a+")  # noqa: SIM115 - held open for the whole run
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as error:
        lock.seek(0)
        holder = lock.read().strip() or "unknown"
        lock.close()
        if error.errno in (errno.EAGAIN, errno.EACCES):
            raise OutputBusy(f"another navdata run holds {out} (pid {holder})") from None
        raise
    lock.seek(0)
    lock.truncate()
    lock.write(str(os.getpid()))
    lock.flush()
    fresh = record is None
    if record is None:
        record = {"tool": "navdata", "command": command}
        _write_record(out, record)
    return OwnedOutput(out, command, lock, created, fresh, record)


def claim_replaceable(out: Path, command: str, outputs: Iterable[str], *, subfolders: Iterable[str] = (),
                      overwrite: bool = False) -> OwnedOutput:
    """`claim_output` for a command that writes its whole output in one go (no resume): a folder holding an
    earlier output (any of `outputs`, or another command's record) is refused unless `overwrite`, which removes
    what navdata wrote there first."""
    owned = claim_output(out, command, subfolders=subfolders)
    earlier = [name for name in outputs if (out / name).exists()]
    if earlier or owned.record.get("command") != command:
        if not overwrite:
            owned.release()
            raise OutputRefused(f"{out}: holds an earlier navdata output ({', '.join(earlier) or 'another command'})"
                                "; choose an empty --out or pass --overwrite (which replaces only what navdata "
                                "wrote)")
        owned.reset(command)
    return owned
