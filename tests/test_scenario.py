import json
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from hierlin.cli import main
from hierlin.studies.scenario import ScenarioError, load_scenario, run_scenario

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_run(path, tmp_path):
    """Every shipped example runs headless to completion and writes its files."""
    assert main(["simulate", str(path), "--out", str(tmp_path)]) == 0
    meta = json.loads((tmp_path / "result.json").read_text())
    assert meta["status"] == "completed"
    with np.load(tmp_path / "result.npz") as d:
        assert d["x"].shape[1] == 19 and np.all(np.isfinite(d["x"]))


def test_paper_scenario_matches_the_api(tmp_path, paper_run):
    res = run_scenario(EXAMPLES[[p.stem for p in EXAMPLES].index("paper")], tmp_path)
    np.testing.assert_allclose(res.x, paper_run.x, atol=1e-12)


def test_csv_output(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[reference]\nkind = "hover"\nposition = [0.0, 0.0, 0.5]\n[run]\nt_end = 1.0\n[output]\ncsv = true\n')
    run_scenario(path, tmp_path / "out")
    table = np.loadtxt(tmp_path / "out" / "result.csv", delimiter=",", skiprows=1)
    assert table.shape == (101, 1 + 19 + 4 + 4 + 1)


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
    ("bad-state", '[reference]\nkind = "saddle"\n[initial]\nstate = "upside-down"\n[run]\nt_end = 1.0\n', "initial.state"),
    ("not-toml", 'reference = [\n', "not valid TOML"),
    ("sd-without-rate", '[reference]\nkind = "saddle"\n[controller]\nkind = "sampled-data"\n[run]\nt_end = 1.0\n', "control_rate"),
    ("expression", '[reference]\nkind = "saddle"\nperiod = "2*3.5"\n[run]\nt_end = 1.0\n', "must be int or float"),
]


@pytest.mark.parametrize("name, text, match", BAD, ids=[b[0] for b in BAD])
def test_strict_parser(tmp_path, name, text, match):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(path).build()
    assert str(path) in str(err.value)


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
    dom = subprocess.run(flags + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "js-plotly-plot" in dom.stdout and "gl-container" in dom.stdout
    assert "Uncaught" not in dom.stderr
    shot = tmp_path / "shot.png"
    subprocess.run(flags + [f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120, check=True)
    with Image.open(shot) as im:
        colors = im.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colors is not None and len(colors) > 50
