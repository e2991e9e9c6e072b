"""Writing files so that a crash never leaves a half-written one in place."""

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from hmlfd.errors import HmlfdError


@contextmanager
def atomic_output(path):
    """Yields a temporary path beside `path`; if the block finishes, the file is synced and
    renamed over `path` in one step, otherwise it is removed and `path` is left as it was."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=directory)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        umask = os.umask(0)  # mkstemp makes 0600 files; give the usual mode instead
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomically(path, text: str) -> None:
    with atomic_output(path) as tmp:
        Path(tmp).write_text(text)


@contextmanager
def updated_hdf5(path, start_new: bool = False):
    """Yields (h5py.File, extends) on a copy of `path` (or on a new file when it does not exist
    or start_new is set); when the block ends, the copy replaces `path` in one rename."""
    import h5py

    path = Path(path)
    extends = path.exists() and not start_new
    with atomic_output(path) as tmp:
        if extends:
            shutil.copyfile(path, tmp)
        with h5py.File(tmp, "a" if extends else "w") as f:
            yield f, extends


@contextmanager
def read_hdf5(path, what: str):
    """Opens `path` read-only. A missing file, or one h5py cannot read (truncated, not HDF5), is a
    one-line HmlfdError naming `what`; an HmlfdError raised in the block passes through as it is."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise HmlfdError(f"{path}: no such file (a {what} was expected)")
    try:
        with h5py.File(path, "r") as f:
            yield f
    except HmlfdError:
        raise
    except (OSError, ValueError, KeyError) as e:
        raise HmlfdError(f"{path} is not a readable HDF5 {what} ({' '.join(str(e).split())[:160]})") from None


def check_writable(path: Path, option: str = "--out") -> None:
    """Fails early, before any simulation, if `path` cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise HmlfdError(f"{option} {path} is a directory, not a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise HmlfdError(f"{option} {path}: folder {parent} does not exist")
    if path.exists() and not os.access(path, os.W_OK):
        raise HmlfdError(f"{option} {path}: not writable")
    try:  # os.access says yes to root even on read-only mounts: try for real
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as e:
        raise HmlfdError(f"{option} {path}: cannot write in {parent} ({e.strerror})") from None
