"""Files that survive faults: atomic writes, self-verifying npz files, output folders that
belong to one run, and a lock against two writers. Imports nothing from quadjax but the
validation primitives, so every layer may use it.

What is promised, and tested (``tests/test_faults.py``):

- **Atomic writes.** Every result is written to a temporary file in the same folder and
  renamed into place (``os.replace`` is atomic on POSIX). A crash, ``kill -9`` or a full
  disk leaves either the old file or the new one, never half of one; a failed write
  removes its temporary file and raises :class:`WriteError` naming the file.
- **Files that verify themselves.** :func:`write_checked_npz` stores, beside the arrays,
  the owner (a hash of the spec the file belongs to) and a SHA-256 of every array's name,
  dtype, shape and bytes. :func:`read_checked_npz` raises :class:`DamagedFile` with the
  reason (truncated, not an npz, checksum, another spec) instead of a zipfile traceback;
  :func:`set_aside` renames such a file (never deletes it) so it can be recomputed.
- **A folder belongs to one run.** :func:`claim_folder` writes ``run.json`` (the command
  and the fields that determine its results) and refuses, naming the differing fields,
  to resume into a folder written by another spec or command unless forced.
- **One writer at a time.** :func:`lock_folder` takes an exclusive ``flock`` on
  ``.quadjax.lock``: a second command on the same folder is refused at once. The kernel
  drops the lock when its holder dies (``kill -9`` included), so a resume never meets a
  stale lock.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import errno
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from quadjax._base.validation import ValidationError, fail

RESULT_SUFFIXES = (".npz", ".csv", ".json", ".png")
MANIFEST = "run.json"
LOCK = ".quadjax.lock"
_OWNER, _CHECKSUM = "__owner__", "__sha256__"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class WriteError(OSError):
    """A result could not be written (disk full, file too large, permissions): nothing
    partial is left; the message names the file."""


class DamagedFile(Exception):
    """A checked npz file that cannot be trusted; ``reason`` says why."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = Path(path), reason


@contextlib.contextmanager
def atomic_path(path, keep_suffix: bool = False):
    """Yield a temporary path beside ``path`` (ending in ``.tmp``, or ``.tmp`` and
    ``path``'s suffix with ``keep_suffix``, for writers that read the format from the
    name); on success rename it onto ``path``. Any failure removes the temporary file; an
    OS error becomes :class:`WriteError`."""
    path = Path(path)
    suffix = ".tmp" + (path.suffix if keep_suffix else "")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.fchmod(fd, 0o666 & ~_umask())  # a result is as readable as any file the user makes
        os.close(fd)
    except OSError as e:
        raise WriteError(e.errno, f"cannot write {path} ({e.strerror})") from None
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and not isinstance(e, WriteError):
            why = e.strerror or str(e)
            raise WriteError(e.errno or errno.EIO, f"cannot write {path} ({why})") from None
        raise


@contextlib.contextmanager
def _durable(path, mode: str = "wb", **kwargs):
    """A file opened at a temporary path beside ``path``, flushed and fsynced, then renamed
    onto ``path`` (:func:`atomic_path`): writers stream into it, nothing is held whole."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def write_bytes(path, data: bytes):
    with _durable(path) as f:
        f.write(data)


def write_text(path, text: str):
    write_bytes(path, text.encode())


class NonFiniteError(ValueError):
    """A number JSON cannot hold (NaN, infinity) was to be written; nothing was written."""


def _non_finite(obj, where: str = ""):
    """The key path and value of the first NaN or infinity in ``obj``, or None."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return where or "the value", obj
    items = (
        obj.items()
        if isinstance(obj, dict)
        else enumerate(obj)
        if isinstance(obj, (list, tuple))
        else ()
    )
    for k, v in items:
        found = _non_finite(
            v,
            f"{where}.{k}"
            if where and isinstance(k, str)
            else f"{where}[{k}]"
            if where
            else str(k),
        )
        if found:
            return found
    return None


def write_json(path, obj):
    """``obj`` as JSON, atomically. A NaN or infinity is refused (:class:`NonFiniteError`
    naming the file and the key) before anything is written: a result that may be
    non-finite is written as null beside a flag that says why."""
    found = _non_finite(obj)
    if found:
        raise NonFiniteError(f"cannot write {path}: {found[0]} is {found[1]}, which JSON "
                             "cannot hold (nothing was written)")  # fmt: skip
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_npz(path, **arrays):
    with _durable(path) as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})  # pyright: ignore[reportArgumentType]


