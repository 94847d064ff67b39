import json
import re
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from hierlin.cli import main
from hierlin.studies.scenario import ScenarioError, load_scenario, run_scenario
from tolerances import run_roundoff

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_run(path, tmp_path):
    """Every shipped example runs headless to completion and writes its files: the file as
    shipped, its [run] t_end cut to 1 s (100 control periods or more of each held loop: what
    it flies after that is the same code; the paper's 21 s run is flown whole by
    test_paper_scenario_matches_the_api)."""
    text = path.read_text()
    short = re.sub(r"(?m)^t_end\s*=\s*([0-9.eE+-]+)", lambda m: f"t_end = {min(float(m.group(1)), 1.0)!r}", text)
    copy = tmp_path / path.name
    copy.write_text(short)
    assert main(["simulate", str(copy), "--out", str(tmp_path / "out")]) == 0
    tmp_path = tmp_path / "out"
    meta = json.loads((tmp_path / "result.json").read_text())
    assert meta["status"] == "completed"
    with np.load(tmp_path / "result.npz") as d:
        assert d["x"].shape[1] == 19 and np.all(np.isfinite(d["x"]))


def test_paper_scenario_matches_the_api(tmp_path, paper_run):
    res = run_scenario(EXAMPLES[[p.stem for p in EXAMPLES].index("paper")], tmp_path)
    # the scenario's loop (compiled DOP853) and paper_run's (SciPy's) take the same steps: rounding only
    np.testing.assert_allclose(res.x, paper_run.x, rtol=0, atol=run_roundoff(paper_run))


def test_csv_output(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "hover"\nposition = [0.0, 0.0, 0.5]\n[run]\nt_end = 1.0\n[output]\ncsv = true\n')
    run_scenario(path, tmp_path / "out")
    table = np.loadtxt(tmp_path / "out" / "result.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "out" / "result.csv").read_text().splitlines()[0].split(",")
    assert table.shape == (101, len(header)) and header[:3] == ["t", "q0", "q1"]
    assert {"x_d", "e_x", "tension", "beta1"} <= set(header)  # tests/test_results.py checks the values


BAD = [
    ("unknown-table", '[reference]\nkind = "saddle"\n[run]\nt_end = 1.0\n[extra]\na = 1\n', "unknown table"),
    ("unknown-key", '[reference]\nkind = "saddle"\nperiodd = 7.0\n[run]\nt_end = 1.0\n', "unknown key 'periodd'"),
    ("wrong-type", '[reference]\nkind = "saddle"\nperiod = "7"\n[run]\nt_end = 1.0\n', "period must be int or float"),
    ("missing-t_end", '[reference]\nkind = "saddle"\n', "missing run.t_end"),
    ("missing-kind", '[reference]\nperiod = 7.0\n[run]\nt_end = 1.0\n', "missing reference.kind"),
    ("bad-choice", '[reference]\nkind = "spiral"\n[run]\nt_end = 1.0\n', "must be one of"),
    ("key-of-other-kind", '[reference]\nkind = "saddle"\nsize = 2.0\n[run]\nt_end = 1.0\n', "got also"),
    ("bool-as-number", '[reference]\nkind = "saddle"\nperiod = true\n[run]\nt_end = 1.0\n', "period must be"),
    ("bad-value", '[reference]\nkind = "saddle"\nperiod = -1.0\n[run]\nt_end = 1.0\n', "period must be positive"),
    ("bad-vehicle", '[vehicle]\nm_B = 0.0\n[reference]\nkind = "saddle"\n[run]\nt_end = 1.0\n', r"\[vehicle\]"),
    ("bad-state", '[reference]\nkind = "saddle"\n[initial]\nstate = "upside-down"\n[run]\nt_end = 1.0\n', r"\[initial\] state"),
    ("not-toml", 'reference = [\n', "not valid TOML"),
    ("sd-without-rate", '[reference]\nkind = "saddle"\n[controller]\nkind = "sampled-data"\n[run]\nt_end = 1.0\n', "control_rate"),
    ("expression", '[reference]\nkind = "saddle"\nperiod = "2*3.5"\n[run]\nt_end = 1.0\n', "must be int or float"),
    # list shapes and numbers inside lists (were IndexError/TypeError or numpy messages without the key)
    ("points-flat", '[reference]\nkind = "waypoints"\npoints = [1, 2, 3]\n[run]\nt_end = 1.0\n',
     r"\[reference\] points must be a list of rows \[x, y, z\]"),
    ("points-strings", '[reference]\nkind = "waypoints"\npoints = [["a", 0, 0], [1, 0, 0]]\n[run]\nt_end = 1.0\n',
     r"\[reference\] points must be rows of numbers; row 0, entry 0: got str 'a'"),
    ("times-strings", '[reference]\nkind = "waypoints"\npoints = [[0, 0, 0], [1, 0, 0]]\ntimes = ["0", 1]\n'
     '[run]\nt_end = 1.0\n', r"\[reference\] times must be a list of numbers.*entry 0: got str '0'"),
    ("center-strings", '[reference]\nkind = "circle"\ncenter = ["0", 0]\n[run]\nt_end = 1.0\n',
     r"\[reference\] center must be a list of numbers"),
    ("ragged", '[reference]\nkind = "waypoints"\npoints = [[0, 0, 0], [1, 0], [2, 0, 0]]\n[run]\nt_end = 1.0\n',
     r"\[reference\] points must be rows of one length .* \(ragged\)"),
    ("29-digits", '[reference]\nkind = "saddle"\nperiod = 12345678901234567890123456789\n[run]\nt_end = 1.0\n',
     r"\[reference\] period must be int or float; got an integer of 29 digits"),
    ("max-step-0", '[reference]\nkind = "saddle"\n[solver]\nmax_step = 0\n[run]\nt_end = 1.0\n',
     r"\[solver\] max_step must be a positive int or float; got 0"),
    ("t-end-1e15", '[reference]\nkind = "saddle"\n[run]\nt_end = 1e15\n',
     r"run.t_end / run.dt \(dt = 0.01 s by default\) = 1e\+17 samples to record .*shorten run.t_end"),
    ("rate-samples", '[reference]\nkind = "saddle"\n[plant]\ncontrol_rate = 1e6\n[run]\nt_end = 10.0\n',
     r"run.t_end \* plant.control_rate = 1e\+07 samples"),
    ("offset-nan", '[reference]\nkind = "saddle"\n[initial]\noffset = [nan, 0, 0]\n[run]\nt_end = 1.0\n',
     r"\[initial\] offset must be a list of 3 numbers.*NaN and infinities are not accepted"),
    ("state-short", '[reference]\nkind = "saddle"\n[initial]\nstate = [1, 0]\n[run]\nt_end = 1.0\n',
     r"\[initial\] state must be .* 19 numbers.*got 2 entries"),
    ("gains-string-entry", '[reference]\nkind = "saddle"\n[controller]\ngains = [[-1, "a"]]\n[run]\nt_end = 1.0\n',
     r"\[controller\] gains must be rows of numbers; row 0, entry 1"),
    ("delay-negative", '[reference]\nkind = "saddle"\n[plant]\ncontrol_rate = 100\ndelay = -0.1\n[run]\nt_end = 1.0\n',
     r"\[plant\] delay must be a nonnegative int or float"),
]


@pytest.mark.parametrize("name, text, match", BAD, ids=[b[0] for b in BAD])
def test_strict_parser(tmp_path, name, text, match):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(path).build()
    assert str(path) in str(err.value)


RAW = [
    ("folder", None, "is a folder; pass the scenario's .toml file itself"),
    ("not-utf8", b'[reference]\nkind = "saddle"\n# caf\xe9\n[run]\nt_end = 1.0\n',
     r"not UTF-8 text \(byte 0xe9 at offset 33, line 3\); TOML files are UTF-8"),
    ("deep-nesting", b'[reference]\nkind = "saddle"\n[run]\nt_end = 1.0\n[output]\ncsv = ' + b"[" * 100_000
     + b"]" * 100_000 + b"\n", "nested too deeply"),
    ("huge", b"# " + b"x" * (1 << 20) + b"\n", "larger than 1024 KiB"),
]


@pytest.mark.parametrize("name, content, match", RAW, ids=[r[0] for r in RAW])
def test_unreadable_files(tmp_path, name, content, match):
    """A folder, bytes that are not UTF-8, 100,000-deep nesting (IsADirectoryError,
    UnicodeDecodeError, RecursionError before): a ScenarioError naming the file."""
    path = tmp_path / f"{name}.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(path)
    assert str(path) in str(err.value)


def test_out_is_checked_before_the_run(tmp_path, monkeypatch):
    import hierlin.studies.scenario as scenario

    monkeypatch.setattr(scenario, "fly", lambda *a, **k: pytest.fail("simulated before checking --out"))
    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "hover"\n[run]\nt_end = 0.1\n')
    (tmp_path / "file").write_text("x")
    with pytest.raises(hl.InvalidInputError, match="is an existing file, not a folder"):
        run_scenario(path, tmp_path / "file")
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "result.json").write_text("{}")
    with pytest.raises(hl.HierlinError, match="already holds result.json; pass --force"):
        run_scenario(path, tmp_path / "o")


def test_animate_writes_a_gif(tmp_path):
    from PIL import Image

    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "circle"\nperiod = 4.0\nradius = 1.0\n[initial]\nstate = "reference"\n'
                    '[run]\nt_end = 2.0\n')
    assert main(["simulate", str(path), "--out", str(tmp_path / "r")]) == 0
    assert main(["animate", str(tmp_path / "r"), "--out", str(tmp_path / "a.gif"), "--frames", "8"]) == 0
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 8
    assert main(["animate", str(tmp_path / "r"), "--out", str(tmp_path / "a.gif")]) == 2  # no --force


