"""hierlin._util: atomic writes (no symlink followed, nothing half-written, no temporary left)
and the progress bar."""
import json
import os
import stat

import numpy as np
import pytest

from hierlin._util import (atomic_write, progress_bar, save_figure_atomic, save_npz_atomic,
                           write_csv_atomic, write_json_atomic, write_text_atomic)


def _plant_links(tmp_path, name):
    """Symlinks at the target and at the old fixed temporary names, each to its own victim."""
    victims = {}
    for link in (name, name + ".tmp", os.path.splitext(name)[0] + ".tmp" + os.path.splitext(name)[1]):
        victim = tmp_path / f"victim-of-{link}"
        victim.write_text("precious\n")
        (tmp_path / link).symlink_to(victim)
        victims[link] = victim
    return victims


WRITERS = {
    "atomic_write": ("x.bin", lambda p: atomic_write(p, lambda f: f.write(b"new\n"))),
    "text": ("x.md", lambda p: write_text_atomic(p, "new\n")),
    "json": ("x.json", lambda p: write_json_atomic(p, {"a": 1})),
    "csv": ("x.csv", lambda p: write_csv_atomic(p, [{"a": 1, "b": 2}])),
    "npz": ("x.npz", lambda p: save_npz_atomic(p, a=np.arange(3))),
}


@pytest.mark.parametrize("kind", WRITERS)
def test_planted_symlinks_are_not_followed(tmp_path, kind):
    name, write = WRITERS[kind]
    victims = _plant_links(tmp_path, name)
    target = tmp_path / name
    assert write(target) == target
    for victim in victims.values():
        assert victim.read_text() == "precious\n"  # the file a link points to is unchanged
    assert not target.is_symlink() and stat.S_ISREG(target.lstat().st_mode)
    assert (tmp_path / (name + ".tmp")).is_symlink()  # left alone, not written through
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_contents_and_mode(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"b": [1, 2], "a": 0.5})
    assert (tmp_path / "a.json").read_text() == '{\n  "a": 0.5,\n  "b": [\n    1,\n    2\n  ]\n}\n'
    write_csv_atomic(tmp_path / "a.csv", [{"x": 1, "y": 2}, {"x": 3, "y": 4}])
    assert (tmp_path / "a.csv").read_text() == "x,y\n1,2\n3,4\n"
    save_npz_atomic(tmp_path / "a.npz", a=np.arange(4))
    with np.load(tmp_path / "a.npz") as d:
        assert d["a"].tolist() == [0, 1, 2, 3]
    assert not (tmp_path / "a.npz.npz").exists()
    umask = os.umask(0)
    os.umask(umask)
    # a new file gets what open() would give it, not mkstemp's 0600
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o666 & ~umask


def test_a_failing_write_leaves_the_old_target_and_no_temporary(tmp_path):
    target = tmp_path / "x.json"
    target.write_text("old\n")

    def fail(f):
        f.write("half of it")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(target, fail, text=True)
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    with pytest.raises(ValueError):  # NaN refused before any file is touched
        write_json_atomic(target, {"a": float("nan")}, allow_nan=False)
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_a_missing_folder_is_an_error_and_leaves_nothing(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_text_atomic(tmp_path / "no" / "x.md", "x")
    assert list(tmp_path.iterdir()) == []


def test_figure_is_saved_and_closed(tmp_path):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig = plt.figure()
    _plant_links(tmp_path, "f.png")
    save_figure_atomic(tmp_path / "f.png", fig, dpi=50)
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)


def test_progress_bar_off():
    assert progress_bar(False, 10) is None
    bar = progress_bar(True, 3, unit="sample")  # tqdm is installed; silent off a terminal
    if bar is not None:
        bar.update(3)
        bar.close()


def test_studies_write_through_it(tmp_path):
    """A scenario run with links planted at its files and their old temporary names (the
    writers in studies/ and the command line all go through hierlin._util)."""
    from hierlin.studies.scenario import run_scenario

    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "hover"\nposition = [0.0, 0.0, 0.5]\n[run]\nt_end = 0.2\n')
    out = tmp_path / "out"
    out.mkdir()
    victims = {}
    for name in ("result.json", "result.npz", "result.csv"):
        victims.update(_plant_links(out, name))
    run_scenario(path, out, csv=True, force=True)
    for victim in victims.values():
        assert victim.read_text() == "precious\n"
    for name in ("result.json", "result.npz", "result.csv"):
        assert not (out / name).is_symlink()
    assert json.loads((out / "result.json").read_text())["status"] == "completed"