_ROWS_A_WRITE = 65_536


def write_npz_rows(path, name: str, shape: tuple, blocks, **arrays):
    """An npz that ``np.load`` reads as :func:`write_npz`'s, whose array ``name`` (float64,
    ``shape``) is written from ``blocks`` of its rows as they come, never held whole (a
    large sweep's table from its segment files); ``arrays`` beside it, as in
    :func:`write_npz`. Fewer or more rows than ``shape`` say is a ValueError, and nothing
    is written."""
    rows = 0
    with _durable(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        with z.open(f"{name}.npy", "w", force_zip64=True) as entry:
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float64)),
                      "fortran_order": False, "shape": tuple(shape)}  # fmt: skip
            np.lib.format.write_array_header_2_0(entry, header)
            for block in blocks:
                block = np.ascontiguousarray(block, np.float64)
                if block.shape[1:] != tuple(shape[1:]) or rows + len(block) > shape[0]:
                    raise ValueError(f"{path}: rows of shape {block.shape} after {rows} rows "
                                     f"do not fit {name} {tuple(shape)}")  # fmt: skip
                for lo in range(0, len(block), _ROWS_A_WRITE):  # no copy of a large block
                    entry.write(block[lo : lo + _ROWS_A_WRITE].data.cast("B"))
                rows += len(block)
        if rows != shape[0]:
            raise ValueError(f"{path}: {rows} rows for {name} {tuple(shape)}")
        for key, value in arrays.items():
            with z.open(f"{key}.npy", "w", force_zip64=True) as entry:
                np.lib.format.write_array(entry, np.asarray(value), allow_pickle=False)


