"""Which files of an output folder are ours, and how a stage replaces them as one.

Every stage folder ers writes (frames/, windows/, intent/, sets/, metrics/, report/, a bench
folder, a run folder) holds a manifest, `.ers-manifest.json`: the stage that wrote it, every file
it wrote with its size and SHA-256, and the run it belongs to. The
rules (docs/architecture.md, "Outputs"):

- A stage removes or replaces only files its previous manifest lists. Dot-files and any other
  entry are foreign and are kept as they are.
- A non-empty folder that is not a previous output of the same stage is refused (`UsageError`,
  exit 2) unless `force` is given; then the stage writes beside the foreign entries (replacing
  only entries of the same names as its own files).
- A symlinked output folder is followed: its target is updated, the link stays.
- The new files are staged in a hidden folder beside the target, with hard links to the foreign
  entries, and the two folders are exchanged in one `renameat2(RENAME_EXCHANGE)`; a reader sees
  the old folder or the new one, never a mix. Where links or the exchange are impossible, the
  files are renamed in one by one with the manifest removed first and written last: the manifest
  is then the commit point, and `verify` refuses the folder in between.
- One writer per folder: an fcntl lock beside the target; a second writer gets a `UsageError`.
- Our own temporary names beside and inside the target, left by a killed run, are removed by the
  next run of that stage.

`ERS_FAULT=rename:N` (or `fsync:N`) makes the process exit at once, like kill -9, at the Nth
rename (fsync) done here; the fault tests use it to prove that every kill point leaves the
previous output whole.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import fcntl
import hashlib
import json
import logging
import mmap
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipelines.errors import InputError, UsageError

MANIFEST = ".ers-manifest.json"
FORMAT = "ers-output"
FORMAT_VERSION = 1

#: The run id stamped on every manifest written inside `ers run` (None outside it).
_RUN: contextvars.ContextVar[str | None] = contextvars.ContextVar("ers_run", default=None)
#: The inputs and settings hash `ers run` records on the manifest of the stage it is running.
_LINEAGE: contextvars.ContextVar[tuple[dict[str, Any], str | None] | None] = \
    contextvars.ContextVar("ers_lineage", default=None)

log = logging.getLogger("ers")


# ---------------------------------------------------------------------------------------------
# fault injection (tests only)


class _Faults:
    """`ERS_FAULT=KIND:N` exits at the Nth point of KIND; `ERS_SNAPSHOT=FOLDER=INTO` copies
    FOLDER to INTO/NNN-KIND at every point, as a kill there would leave it (nothing but names
    changes between points, and the copy is taken before the point's own syscall)."""

    def __init__(self) -> None:
        spec = os.environ.get("ERS_FAULT", "")
        self.kind, _, n = spec.partition(":")
        self.at = int(n) if n.isdigit() else 0
        self.seen = 0
        folder, _, into = os.environ.get("ERS_SNAPSHOT", "").partition("=")
        self.snapshot = (Path(folder), Path(into)) if folder and into else None
        self.points = 0

    def point(self, kind: str) -> None:
        if self.snapshot is not None:
            self.points += 1
            folder, into = self.snapshot
            if folder.is_dir():
                shutil.copytree(folder, into / f"{self.points:03d}-{kind}", symlinks=True)
        if self.at and kind == self.kind:
            self.seen += 1
            if self.seen == self.at:
                os._exit(137)


_FAULTS = _Faults()


def fault_point(kind: str) -> None:
    """A named kill point for the fault tests (`ERS_FAULT=stage:N`: after the Nth stage)."""
    _FAULTS.point(kind)


def _rename(src: Path, dst: Path) -> None:
    _FAULTS.point("rename")
    os.replace(src, dst)


def _fsync_dir(path: Path) -> None:
    _FAULTS.point("fsync")
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(fh) -> None:
    """fsync an open file (a fault point for the tests)."""
    _FAULTS.point("fsync")
    os.fsync(fh.fileno())


def seal(fd: int, digest: bool) -> str | None:
    """fsync the file just written at `fd` (a fault point) and, when `digest` (a file that a
    manifest will list), return its SHA-256, taken from the page cache on a second thread
    while the disk flushes: the hash costs no time of its own and covers the bytes as they
    are in the file."""
    _FAULTS.point("fsync")
    if not digest:
        os.fsync(fd)
        return None
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:  # hashlib and fsync both release the GIL
        sha = pool.submit(_fd_sha256, fd)
        os.fsync(fd)
        return sha.result()


def _fd_sha256(fd: int) -> str:
    if not os.fstat(fd).st_size:
        return hashlib.sha256().hexdigest()
    with mmap.mmap(fd, 0, access=mmap.ACCESS_READ) as mm:
        return hashlib.sha256(mm).hexdigest()


# ---------------------------------------------------------------------------------------------
# manifests


def file_digest(path: Path) -> dict[str, Any]:
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if not size:
            return {"size": 0, "sha256": hashlib.sha256().hexdigest()}
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            return {"size": size, "sha256": hashlib.sha256(mm).hexdigest()}


#: SHA-256 of the files this process wrote into stage folders, by identity: hashed during
#: their fsync (`seal`, from `contracts`), so the commit need not read them back.
_WRITTEN: dict[tuple, dict[str, Any]] = {}


#: The staging folders of the `Output.update` blocks now open: a file written inside one is
#: listed on a manifest, so its writer takes its SHA-256 (`staged`); a bare file is not hashed.
_STAGES: set[str] = set()


def staged(path: str | Path) -> bool:
    """Whether `path` lies in a staging folder (a manifest will list it)."""
    path = os.path.abspath(path)
    return any(path.startswith(stage + os.sep) for stage in _STAGES)


def remember_digest(path: str | Path, sha256: str) -> None:
    """Record the SHA-256 of a file just written (as it is now) for the manifest."""
    st = os.stat(path)
    _WRITTEN[tuple(_identity(st))] = {"size": st.st_size, "sha256": sha256}


def _digest(path: Path) -> dict[str, Any]:
    """`file_digest`, taken from `remember_digest` when the file is the one written then."""
    st = path.stat()
    known = _WRITTEN.pop(tuple(_identity(st)), None)
    return {**(known or file_digest(path)), "stat": _identity(st)}


def _identity(st: os.stat_result) -> list[int]:
    """Which file this is and when it last changed: device, inode, size, mtime and ctime (ns).

    A file that still has the identity recorded when it was written is that very file,
    unchanged since (any write moves its ctime, which no user call can set back; a copy or
    another run's file is another inode)."""
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def content_id(files: dict[str, dict[str, Any]]) -> str:
    """The id of a folder's content: a SHA-256 over its files' names, sizes and hashes (two
    writes of the same bytes share it, so an identical rerun does not look like another one)."""
    doc = {n: [f.get("size"), f.get("sha256")] for n, f in sorted(files.items())}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def read_manifest(folder: str | Path) -> dict[str, Any] | None:
    """The manifest of `folder`, None when it has none; a damaged one is an `InputError`."""
    path = Path(folder) / MANIFEST
    try:
        doc = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise InputError(f"unreadable output manifest ({type(exc).__name__})", file=path) from None
    if (not isinstance(doc, dict) or doc.get("format") != FORMAT
            or not isinstance(doc.get("files"), dict) or not isinstance(doc.get("stage"), str)):
        raise InputError("not an ers output manifest", file=path)
    return doc


def _listed(folder: Path, manifest: dict[str, Any]) -> list[str]:
    """The manifest's file names, refusing any that would leave the folder."""
    names = []
    for name in manifest["files"]:
        parts = Path(name).parts
        if not isinstance(name, str) or not parts or Path(name).is_absolute() or ".." in parts:
            raise InputError(f"manifest lists a path outside the folder: {name!r}",
                             file=folder / MANIFEST)
        names.append(name)
    return names


def verify(folder: str | Path, names: list[str] | None = None) -> dict[str, Any] | None:
    """Check that the files of `folder` (or only `names`) are those its manifest lists.

    Returns the manifest (None for a folder without one: made by hand or by an older ers, and
    read as it is). A file missing, of another size or another hash is an `InputError`: the
    folder is damaged, half written by a run that was killed, or mixed from two runs. A file
    that still has the identity (`_identity`) recorded when it was written is not hashed again:
    it is the file written then, and the page checksums of a Parquet file still catch damage
    to its bytes (`verified` tells the reader which files were hashed).
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None:
        if _incomplete(folder):
            raise InputError("output folder is incomplete (a stage was interrupted while "
                             "writing it); rerun the stage", file=folder)
        return None
    listed = _listed(folder, manifest)
    for name in listed if names is None else [n for n in names if n in manifest["files"]]:
        want = manifest["files"][name]
        path = folder / name
        try:
            st = path.stat()
            key = (str(path.absolute()), st.st_ino, st.st_size, st.st_mtime_ns,
                   want.get("sha256"))
        except OSError:
            key = None
        if key in _VERIFIED:
            continue
        if key is not None and want.get("stat") == _identity(st) and path.is_file():
            continue
        if not path.is_file():
            raise InputError(f"{name} listed in the folder's manifest is missing (damaged or "
                             f"interrupted output; rerun `ers {manifest['stage']}`)", file=folder)
        got = file_digest(path)
        if got["size"] != want.get("size") or got["sha256"] != want.get("sha256"):
            raise InputError(f"{name} does not match the folder's manifest (changed, damaged "
                             f"or from another run; rerun `ers {manifest['stage']}`)",
                             file=folder)
        _VERIFIED.add(key)
    return manifest


_VERIFIED: set[tuple] = set()  # files already hashed by this process, by identity and mtime


def verified(path: str | Path) -> bool:
    """Whether `path`, as it is now, matched its manifest's SHA-256 in this process."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return False
    return any(k is not None and k[:4] == (str(path.absolute()), st.st_ino, st.st_size,
                                          st.st_mtime_ns) for k in _VERIFIED)


def verify_path(path: str | Path) -> None:
    """`verify` for a reader given a folder, or one file inside a folder with a manifest."""
    path = Path(path)
    if path.is_dir():
        verify(path)
    elif (path.parent / MANIFEST).is_file() or (path.parent / _PENDING).is_file():
        verify(path.parent, [path.name])


_PENDING = ".ers-manifest.pending"


def _incomplete(folder: Path) -> bool:
    return (folder / _PENDING).exists()


# ---------------------------------------------------------------------------------------------
# writing a stage folder


@dataclass
class Output:
    """A claimed output folder: locked, checked, cleaned; `update()` writes it as one."""

    dest: Path  # the real folder (symlinks resolved)
    stage: str
    force: bool = False
    keep_ours: bool = False  # keep our previous files that this update does not rewrite
    previous: dict[str, Any] | None = None
    started: float = field(default_factory=time.time)
    inputs: dict[str, Any] | None = None  # lineage of the inputs (role -> entry), see `lineage`
    _lock: int | None = None

    @contextlib.contextmanager
    def update(self) -> Iterator[Path]:
        """A staging folder; when the block succeeds its files become the folder's content."""
        stage = Path(tempfile.mkdtemp(prefix=f".{self.dest.name}.new-", dir=self.dest.parent))
        _STAGES.add(os.path.abspath(stage))
        try:
            yield stage
            self._commit(stage)
        finally:
            _STAGES.discard(os.path.abspath(stage))
            shutil.rmtree(stage, ignore_errors=True)

    # -- commit -------------------------------------------------------------------------------

    def _ours(self) -> set[str]:
        return set(_listed(self.dest, self.previous)) if self.previous else set()

    def _commit(self, stage: Path) -> None:
        new = sorted(str(p.relative_to(stage)) for p in stage.rglob("*")
                     if not p.is_dir() or p.is_symlink())
        ours = self._ours()
        files = {n: _digest(stage / n) for n in new}
        carried: list[str] = []
        if self.keep_ours and self.dest.is_dir():
            carried = sorted(n for n in ours if n not in files and (self.dest / n).is_file())
            files.update({n: self.previous["files"][n] for n in carried})
        recorded, settings = _LINEAGE.get() or (None, None)
        inputs = self.inputs if self.inputs is not None else recorded
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "stage": self.stage,
               "run": _RUN.get(), "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "complete": True, "id": content_id(files), "inputs": inputs or {},
               "settings": settings, "files": dict(sorted(files.items()))}
        _write_json(stage / MANIFEST, doc)
        _chmod_tree(stage)
        self.previous = doc  # a second update() in the same claim builds on this one
        if not self.dest.is_dir():
            _fsync_dir(stage)
            _rename(stage, self.dest)
            _fsync_dir(self.dest.parent)
            return
        try:
            self._carry(self.dest, stage, "", ours - set(carried))
        except OSError:
            return self._commit_in_place(stage, ours, new)
        _fsync_dir(stage)
        if not _exchange(stage, self.dest):
            return self._commit_in_place(stage, ours, new)
        _fsync_dir(self.dest.parent)

    def _carry(self, src: Path, stage: Path, prefix: str, drop: set[str]) -> None:
        """Hard-link into `stage` every entry of `src` that is not one of our files to drop."""
        for p in sorted(src.iterdir()):
            rel = prefix + p.name
            if not prefix and (p.name in (MANIFEST, _PENDING) or _is_litter(p.name)):
                continue
            target = stage / p.name
            if p.is_dir() and not p.is_symlink():
                if target.is_dir() or any(d.startswith(rel + "/") for d in drop):
                    target.mkdir(exist_ok=True)
                    self._carry(p, target, rel + "/", drop)
                elif not os.path.lexists(target):
                    shutil.copytree(p, target, symlinks=True, copy_function=os.link)
                continue
            if rel in drop:
                continue
            if os.path.lexists(target):
                if self.force:
                    continue  # --force: our file replaces the foreign one of the same name
                raise UsageError(f"{self.dest}: {rel} is not a file of `ers {self.stage}` but "
                                 f"has the name of one; move it away or pass --force")
            if p.is_symlink():
                os.symlink(os.readlink(p), target)
            else:
                os.link(p, target, follow_symlinks=False)

    def _commit_in_place(self, stage: Path, ours: set[str], new: list[str]) -> None:
        """Fallback (no hard links or no exchange): rename our files in one by one, between a
        pending marker and the manifest, which commits the update."""
        dest = self.dest
        _write_json(dest / _PENDING, {"stage": self.stage, "files": sorted(ours | set(new))})
        (dest / MANIFEST).unlink(missing_ok=True)
        _fsync_dir(dest)
        keep = set(new) | set(json.loads((stage / MANIFEST).read_text())["files"])
        for name in sorted(ours - keep):
            p = dest / name
            if p.is_file() or p.is_symlink():
                p.unlink()
        for name in new:
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            _rename(stage / name, dest / name)
        _rename(stage / MANIFEST, dest / MANIFEST)
        (dest / _PENDING).unlink(missing_ok=True)
        _fsync_dir(dest)

    def release(self) -> None:
        if self._lock is not None:
            with contextlib.suppress(OSError):
                os.unlink(_lock_path(self.dest))
            os.close(self._lock)
            self._lock = None


