"""Small utilities shared by the studies and the command line: progress and atomic writes.

Progress: :func:`progress_bar` (a tqdm bar), :func:`progress_line` (one line per stage) and
:func:`progress_ticker` (the elapsed time of work without a count) show on stderr only when it
is a terminal (:func:`on_terminal`) and the caller enables them (the command line turns them off
with ``--quiet``).

Atomic writes: every file a study or the command line writes goes through :func:`atomic_write`.
The content is written to a fresh temporary file beside the target, created exclusively
(``tempfile.mkstemp``: a random name, ``O_CREAT | O_EXCL``, so nothing planted under a fixed name
such as ``X.tmp`` is ever opened), flushed and fsynced, and then renamed over the target with
``os.replace``. A reader therefore sees the old file or the new one, never half of one; a
symbolic link at the target is replaced by the new regular file, never followed; and when the
write fails the temporary file is removed and the old target is left as it was. The temporary's
name carries the writer's process id (``.NAME.PID.XXXXXXXX.tmp``), so that one left behind by a
killed process can be told from one being written (:func:`remove_stale_temporaries`).

Beside it: :func:`check_output_dir` and :func:`check_output_file` check an output path before
any work is done (the command line's ``--out``); :class:`AppendLog` appends complete lines to a
log that survives a crash (the Monte Carlo stream of finished samples); :func:`staged_dir` fills
a fresh sibling folder and swaps it in whole (``hierlin reproduce``).
"""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import os
import re
import shutil
import stat
import sys
import tempfile
from pathlib import Path

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["ObjectMemo", "pid_alive", "progress_bar", "progress_line", "progress_ticker", "on_terminal", "atomic_write", "write_text_atomic", "write_json_atomic",
           "write_csv_atomic", "save_npz_atomic", "save_figure_atomic", "check_output_dir",
           "check_output_file", "remove_stale_temporaries", "AppendLog", "read_log_lines",
           "staged_dir", "positive_number"]


def on_terminal() -> bool:
    """True when stderr is a terminal (where progress is shown); False when it is piped,
    redirected to a file, closed or replaced by an object without ``isatty``."""
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _columns() -> int | None:
    """The terminal's width for a bar, or None to let tqdm ask: a terminal that reports
    0 columns (a pseudo-terminal whose size was never set) gets 80, since tqdm would draw an
    empty bar there."""
    try:
        return None if os.get_terminal_size(sys.stderr.fileno()).columns > 0 else 80
    except (AttributeError, ValueError, OSError):
        return 80


def progress_bar(enabled: bool, total, *, unit: str = "it", desc: str | None = None):
    """A tqdm progress bar on stderr, or None.

    Parameters
    ----------
    enabled : bool
        False: no bar (returns None), as with the command line's ``--quiet``.
    total : int or float
        The count the bar runs up to (e.g. samples, or simulated seconds).
    unit : str
        What is counted, shown after the rate (e.g. ``"s (sim)"``, ``"sample"``).
    desc : str, optional
        A label in front of the bar (e.g. ``"compare"``).

    Returns
    -------
    tqdm.tqdm or None
        None when disabled or when tqdm is not installed; the bar is silent when stderr is not
        a terminal (:func:`on_terminal`) and does not stay on the screen when closed.
    """
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    on = on_terminal()
    return tqdm(total=total, unit=unit, desc=desc, disable=not on, leave=False,
                ncols=_columns() if on else None)


def progress_line(enabled: bool, text: str) -> bool:
    """Print one progress line on stderr when ``enabled`` and stderr is a terminal.

    Parameters
    ----------
    enabled : bool
        False: nothing is printed (the command line's ``--quiet``).
    text : str
        The line, without its newline.

    Returns
    -------
    bool
        Whether the line was printed.
    """
    if not (enabled and on_terminal()):
        return False
    print(text, file=sys.stderr, flush=True)
    return True