def write_csv(path, header, rows):
    """A csv of ``header`` and ``rows`` (any iterable of rows, written as it is read)."""
    with _durable(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def save_figure(fig, path, dpi=110):
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_checked_npz(path, owner: str, **arrays):
    """An npz of ``arrays`` that :func:`read_checked_npz` can verify: it also holds
    ``owner`` and the SHA-256 of the arrays."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    extra = {_OWNER: np.asarray(owner), _CHECKSUM: np.asarray(_checksum(arrays))}
    write_npz(path, **arrays, **extra)


def read_checked_npz(path, owner: str) -> dict:
    """The arrays of a file :func:`write_checked_npz` wrote for ``owner``; raises
    :class:`DamagedFile` if it is unreadable, fails its checksum or belongs to another
    owner."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError) as e:
        raise DamagedFile(path, f"unreadable ({type(e).__name__}: {e})") from None
    if _OWNER not in arrays or _CHECKSUM not in arrays:
        raise DamagedFile(path, "no owner or checksum (not written by this version)")
    found, checksum = str(arrays.pop(_OWNER)), str(arrays.pop(_CHECKSUM))
    if _checksum(arrays) != checksum:
        raise DamagedFile(path, "checksum mismatch (the content changed after writing)")
    if found != owner:
        raise DamagedFile(path, f"belongs to another spec ({found}, expected {owner})")
    return arrays


def set_aside(path) -> Path:
    """Rename ``path`` to ``<name>.damaged`` (``.damaged-2``, ... if taken); never deletes."""
    path = Path(path)
    cand, i = path.with_name(path.name + ".damaged"), 1
    while cand.exists():
        i += 1
        cand = path.with_name(f"{path.name}.damaged-{i}")
    os.replace(path, cand)
    return cand


def holds_results(folder) -> bool:
    folder = Path(folder)
    return folder.is_dir() and any(
        p.suffix in RESULT_SUFFIXES for p in folder.iterdir() if p.is_file()
    )


def _mkdir(path: Path):
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValidationError(
            f"out = {str(path)!r}: cannot create the folder ({e.strerror})", "out"
        ) from None


def _free_default(base: Path) -> Path:
    """``base``, or the first of ``base-2``, ``base-3``, ... that holds no results."""
    cand, i = base, 1
    while holds_results(cand):
        i += 1
        cand = base.with_name(f"{base.name}-{i}")
    return cand


def _check_out(out: Path, force: bool):
    if out.exists() and not out.is_dir():
        fail("out", str(out), "a folder, not a file")
    if holds_results(out) and not force:
        raise ValidationError(
            f"out = {str(out)!r} already holds results: expected an empty or new folder "
            "(or force to overwrite)",
            "out",
        )


def prepare_out(out, default: str, force: bool) -> Path:
    """The output folder, created. An explicit ``out`` holding results needs ``force``; the
    default name never collides (``runs/scenario1``, then ``runs/scenario1-2``, ...).
    Commands use :class:`RunFolder`, which also removes the folder if they fail."""
    if out is None:
        cand = _free_default(Path(default))
        _mkdir(cand)
        return cand
    out = Path(out)
    _check_out(out, force)
    _mkdir(out)
    return out


def _plain(obj):
    """``obj`` as JSON gives it back (tuples become lists), for comparisons."""
    return json.loads(json.dumps(obj, sort_keys=True))


def _flatten(d, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def claim_folder(out, command: str, fields: dict, *, resume: bool, force: bool):
    """Record in ``out/run.json`` that ``out`` holds the results of ``command`` with
    ``fields`` (plain JSON: what determines the results). With ``resume``, a folder that
    another command or other fields wrote is refused, naming the differing fields, unless
    ``force``; without ``resume``, :func:`prepare_out` has already refused a folder holding
    results unless ``force``."""
    out = Path(out)
    path = out / MANIFEST
    new = {"command": command, "fields": _plain(fields)}
    if resume and not force:
        where = f"out = {str(out)!r}"
        if path.exists():
            try:
                old = json.loads(path.read_text())
                old_cmd, old_fields = old["command"], old["fields"]
            except (OSError, ValueError, KeyError, TypeError):
                raise ValidationError(f"{where}: its {MANIFEST} is unreadable, so what the "
                                      "folder holds is unknown; give force to replace it",
                                      "out") from None  # fmt: skip
            if old_cmd != command:
                raise ValidationError(f"{where} holds the results of `quadjax {old_cmd}`, "
                                      f"not {command}; give force to replace them", "out")  # fmt: skip
            a, b = _flatten(old_fields), _flatten(new["fields"])
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            if diff:
                shown = "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in diff[:4])
                more = f" (and {len(diff) - 4} more)" if len(diff) > 4 else ""
                raise ValidationError(f"{where} holds a {command} of another spec ({shown}"
                                      f"{more}); give the same options, or force to replace "
                                      "its results", "out")  # fmt: skip
        elif holds_results(out):
            raise ValidationError(f"{where} holds results that no {MANIFEST} describes; "
                                  "give force to replace them", "out")  # fmt: skip
    write_json(path, new)


def _take_lock(path: Path, where: str) -> int:
    """An exclusive ``flock`` on ``path`` (created if absent), or a :class:`ValidationError`
    naming the holder. The lock file may be unlinked by a finishing holder between our open
    and our lock, so a lock on a file no longer at ``path`` is dropped and taken again."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # a folder this user may not write in
            raise ValidationError(f"{where}: cannot write in it ({e.strerror})", "out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ValidationError(f"{where} is in use by another quadjax command (process "
                                  f"{holder}); wait for it or choose another folder",
                                  "out") from None  # fmt: skip
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)


def _clear_temporaries(folder: Path):
    """Remove the temporary files of :func:`atomic_path` that a killed writer left in
    ``folder`` (only under its lock: nothing else can be writing them)."""
    for tmp in folder.rglob(".*.tmp*"):
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def lock_folder(out):
    """Hold an exclusive lock on ``out`` for the block; a second holder is refused at once
    (a :class:`ValidationError` on field ``out`` naming the holder's process id). Once the
    lock is held, temporary files of :func:`atomic_path` left in ``out`` by a killed holder
    are removed: nothing else can be writing them."""
    fd = _take_lock(Path(out) / LOCK, f"out = {str(out)!r}")
    try:
        _clear_temporaries(Path(out))
        yield
    finally:
        os.close(fd)  # releases the lock


def _snapshot(folder: Path) -> dict:
    """Every path under ``folder`` with its modification time (None for a folder)."""
    return {
        q.relative_to(folder): (None if q.is_dir() else q.stat().st_mtime_ns)
        for q in folder.rglob("*")
    }


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


class RunFolder:
    """The output folder of one command, as a transaction: a command that fails leaves the
    folder exactly as it found it.

    Entering it (after the command's inputs have passed) picks the folder
    (:func:`prepare_out`), locks it (:func:`lock_folder`'s lock) and records what it holds
    (:func:`claim_folder`); :attr:`path` is where the command writes. Leaving it:

    - after :meth:`finish` (the command succeeded), the results stay. A ``force`` run into a
      folder that holds results has written beside it (``.NAME.quadjax-new``); the two are
      swapped in one rename, and the old results removed.
    - on any other exit (a refusal, an error, KeyboardInterrupt, a full disk), everything the
      command created is removed, its run.json restored, and the folders it made deleted,
      with one exception: a run that saved progress under one of ``keep`` (a sweep's chunks,
      a tuning checkpoint) keeps that progress and its run.json, so that ``--resume`` can
      continue it; :attr:`kept` says so. A ``force`` run's beside-folder is always removed.
    """

    def __init__(self, out, default: str, command: str, fields: dict, *, force: bool,
                 resume: bool = False, keep: tuple = ()):  # fmt: skip
        self._args = (out, default, command, fields, force, resume)
        self.keep = tuple(keep)
        self.path = self.target = Path(out or default)
        self.staged = self.kept = self._done = False
        self._fd = None

    def __enter__(self) -> RunFolder:
        out, default, command, fields, force, resume = self._args
        target = Path(out) if out is not None else _free_default(Path(default))
        self.target = target
        if out is not None:
            _check_out(target, force or resume)
        self._made = [d for d in (target, *target.parents) if not d.exists()]
        _mkdir(target)
        try:
            self._lock_new = not (target / LOCK).exists()
            self._fd = _take_lock(target / LOCK, f"out = {str(target)!r}")
            _clear_temporaries(target)
            self.staged = force and not resume and holds_results(target)
            if self.staged:
                real = target.resolve()  # "." and "dir/.." have no name of their own
                self.path = real.with_name(f".{real.name}.quadjax-new")
                shutil.rmtree(self.path, ignore_errors=True)  # a killed forced run's
                try:
                    self.path.mkdir()
                except OSError as e:
                    raise WriteError(e.errno or errno.EIO, f"cannot write beside {target}, "
                                     f"where --force writes first ({e.strerror})") from None  # fmt: skip
            else:
                self.path = target
                self._before = _snapshot(target)
                manifest = target / MANIFEST
                self._manifest = manifest.read_bytes() if manifest.is_file() else None
            claim_folder(self.path, command, fields, resume=resume and not self.staged,
                         force=force)  # fmt: skip
        except BaseException:
            self._roll_back()
            raise
        return self

    def finish(self):
        """Mark the command as succeeded: leaving keeps (and, forced, swaps in) its results."""
        self._done = True

    def __exit__(self, exc_type, exc, tb):
        if self._done and exc_type is None:
            self._commit()
        else:
            self._roll_back()
        return False

    def _release(self):
        if self._fd is None:
            return
        if self._lock_new:
            with contextlib.suppress(FileNotFoundError):
                (self.target / LOCK).unlink()  # before the close: see _take_lock
        os.close(self._fd)
        self._fd = None

    def _commit(self):
        if self.staged:
            real = self.target.resolve()
            old = real.with_name(f".{real.name}.quadjax-old")
            shutil.rmtree(old, ignore_errors=True)
            if _exchange(self.path, real):
                os.replace(self.path, old)
            else:
                os.replace(real, old)
                os.replace(self.path, real)
            self.path = self.target
            self._release()
            shutil.rmtree(old, ignore_errors=True)
        else:
            self._release()

    def _progress(self) -> bool:
        """Whether the run saved resumable progress under ``keep`` (new or rewritten files)."""
        for name in self.keep:
            root = self.target / name
            found = [root] if root.is_file() else list(root.rglob("*")) if root.is_dir() else []
            for q in found:
                rel = q.relative_to(self.target)
                if q.is_file() and self._before.get(rel, -1) != q.stat().st_mtime_ns:
                    return True
        return False

    def _roll_back(self):
        if self.staged:
            shutil.rmtree(self.path, ignore_errors=True)
        elif self.target.is_dir() and hasattr(self, "_before"):
            _clear_temporaries(self.target)
            self.kept = self._progress()
            kept = {Path(n) for n in self.keep} | ({Path(MANIFEST)} if self.kept else set())
            for rel in sorted(set(_snapshot(self.target)) - set(self._before), reverse=True):
                if Path(LOCK) == rel or any(k == rel or k in rel.parents for k in kept):
                    continue
                q = self.target / rel
                with contextlib.suppress(OSError):
                    q.rmdir() if q.is_dir() else q.unlink()
            if not self.kept:
                manifest = self.target / MANIFEST
                if self._manifest is not None and (
                    not manifest.is_file() or manifest.read_bytes() != self._manifest
                ):
                    write_bytes(manifest, self._manifest)
        self._release()
        for d in self._made if hasattr(self, "_made") else ():
            with contextlib.suppress(OSError):
                d.rmdir()  # only what this command created, and only if empty
