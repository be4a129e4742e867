"""Atomic writes, content hashes and manifests.

Every artifact is written to a temporary path beside its final one and then
renamed, so a half-written file or folder is never visible. Manifests record
the hashes of a stage's inputs, its parameters and the code version; a stage
whose manifest matches is not recomputed.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import json
import os
import shutil
import subprocess
import uuid
from pathlib import Path
from typing import Any, Iterator

from typing import TYPE_CHECKING

from satp import __version__

if TYPE_CHECKING:  # pyarrow is imported where a Parquet file is written or read: `satp --help` needs none
    import pyarrow as pa


def _tmp_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path; on success rename it onto ``path``.

    Works for files and directories. An existing target is replaced; an existing folder is never
    missing, not even for a moment (:func:`swap_folder`). On an
    exception the temporary path is removed and nothing is visible. An OS
    error that names no file is re-raised naming ``path``, and a full disk
    that a library reports as another exception (polars' ``ComputeError``,
    torch.save's ``RuntimeError``) becomes ``OSError(ENOSPC)`` naming ``path``,
    so the command line says which file and why in one line (exit code 2).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    restore_swapped(path)
    tmp = _tmp_sibling(path)
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            old = swap_folder(tmp, path)
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink(missing_ok=True)
        else:
            os.replace(tmp, path)
    except BaseException as e:
        named = _named_os_error(e, path, tmp)  # before the clean-up frees the space
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        if named is not None:
            raise named from e
        raise


RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Swap the two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system or the
    file system has no such call (then the caller falls back to two renames)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


#: tests set it to exercise the two-rename fallback of :func:`swap_folder` on Linux
_EXCHANGE = _renameat2_exchange


def _swap_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.swap-{uuid.uuid4().hex[:8]}")


def swap_folder(new: str | os.PathLike, dest: str | os.PathLike) -> Path:
    """Put the folder ``new`` at the existing folder ``dest``; return where the old ``dest`` now is (the
    caller removes it). ``dest`` is never missing: on Linux the two are exchanged in one step
    (``renameat2(RENAME_EXCHANGE)``: the old folder ends at ``new``'s path); elsewhere (or on a file system
    without it) the old folder is first renamed to the backup ``.<name>.swap-<hex>`` and the new one then
    renamed into place, and a kill -9 between the two (fault point ``io.swap:aside``) is undone by
    :func:`restore_swapped`, which the next :func:`atomic_path` of ``dest`` and every commit recovery
    (:func:`satp.commit.recover`) run first.
    """
    from satp.faults import point

    new, dest = Path(new), Path(dest)
    if _EXCHANGE(new, dest):
        point("io.swap:exchanged")
        return new
    backup = _swap_sibling(dest)
    dest.rename(backup)
    point("io.swap:aside")
    new.rename(dest)
    return backup


def restore_swapped(path: str | os.PathLike) -> bool:
    """Undo a two-rename folder swap that a kill interrupted (:func:`swap_folder`): ``path`` missing and its
    backup ``.<name>.swap-<hex>`` present -> the backup goes back to ``path``. Backups of a finished swap
    (``path`` present) are removed. True when ``path`` was restored."""
    path = Path(path)
    backups = sorted(path.parent.glob(f".{glob_escape(path.name)}.swap-*")) if path.parent.is_dir() else []
    restored = False
    for b in backups:
        if not path.exists() and not path.is_symlink():
            b.rename(path)
            restored = True
        else:
            shutil.rmtree(b, ignore_errors=True) if b.is_dir() else b.unlink(missing_ok=True)
    return restored


def restore_swapped_in(folder: str | os.PathLike) -> int:
    """:func:`restore_swapped` for every swap backup directly in ``folder``; the count restored."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    names = {p.name.rsplit(".swap-", 1)[0][1:] for p in folder.glob(".*.swap-*")}
    return sum(restore_swapped(folder / n) for n in sorted(names))


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters escaped."""
    import glob

    return glob.escape(name)


_NO_SPACE = ("no space left on device", "os error 28", "errno 28")


def _free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _named_os_error(e: BaseException, path: Path, tmp: Path) -> OSError | None:
    """``e`` as an OSError naming ``path`` when it is an OS error without a file name (or naming a file
    inside the temporary ``tmp``, which vanishes: then the same file under ``path``) or a full disk; else None."""
    if isinstance(e, OSError):
        if e.filename is None and e.errno is not None:
            return OSError(e.errno, e.strerror or str(e), str(path))
        if e.errno is not None and isinstance(e.filename, str) and e.filename.startswith(str(tmp)):
            return OSError(e.errno, e.strerror or str(e), str(path) + e.filename[len(str(tmp)):])
        return None
    if not isinstance(e, Exception):
        return None
    msg = str(e).lower()
    torch_writer = "inline_container" in msg or "pytorchstreamwriter" in msg
    free = _free_bytes(path.parent)
    if any(s in msg for s in _NO_SPACE) or (torch_writer and free is not None and free < 64 << 20):
        return OSError(errno.ENOSPC, f"No space left on device ({type(e).__name__}: {' '.join(str(e).split())})",
                       str(path))
    return None


def clean_stale_tmp(folder: str | os.PathLike) -> int:
    """Remove temporary siblings left by a killed process; return the count."""
    folder = Path(folder)
    if not folder.exists():
        return 0
    n = 0
    for p in folder.rglob(".*.tmp-*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n


def clear_outputs(paths: list[Path]) -> None:
    """Remove what a stage (or an assess step) wrote: folders and files; a symbolic link itself, not what it points
    to; missing ones are fine."""
    for p in paths:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.is_symlink() or p.exists():
            p.unlink()


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as sorted, indented JSON atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text())


def write_parquet(
    table: pa.Table, path: str | os.PathLike, metadata: dict[str, Any] | None = None,
    use_dictionary: bool | list[str] = True, compression: str = "zstd",
) -> None:
    """Write an Arrow table atomically, with provenance in the key-value metadata.

    Deterministic: no timestamps are written, so the same table and metadata
    give byte-identical files. ``use_dictionary`` is passed to
    ``pyarrow.parquet.write_table`` (a list of column names limits dictionary
    encoding to them, much faster for tables of noisy floats), and so is ``compression`` (``"lz4"``:
    about a third less CPU than zstd for a third larger files).
    """
    import pyarrow.parquet as pq

    meta = dict(table.schema.metadata or {})
    if metadata:
        meta.update({k.encode(): json.dumps(v, sort_keys=True, default=str).encode() for k, v in metadata.items()})
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression=compression, write_statistics=True, use_dictionary=use_dictionary)


def read_parquet_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Return the JSON-decoded key-value metadata written by :func:`write_parquet`."""
    import pyarrow.parquet as pq

    raw = pq.read_schema(path).metadata or {}
    out = {}
    for k, v in raw.items():
        key = k.decode()
        if key == "ARROW:schema":
            continue
        try:
            out[key] = json.loads(v)
        except (ValueError, UnicodeDecodeError):
            out[key] = v.decode(errors="replace")
    return out