def _chromium():
    import os
    import shutil

    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("HIERLIN_REQUIRE_BROWSER"):
            pytest.fail("HIERLIN_REQUIRE_BROWSER is set but no chromium is installed")
        pytest.skip("no headless chromium here (CI installs Debian's chromium and requires it)")
    return path


def test_html_page_in_a_headless_browser(tmp_path):
    """The interactive page loads in Debian's chromium without script errors and draws the
    scene (a WebGL canvas in the DOM, a screenshot that is not blank)."""
    import subprocess

    from PIL import Image

    browser = _chromium()
    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "circle"\nperiod = 4.0\nradius = 1.0\n[initial]\nstate = "reference"\n'
                    '[run]\nt_end = 2.0\n')
    assert main(["simulate", str(path), "--out", str(tmp_path / "r")]) == 0
    page = tmp_path / "run.html"
    assert main(["animate", str(tmp_path / "r"), "--out", str(page), "--frames", "10"]) == 0
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--enable-unsafe-swiftshader",
             "--window-size=1000,800", "--virtual-time-budget=8000", "--enable-logging=stderr", "--v=0"]
    shot = tmp_path / "shot.png"
    # one start of the browser: the DOM on stdout and the screenshot, of the same page load
    dom = subprocess.run(flags + ["--dump-dom", f"--screenshot={shot}", page.as_uri()], capture_output=True, text=True,
                         timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "js-plotly-plot" in dom.stdout and "gl-container" in dom.stdout
    assert "Uncaught" not in dom.stderr
    with Image.open(shot) as im:
        colors = im.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colors is not None and len(colors) > 50