@contextlib.contextmanager
def target(dest: str | Path | Output, stage: str, *, force: bool = False, **kw: Any
           ) -> Iterator[Output]:
    """`dest` itself when the caller already claimed it, else a claim held for the block."""
    if isinstance(dest, Output):
        yield dest
        return
    with claim(dest, stage, force=force, **kw) as out:
        yield out


@contextlib.contextmanager
def claim(dest: str | Path, stage: str, *, force: bool = False, keep_ours: bool = False,
          inputs: dict[str, str | Path | None] | None = None, accept_mismatch: bool = False
          ) -> Iterator[Output]:
    """Lock `dest` for `stage`, refuse it if it holds files that are not ours, clean our litter.

    Hold the claim for the whole stage (so a refusal comes before the work, and a second writer
    is turned away at once); write with `Output.update()`. `inputs` (role -> the folder or file
    the stage reads) are checked to come from one chain of stages (`lineage`) and recorded on
    the new manifest.
    """
    out = _prepare(Path(dest), stage, force, keep_ours)
    try:
        if inputs is not None:
            out.inputs = lineage(inputs, accept=accept_mismatch)
        yield out
    finally:
        out.release()


def _prepare(dest: Path, stage: str, force: bool, keep_ours: bool) -> Output:
    if dest.is_symlink():
        dest = Path(os.path.realpath(dest))
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"{dest}: exists and is not a folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    out = Output(dest.absolute(), stage, force, keep_ours)
    out._lock = _lock(out.dest)
    try:
        _clean_litter(out.dest, out.started)
        out.previous = _previous(out.dest, stage, force)
    except BaseException:
        out.release()
        raise
    return out