@contextlib.contextmanager
def progress_ticker(enabled: bool, desc: str, *, delay: float = 1.0, interval: float = 0.5):
    """Show ``desc`` and the elapsed time on stderr while the block runs, for work that has
    no count to report (a certificate, a compilation).

    Parameters
    ----------
    enabled : bool
        False: nothing is shown (the command line's ``--quiet``).
    desc : str
        What is being done, e.g. ``"hierlin certify: checking the reference"``.
    delay : float
        Seconds before the line first appears: work done sooner shows nothing.
    interval : float
        Seconds between refreshes of the elapsed time.

    Notes
    -----
    Shown only when stderr is a terminal (:func:`on_terminal`), by a daemon thread that
    redraws one line (``\\r``) and erases it when the block ends, also on an exception.
    """
    if not (enabled and on_terminal()):
        yield
        return
    import threading
    import time

    done = threading.Event()
    t0 = time.perf_counter()
    drawn = [0]

    def run():
        if done.wait(delay):
            return
        while True:
            line = f"{desc} ... {time.perf_counter() - t0:.0f} s"
            with contextlib.suppress(OSError, ValueError):
                sys.stderr.write("\r" + line.ljust(drawn[0]))
                sys.stderr.flush()
            drawn[0] = max(drawn[0], len(line))
            if done.wait(interval):
                return

    thread = threading.Thread(target=run, name="hierlin-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        if drawn[0]:
            with contextlib.suppress(OSError, ValueError):
                sys.stderr.write("\r" + " " * drawn[0] + "\r")
                sys.stderr.flush()


def _read_umask() -> int:
    try:  # Linux >= 4.7 reports it without changing it
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_read_umask()  # what open(path, "w") would give a new file


def atomic_write(path, write, *, text: bool = False, encoding: str = "utf-8") -> Path:
    """Write a file atomically: ``write(f)`` fills a fresh temporary file beside ``path``, which
    then replaces ``path``.

    Parameters
    ----------
    path : str or path
        The target. Its folder must exist. A symbolic link at the target is replaced, not
        followed.
    write : callable
        ``write(f)`` with ``f`` an open file (binary, or text when ``text`` is true); it must not
        close it.
    text : bool
        Open the temporary in text mode (``newline=""``: line ends are written as given).
    encoding : str
        Encoding in text mode.

    Returns
    -------
    Path
        The target.

    Notes
    -----
    The temporary is created by ``tempfile.mkstemp(dir=target.parent,
    prefix="." + name + "." + pid + ".")`` (exclusively, under a random name), gets the permissions a new file would get from the
    umask, is fsynced before ``os.replace`` and removed when ``write`` raises; the exception
    propagates and the old target is unchanged.
    """
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp")
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, _FILE_MODE)
        f = os.fdopen(fd, "w", encoding=encoding, newline="") if text else os.fdopen(fd, "wb")
        fd = -1  # owned by f now
        with f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(target.parent)
    return target


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable (best effort: not every system can fsync a folder)."""
    with contextlib.suppress(OSError, AttributeError):
        dfd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def write_text_atomic(path, text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`).

    Parameters
    ----------
    path : str or path
    text : str
    encoding : str
    """
    return atomic_write(path, lambda f: f.write(text), text=True, encoding=encoding)


def write_json_atomic(path, data, *, allow_nan: bool = True, default=None) -> Path:
    """Write ``data`` as JSON (indent 2, sorted keys, a final newline) atomically.

    Parameters
    ----------
    path : str or path
    data : object
        Anything :func:`json.dumps` takes; it is serialized before the file is touched, so an
        object that cannot be written leaves no file behind.
    allow_nan : bool
        False: NaN and infinities raise ``ValueError`` (strict JSON).
    default : callable, optional
        As in :func:`json.dumps` (e.g. ``str``).
    """
    text = json.dumps(data, indent=2, sort_keys=True, allow_nan=allow_nan, default=default) + "\n"
    return write_text_atomic(path, text)


def write_csv_atomic(path, rows, *, fieldnames=None) -> Path:
    """Write a list of dicts as CSV with a header row, atomically.

    Parameters
    ----------
    path : str or path
    rows : sequence of dict
    fieldnames : sequence of str, optional
        Column order (default: the keys of the first row).
    """
    rows = list(rows)
    names = list(fieldnames) if fieldnames is not None else list(rows[0].keys())

    def write(f):
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows(rows)

    return atomic_write(path, write, text=True)


def save_npz_atomic(path, **arrays) -> Path:
    """``numpy.savez`` to ``path`` atomically.

    Parameters
    ----------
    path : str or path
        The ``.npz`` file (no suffix is added).
    **arrays : array_like
        The arrays, by name.
    """
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def save_figure_atomic(path, fig, *, close: bool = True, **savefig_kwargs) -> Path:
    """Save a matplotlib figure to ``path`` atomically, in the format of its suffix.

    Parameters
    ----------
    path : str or path
        E.g. ``fig2.png``; the suffix picks the format.
    fig : matplotlib.figure.Figure
    close : bool
        Close the figure afterwards (``pyplot.close``), also when saving fails.
    **savefig_kwargs
        Passed to ``fig.savefig`` (e.g. ``dpi=110``).
    """
    target = Path(path)
    fmt = target.suffix.lstrip(".").lower() or None
    try:
        return atomic_write(target, lambda f: fig.savefig(f, format=fmt, **savefig_kwargs))
    finally:
        if close:
            import matplotlib.pyplot as plt

            plt.close(fig)


