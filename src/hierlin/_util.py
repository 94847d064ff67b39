"""Small utilities shared by the studies and the command line: progress bars and atomic writes.

Atomic writes: every file a study or the command line writes goes through :func:`atomic_write`.
The content is written to a fresh temporary file beside the target, created exclusively
(``tempfile.mkstemp``: a random name, ``O_CREAT | O_EXCL``, so nothing planted under a fixed name
such as ``X.tmp`` is ever opened), flushed and fsynced, and then renamed over the target with
``os.replace``. A reader therefore sees the old file or the new one, never half of one; a
symbolic link at the target is replaced by the new regular file, never followed; and when the
write fails the temporary file is removed and the old target is left as it was.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["progress_bar", "atomic_write", "write_text_atomic", "write_json_atomic",
           "write_csv_atomic", "save_npz_atomic", "save_figure_atomic"]


def progress_bar(enabled: bool, total, *, unit: str = "it"):
    """A tqdm progress bar on stderr, or None.

    Parameters
    ----------
    enabled : bool
        False: no bar (returns None).
    total : int or float
        The count the bar runs up to (e.g. samples, or simulated seconds).
    unit : str
        What is counted, shown after the rate (e.g. ``"s (sim)"``, ``"sample"``).

    Returns
    -------
    tqdm.tqdm or None
        None when disabled or when tqdm is not installed; the bar is silent when stderr is not
        a terminal and does not stay on the screen when closed.
    """
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit=unit, disable=not sys.stderr.isatty(), leave=False)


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
    The temporary is created by ``tempfile.mkstemp(dir=target.parent, prefix="." + name + ".")``
    (exclusively, under a random name), gets the permissions a new file would get from the
    umask, is fsynced before ``os.replace`` and removed when ``write`` raises; the exception
    propagates and the old target is unchanged.
    """
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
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