def _previous(dest: Path, stage: str, force: bool) -> dict[str, Any] | None:
    """The previous manifest of `stage` in `dest`; refuses a folder that is not ours."""
    if not dest.is_dir():
        return None
    try:
        manifest = read_manifest(dest)
    except InputError:
        if not force:
            raise UsageError(f"{dest}: its {MANIFEST} is damaged; choose another folder or "
                             f"pass --force") from None
        manifest = None
    if manifest is None and (dest / _PENDING).is_file():
        # an in-place update was interrupted: the pending marker names the files of ours
        try:
            pending = json.loads((dest / _PENDING).read_text())
            if pending.get("stage") == stage:
                manifest = {"stage": stage, "files": {n: {} for n in pending["files"]}}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
    if manifest is not None and manifest["stage"] == stage:
        return manifest
    if force:
        return None
    if manifest is not None:
        raise UsageError(f"{dest}: refusing to write `ers {stage}` output there: it is the "
                         f"output of `ers {manifest['stage']}`; choose another folder or pass "
                         f"--force")
    entries = sorted(p.name for p in dest.iterdir()
                     if p.name != _PENDING and not _is_litter(p.name))
    if entries:
        raise UsageError(f"{dest}: refusing to write `ers {stage}` output into a non-empty "
                         f"folder of files ers did not write (first: {entries[0]}); choose "
                         f"another folder or pass --force")
    return None