def _invalid(message: str) -> InvalidInputError:
    return InvalidInputError(message)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this host may still be running (signal 0): False only where
    the system says there is no such process; another user's process, or one not ours to
    judge, counts as alive."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError, OSError):
        return True
    return True


def _name_max(folder) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


_PROBE = "hierlin-probe"


def _cannot_write(folder: Path) -> str | None:
    """Why a new file cannot be created in ``folder`` (None: it can). Tried for real: a probe
    file is created exclusively and removed, so read-only mounts and full disks are seen."""
    with contextlib.suppress(OSError):
        remove_stale_temporaries(folder, (_PROBE,))  # a probe left by a killed process
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=f".{_PROBE}.{os.getpid()}.", suffix=".tmp")
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(name)
    return None


def check_output_dir(path, *, names=(), force: bool = False, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` can be an output folder; nothing is created.

    Parameters
    ----------
    path : str or path
        The folder; it is created later when missing.
    names : sequence of str
        Files the work will write into it: one that exists already needs ``force``, and one that
        is a folder is refused.
    force : bool
        Existing files in ``names`` may be overwritten.
    option : str
        How the caller names the path in messages (e.g. ``"--out"``).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InvalidInputError
        ``path`` is an existing file or a dangling link, lies under a file, has a component
        longer than the file system allows, its nearest existing folder is not writable, or it
        holds one of ``names`` (without ``force``) or a folder of that name.
    """
    if path is None or not str(path).strip():
        raise _invalid(f"{option} must name a folder; got {path!r}")
    target = Path(path)
    existing = target
    missing = []
    while not os.path.lexists(existing):
        missing.append(existing.name)
        if existing.parent == existing:
            break
        existing = existing.parent
    if os.path.islink(existing) and not os.path.exists(existing):
        raise _invalid(f"{option} {target}: {existing} is a dangling symbolic link; remove it or give another folder")
    if not existing.is_dir():
        if existing == target:
            raise _invalid(f"{option} {target} is an existing file, not a folder; give the path of a folder "
                           f"(it is created when missing)")
        raise _invalid(f"{option} {target} cannot be created: {existing} is a file, not a folder")
    limit = _name_max(existing)
    for name in missing:
        if len(os.fsencode(name)) > limit:
            raise _invalid(f"{option} {target}: the component {name[:40]!r}... is {len(os.fsencode(name))} bytes "
                           f"long; this file system allows {limit}: use a shorter name")
    why = _cannot_write(existing)
    if why is not None:
        raise _invalid(f"{option} {target}: cannot create files in {existing} ({why}); choose a folder you can "
                       f"write to")
    if not missing:
        folders = [n for n in names if (target / n).is_dir()]
        if folders:
            raise _invalid(f"{option} {target}: {', '.join(folders)} is a folder where the output file goes; "
                           f"remove it or choose another folder")
        present = [n for n in names if os.path.lexists(target / n)]
        if present and not force:
            raise _invalid(f"{target} already holds {', '.join(present)}; pass --force to overwrite")
    return target


def check_output_file(path, *, force: bool = False, option: str = "--out", suffixes=None) -> Path:
    """Check, before any work, that ``path`` can be written as a file; nothing is created.

    Parameters
    ----------
    path : str or path
        The file; its folder is created later when missing.
    force : bool
        An existing file may be overwritten.
    option : str
        How the caller names the path in messages.
    suffixes : sequence of str, optional
        Accepted endings (e.g. ``(".gif", ".html")``), compared in lower case.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InvalidInputError
        ``path`` is a folder, exists (without ``force``), has the wrong suffix, or its folder
        cannot be made (:func:`check_output_dir`).
    """
    if path is None or not str(path).strip():
        raise _invalid(f"{option} must name a file; got {path!r}")
    target = Path(path)
    if target.name in ("", ".", "..") or str(path).endswith(os.sep):
        raise _invalid(f"{option} {path} names a folder; give a file name (e.g. {Path(path) / 'out.json'})")
    if target.is_dir():
        raise _invalid(f"{option} {target} is a folder, not a file; give a file name "
                       f"(e.g. {target / ('out' + (tuple(suffixes)[0] if suffixes else '.json'))})")
    if suffixes is not None and target.suffix.lower() not in tuple(suffixes):
        raise _invalid(f"{option} {target} must end in {' or '.join(suffixes)} (got "
                       f"{repr(target.suffix) if target.suffix else 'no suffix'}); e.g. "
                       f"{option} {target.with_suffix(tuple(suffixes)[0]) if target.suffix else str(target) + tuple(suffixes)[0]}")
    check_output_dir(target.parent, option=option)
    limit = _name_max(target.parent) if target.parent.is_dir() else 255
    if len(os.fsencode(target.name)) > limit:
        raise _invalid(f"{option} {target}: the file name is {len(os.fsencode(target.name))} bytes long; "
                       f"this file system allows {limit}")
    if os.path.lexists(target) and not force:
        raise _invalid(f"{target} exists; pass --force to overwrite it")
    return target


_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.tmp$")


def remove_stale_temporaries(folder, names=None) -> list:
    """Remove the temporaries of :func:`atomic_write` that a killed process left in ``folder``.

    Parameters
    ----------
    folder : str or path
    names : sequence of str, optional
        Only the temporaries of these targets (default: all).

    Returns
    -------
    list of Path
        What was removed: files named ``.NAME.PID.XXXX.tmp`` whose process is gone (one being
        written by a live process is left alone).
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        m = _TEMP_RE.match(entry.name)
        if not m or (names is not None and m["name"] not in names) or pid_alive(int(m["pid"])):
            continue
        if entry.is_symlink() or entry.is_file():
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
                removed.append(entry)
    return removed


def read_log_lines(path) -> tuple[list, int]:
    """The complete lines of a log written by :class:`AppendLog` (no link followed).

    Parameters
    ----------
    path : str or path

    Returns
    -------
    (list of str, int)
        The lines (without their newlines) and the length in bytes of the part they fill; a
        last line without its newline (a writer killed while writing it) is left out.
    """
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _invalid(f"{path} is a symbolic link; hierlin does not read or write logs through links: "
                           f"remove it") from None
        raise
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise _invalid(f"{path} is not a regular file")
        data = f.read()
    good = data.rfind(b"\n") + 1
    return data[:good].decode("utf-8", errors="replace").split("\n")[:-1], good


class AppendLog:
    """A log of complete lines that survives a crash: every :meth:`append` writes one whole
    line with one ``write`` and fsyncs it, so a reader sees each line entire or not at all (a
    last line cut by a kill is dropped by :func:`read_log_lines`, and cut off by :meth:`reopen`
    before anything is appended). Opened without following links.

    Use :meth:`create` (a new log with its first line, written by :func:`atomic_write`) or
    :meth:`reopen` (append to an existing one).
    """

    def __init__(self, fd: int, path: Path):
        self._fd, self.path = fd, Path(path)

    @classmethod
    def _open(cls, path, truncate_to=None) -> "AppendLog":
        flags = os.O_WRONLY | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(path, flags)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise _invalid(f"{path} is a symbolic link; hierlin does not write logs through links: "
                               f"remove it") from None
            raise
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise _invalid(f"{path} is not a regular file")
        if truncate_to is not None:
            os.ftruncate(fd, truncate_to)
            os.fsync(fd)
        return cls(fd, Path(path))

    @classmethod
    def create(cls, path, first_line: str) -> "AppendLog":
        """A new log (replacing any file or link at ``path``) holding ``first_line``.

        Parameters
        ----------
        path : str or path
        first_line : str
            One line (e.g. a JSON header); no newline inside.
        """
        _check_line(first_line)
        atomic_write(path, lambda f: f.write(first_line + "\n"), text=True)
        return cls._open(path)

    @classmethod
    def reopen(cls, path) -> tuple["AppendLog", list]:
        """Open an existing log for appending; returns (log, its complete lines).

        Parameters
        ----------
        path : str or path
        """
        lines, good = read_log_lines(path)
        return cls._open(path, truncate_to=good), lines

    def append(self, line: str) -> None:
        """Write ``line`` (no newline inside) and a newline, then fsync.

        Parameters
        ----------
        line : str
        """
        _check_line(line)
        view = memoryview((line + "\n").encode("utf-8"))
        while view:
            view = view[os.write(self._fd, view):]
        os.fsync(self._fd)

    def close(self) -> None:
        """Close the file (appending afterwards is an error)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _check_line(line: str) -> None:
    if "\n" in line or "\r" in line:
        raise ValueError("a log line must not contain a newline")


_STAGE_RE = r"^\.{name}\.stage\.(?P<pid>\d+)\."


def _remove_stale_stages(parent: Path, name: str) -> None:
    pattern = re.compile(_STAGE_RE.format(name=re.escape(name)))
    for entry in parent.iterdir():
        m = pattern.match(entry.name)
        if m and entry.is_dir() and not entry.is_symlink() and not pid_alive(int(m["pid"])):
            shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    renameat2.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, getattr(errno, "ENOTSUP", errno.EINVAL)):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def staged_dir(target):
    """Fill a fresh folder beside ``target`` and swap it in for ``target`` when the block ends
    without an exception: a reader sees the old folder or the new one, whole, never a mix.

    Parameters
    ----------
    target : str or path
        The output folder. Its parent is created when missing. An existing ``target`` must be a
        folder; it is replaced entirely (its old content is deleted), so callers refuse one
        that holds files they do not write.

    Yields
    ------
    Path
        The staging folder ``.NAME.stage.PID.XXXXXXXX`` beside ``target``: write every file there.

    Notes
    -----
    The swap is one ``renameat2(RENAME_EXCHANGE)`` on Linux (the old folder then sits at the
    staging name and is deleted); elsewhere ``target`` is renamed aside and the staging folder
    renamed into place (a crash between the two leaves no ``target``, never a mixed one). On an
    exception, or when the process is killed, the staging folder is left out of the way under
    its hidden name and removed by the next ``staged_dir`` beside it once its process is gone.
    The new folder gets the old folder's permissions (a new one: what ``mkdir`` would give).
    """
    target = Path(os.path.abspath(target))  # "out/.." and "." name their folder, not a parent
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_stages(parent, target.name)
    stage = Path(tempfile.mkdtemp(dir=parent, prefix=f".{target.name}.stage.{os.getpid()}."))
    try:
        mode = (stat.S_IMODE(os.stat(target).st_mode) if target.is_dir() and not target.is_symlink()
                else 0o777 & ~_read_umask())
        os.chmod(stage, mode)
        yield stage
        _fsync_dir(stage)
        if not os.path.lexists(target):
            os.rename(stage, target)
        elif target.is_symlink() or not target.is_dir():
            raise _invalid(f"{target} is not a folder; it cannot be replaced by the output folder")
        elif _exchange(stage, target):
            shutil.rmtree(stage, ignore_errors=True)  # the old content, now at the staging name
        else:
            old = Path(tempfile.mkdtemp(dir=parent, prefix=f".{target.name}.stage.{os.getpid()}."))
            os.rename(target, old)
            os.rename(stage, target)
            shutil.rmtree(old, ignore_errors=True)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


class ObjectMemo:
    """Values computed from an object that stays in memory, remembered per process by the
    object's identity and a key (the ``maxsize`` latest; the oldest is dropped first). The
    entry holds the object, so its ``id`` is not reused while the entry lives, and a lookup
    checks it is the same object. For derived data the object does not carry (a controller's
    kernel description of a shared linearization); treat the values as read-only."""

    def __init__(self, maxsize: int = 32):
        self._maxsize, self._entries = int(maxsize), {}

    def get(self, obj, key, make):
        """The value for (``obj``, ``key``), made by ``make()`` the first time."""
        hit = self._entries.get((id(obj), key))
        if hit is not None and hit[0] is obj:
            return hit[1]
        value = make()
        if len(self._entries) >= self._maxsize:
            self._entries.pop(next(iter(self._entries)))
        self._entries[(id(obj), key)] = (obj, value)
        return value


def positive_number(name, v, *, allow_inf=False):
    """``v`` as a float when it is a positive finite number (or inf, with ``allow_inf``), else an
    :class:`~hierlin.errors.InvalidInputError` naming the argument ``name`` and its value."""
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.floating, np.integer)) \
        and (np.isfinite(v) or (allow_inf and v == np.inf)) and v > 0
    if not ok:
        raise InvalidInputError(f"{name} must be a positive {'number' if allow_inf else 'finite number'}; "
                                f"got {name} = {v!r}")
    return float(v)
