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
import errno
import fcntl
import hashlib
import io
import json
import os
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


def write_bytes(path, data: bytes):
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text(path, text: str):
    write_bytes(path, text.encode())


def write_json(path, obj):
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write_npz(path, **arrays):
    write_bytes(path, _npz_bytes({k: np.asarray(v) for k, v in arrays.items()}))


def write_csv(path, header, rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text(path, buf.getvalue())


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
    write_bytes(path, _npz_bytes({**arrays, **extra}))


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


def prepare_out(out, default: str, force: bool) -> Path:
    """The output folder. An explicit ``out`` holding results needs ``force``; the default
    name never collides (``runs/scenario1``, then ``runs/scenario1-2``, ...)."""
    if out is None:
        base = Path(default)
        cand, i = base, 1
        while holds_results(cand):
            i += 1
            cand = base.with_name(f"{base.name}-{i}")
        _mkdir(cand)
        return cand
    out = Path(out)
    if out.exists() and not out.is_dir():
        fail("out", str(out), "a folder, not a file")
    if holds_results(out) and not force:
        raise ValidationError(
            f"out = {str(out)!r} already holds results: expected an empty or new folder "
            "(or force to overwrite)",
            "out",
        )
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


@contextlib.contextmanager
def lock_folder(out):
    """Hold an exclusive lock on ``out`` for the block; a second holder is refused at once
    (a :class:`ValidationError` on field ``out`` naming the holder's process id). Once the
    lock is held, temporary files of :func:`atomic_path` left in ``out`` by a killed holder
    are removed: nothing else can be writing them."""
    path = Path(out) / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise ValidationError(f"out = {str(out)!r} is in use by another quadjax command "
                                  f"(process {holder}); wait for it or choose another folder",
                                  "out") from None  # fmt: skip
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        for tmp in Path(out).rglob(".*.tmp*"):  # a killed holder's unfinished writes
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        yield
    finally:
        os.close(fd)  # releases the lock