def _lock_path(dest: Path) -> Path:
    return dest.parent / f".{dest.name}.lock"


def _lock(dest: Path) -> int:
    """An fcntl lock on `.NAME.lock` beside `dest`, removed again on release.

    A holder unlinks the file before it lets go, so a lock won on a file that is no longer at
    the path is stale and is taken again on the new file."""
    path = _lock_path(dest)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise UsageError(f"{dest}: another ers process is writing this folder (lock "
                                 f"{path}); wait for it to finish or choose another folder"
                                 ) from None
            raise
        held = os.fstat(fd)
        try:
            now = os.stat(path)
        except FileNotFoundError:
            now = None
        if now is not None and (now.st_ino, now.st_dev) == (held.st_ino, held.st_dev):
            return fd
        os.close(fd)


#: Temporary names of ours: staging folders beside the target (`.NAME.new-*`, ingest's
#: `.NAME.ingest-*`, the older report's `.NAME.*.tmp|.old`), and atomic-write temporaries
#: (`.FILE.XXXXXXXX.tmp`) and bench staging folders inside it.
def _is_litter(name: str) -> bool:
    return bool(_INSIDE.fullmatch(name))


_INSIDE = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp|\.staging-[a-z0-9_]{8}|\.ers-manifest\.json\."
                     r"[a-z0-9_]{8}\.tmp")