def file_hash(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def tree_hash(root: str | os.PathLike, pattern: str = "**/*") -> str:
    """SHA-256 over the relative paths and contents of every file under ``root``.

    Hidden files (temporary siblings, manifests starting with '.') are skipped.
    """
    root = Path(root)
    h = hashlib.sha256()
    if root.is_file():
        h.update(file_hash(root).encode())
        return h.hexdigest()
    for p in sorted(root.glob(pattern)):
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts):
            h.update(str(p.relative_to(root)).encode())
            h.update(file_hash(p).encode())
    return h.hexdigest()


def params_hash(params: Any) -> str:
    """SHA-256 of a JSON-serialisable parameter object (key order ignored)."""
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()


def git_commit() -> str:
    """The git commit of the satp source tree, or 'unknown' outside a checkout."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """satp's version plus a hash of its Python sources; stages' cache keys include it.

    Any edit of the package's code therefore invalidates cached stages, so a
    result is never reused across code that could have computed it differently.
    """
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parent
    for p in sorted(pkg.rglob("*.py")):
        h.update(str(p.relative_to(pkg)).encode())
        h.update(p.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


def make_manifest(stage: str, inputs: dict[str, str], params: Any) -> dict[str, Any]:
    """A stage manifest: input hashes, parameters, code version and a combined key."""
    body = {"stage": stage, "inputs": inputs, "params": params, "code_version": code_version()}
    body["key"] = params_hash(body)
    body["git_commit"] = git_commit()
    return body


def manifest_matches(path: str | os.PathLike, manifest: dict[str, Any]) -> bool:
    """True when the manifest at ``path`` exists and has the same key."""
    path = Path(path)
    if not path.exists():
        return False
    try:
        return read_json(path).get("key") == manifest["key"]
    except (ValueError, OSError):
        return False