def _beside(dest_name: str) -> re.Pattern:
    n = re.escape(dest_name)
    return re.compile(rf"\.{n}\.(new|ingest|old)-[a-z0-9_]{{8}}|\.{n}\.[a-z0-9_]{{8}}\.(tmp|old)")


def _clean_litter(dest: Path, before: float) -> None:
    """Remove our own temporaries older than this run (we hold the lock: no one else's)."""
    beside = _beside(dest.name)
    places = [(dest.parent, beside)]
    if dest.is_dir():
        places.append((dest, _INSIDE))
    for folder, pattern in places:
        for p in folder.iterdir():
            if not pattern.fullmatch(p.name):
                continue
            try:
                if p.lstat().st_mtime >= before:
                    continue
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
            except OSError:
                pass


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
        fh.flush()
        fsync_file(fh)


def _mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _chmod_tree(stage: Path) -> None:
    """mkdtemp makes the stage private; outputs get the modes a plain mkdir would give."""
    os.chmod(stage, 0o777 & ~_mode())


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders in one `renameat2(RENAME_EXCHANGE)` (False where impossible)."""
    if sys.platform != "linux":
        return False
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    _FAULTS.point("rename")
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


# ---------------------------------------------------------------------------------------------
# runs


@contextlib.contextmanager
def run_scope(run_id: str) -> Iterator[None]:
    """Stamp `run_id` on every manifest written inside the block (`ers run`)."""
    token = _RUN.set(run_id)
    try:
        yield
    finally:
        _RUN.reset(token)


def write_manifest(folder: Path, doc: dict[str, Any]) -> None:
    """Write a manifest in place (the run folder's, which is updated as stages finish)."""
    full = {"format": FORMAT, "format_version": FORMAT_VERSION, "files": {}, **doc}
    fd, tmp = tempfile.mkstemp(prefix=f"{MANIFEST}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        _write_json(Path(tmp), full)
        os.chmod(tmp, 0o666 & ~_mode())
        _rename(Path(tmp), folder / MANIFEST)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def recording(inputs: dict[str, Any], settings: str | None) -> Iterator[None]:
    """Record `inputs` (a `lineage`) and the `settings` hash on every stage manifest written in
    the block (`ers run`, whose stages write through library functions that claim inside)."""
    token = _LINEAGE.set((inputs, settings))
    try:
        yield
    finally:
        _LINEAGE.reset(token)


def _manifest_folder(path: str | Path | None) -> Path | None:
    """The folder whose manifest covers `path` (a stage folder, or a file inside one)."""
    if path is None or str(path) == "-":
        return None
    p = Path(path)
    if p.is_dir():
        return p
    if p.is_file() and (p.parent / MANIFEST).is_file():
        return p.parent
    return None


def lineage(paths: dict[str, str | Path | None], *, accept: bool = False, note: str = ""
            ) -> dict[str, dict[str, Any]]:
    """Check that the stage folders in `paths` (role -> folder or file) come from one chain of
    stages, and return what a new manifest records of them (role -> stage, content id, run).

    Every manifest records the content ids of the folders its stage read. Folders are mixed
    when one recorded another stage's output whose content is not the one given beside it:
    sets fitted on windows re-cut since, a metrics folder of sets refitted since, stage folders
    of two `ers run`s after an interrupted one. That is an `InputError` naming both folders and
    their runs unless `accept` (then a warning). Folders without a manifest, or whose manifest
    records no inputs (made by hand, another tool, an older ers) cannot be proven mixed and pass.
    """
    found: dict[str, dict[str, Any]] = {}
    for role, path in paths.items():
        folder = _manifest_folder(path)
        manifest = read_manifest(folder) if folder is not None else None
        if manifest is None:
            continue
        found[role] = {"stage": manifest["stage"],
                       "id": manifest.get("id") or content_id(manifest["files"]),
                       "run": manifest.get("run"), "path": str(folder),
                       "_written": manifest.get("written"),
                       "_inputs": manifest.get("inputs") or {}}
    for role_b, b in found.items():
        for rec in b["_inputs"].values():
            if not isinstance(rec, dict):
                continue
            for role_a, a in found.items():
                if role_a == role_b or rec.get("stage") != a["stage"] or rec.get("id") == a["id"]:
                    continue
                text = (f"{b['path']} ({_which(b)}) was made from another `ers {a['stage']}` "
                        f"output than {a['path']} ({_which(a)}){note}")
                if accept:
                    log.warning("%s; using them anyway (--accept-mismatch)", text)
                    continue
                raise InputError(f"inputs from different runs: {text}; rerun `ers "
                                 f"{b['stage']}` on {a['path']}, or pass --accept-mismatch")
    return {role: {k: v for k, v in e.items() if not k.startswith("_")}
            for role, e in found.items()}


def _which(entry: dict[str, Any]) -> str:
    if entry.get("run"):
        return f"run {entry['run'][:12]}"
    return f"written {entry.get('_written') or 'at an unknown time'}"


def check_run(run_dir: str | Path, parts: tuple[str, ...], *, accept: bool = False
              ) -> dict[str, Any] | None:
    """Refuse a run folder whose stage folders do not come from one chain of stages (`lineage`:
    an interrupted rerun left the old sets beside new windows), unless `accept`. Returns the
    run manifest (None when the folder has none)."""
    run_dir = Path(run_dir)
    top = read_manifest(run_dir) if run_dir.is_dir() else None
    if top is not None and top.get("stage") != "run":
        top = None
    note = ""
    if top is not None and not top.get("complete"):
        done = ", ".join(top.get("stages", {})) or "none"
        note = f"; the last `ers run` did not finish (stages done: {done})"
    lineage({p: run_dir / p for p in parts if (run_dir / p).is_dir()}, accept=accept, note=note)
    return top
