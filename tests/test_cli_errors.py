"""The command line never shows a traceback for a user error: one line ``hierlin: error: ...``
naming the option or file and the fix, exit status 2; output paths are checked before any
work (the work is replaced here by a function that fails the test if it is reached)."""
import json
import socket
import subprocess
import sys
import time

import pytest

import hierlin.cli as cli
from hierlin.cli import main


def _error(argv, capsys, match):
    """Run ``main(argv)``: status 2 and one error line matching ``match`` (argparse's errors
    end the same way, through SystemExit(2) with a usage line)."""
    import re

    try:
        status = main([str(a) for a in argv])
    except SystemExit as exc:
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err
    assert re.search(match, err), err
    return err


@pytest.fixture
def no_work(monkeypatch):
    """Every expensive step of every command fails the test when it is reached."""
    def reached(*args, **kwargs):
        raise AssertionError("the work started before the output was checked")

    for name in ("simulate", "reproduce", "monte_carlo", "certify", "export_c99", "export_robust_c99", "HierarchicalController",
                 "animate_result_dir", "scenario_run", "compare"):
        monkeypatch.setattr(cli, name, reached)
    import hierlin.studies.scenario as scenario

    monkeypatch.setattr(scenario, "fly", reached)


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "taken"
    path.write_text("not a folder\n")
    return path


OUT_IS_A_FILE = [
    ("simulate", ["simulate", "--out", "{f}"], "is an existing file, not a folder"),
    ("reproduce", ["reproduce", "--out", "{f}"], "is an existing file, not a folder"),
    ("montecarlo", ["montecarlo", "--n", "2", "--out", "{f}"], "is an existing file, not a folder"),
    ("codegen", ["codegen", "--out", "{f}"], "is (an existing )?(a )?file"),
    ("compare", ["compare", "--out", "{f}"], "is an existing file, not a folder"),
    ("under-a-file", ["montecarlo", "--out", "{f}/sub"], "cannot be created: .* is a file"),
    ("certify-json-folder", ["certify", "saddle", "--json", "{d}"], "is a folder, not a file"),
    ("certify-json-exists", ["certify", "saddle", "--json", "{f}"], "exists; pass --force"),
    ("animate-out-folder", ["animate", "{d}", "--out", "{d}"], "is a folder, not a file"),
    ("animate-suffix", ["animate", "{d}", "--out", "{d}/x.mp4"], r"must end in \.gif or \.html"),
    ("long-component", ["reproduce", "--out", "{d}/" + "x" * 300], "bytes long"),
]


@pytest.mark.parametrize("argv, match", [c[1:] for c in OUT_IS_A_FILE], ids=[c[0] for c in OUT_IS_A_FILE])
def test_output_is_checked_before_the_work(argv, match, a_file, tmp_path, no_work, capsys):
    argv = [a.format(f=a_file, d=tmp_path) for a in argv]
    _error(argv, capsys, match)


def test_existing_results_are_refused_before_the_work(tmp_path, no_work, capsys):
    (tmp_path / "montecarlo.csv").write_text("old\n")
    _error(["montecarlo", "--out", tmp_path], capsys, "already holds montecarlo.csv; pass --force")
    assert (tmp_path / "montecarlo.csv").read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["montecarlo.csv"]
    (tmp_path / "simulate.json").write_text("{}\n")
    _error(["simulate", "--out", tmp_path], capsys, "already holds simulate.json; pass --force")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "notes.txt").write_text("mine\n")
    _error(["reproduce", "--out", tmp_path / "r"], capsys, r"holds files that reproduce does not write \(notes.txt\)")


def test_montecarlo_stream_and_resume_options(tmp_path, no_work, capsys):
    _error(["montecarlo", "--out", tmp_path, "--resume", "--force"], capsys, "pass one of them")
    (tmp_path / "montecarlo.partial.jsonl").write_text('{"hierlin_montecarlo_stream": 1}\n')
    _error(["montecarlo", "--out", tmp_path], capsys, "interrupted run; pass --resume to finish it or --force")


def test_montecarlo_seed_and_numbers(tmp_path, capsys):
    _error(["montecarlo", "--seed", "-1", "--out", tmp_path], capsys, "argument --seed: must be a nonnegative integer")
    _error(["montecarlo", "--n", "0", "--out", tmp_path], capsys, "argument --n: must be a positive integer")
    _error(["montecarlo", "--t-end", "nan", "--out", tmp_path], capsys, "argument --t-end: must be a positive number")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_dask_scheduler_is_a_quick_clear_error(tmp_path, capsys):
    pytest.importorskip("distributed")
    t0 = time.perf_counter()
    _error(["montecarlo", "--n", "2", "--executor", "dask", "--scheduler", f"tcp://127.0.0.1:{_free_port()}",
            "--connect-timeout", "1", "--out", tmp_path], capsys, "no Dask scheduler answered at tcp://127.0.0.1:")
    assert time.perf_counter() - t0 < 15  # was an OSError after 30 s
    _error(["montecarlo", "--n", "2", "--executor", "dask", "--scheduler", "no-port-here", "--out", tmp_path],
           capsys, "scheduler must be a Dask address")


CERTIFY = [
    ("period-zero", ["saddle", "--period", "0"], "--period 0: period must be positive"),
    ("radius-zero", ["circle", "--radius", "0"], "--radius 0: radius must be"),
    ("total-time-circle", ["circle", "--total-time", "3"], "--total-time does not apply to the circle reference"),
    ("radius-csv", ["{csv}", "--radius", "2"], "--radius does not apply to the waypoint file"),
    ("period-csv", ["{csv}", "--period", "2"], "--period does not apply to the waypoint file"),
    ("period-hover", ["hover", "--period", "2"], "--period does not apply to the hover reference"),
    ("offset-none", ["saddle", "--x0", "none", "--offset", "1", "0", "0"], "--offset moves the start"),
    ("unknown", ["spiral"], "neither a reference name"),
]


@pytest.mark.parametrize("argv, match", [c[1:] for c in CERTIFY], ids=[c[0] for c in CERTIFY])
def test_certify_refuses_options_that_do_not_apply(argv, match, tmp_path, capsys, monkeypatch):
    """``--period 0`` certified the default (``args.period or 7.0``); options of another kind of
    reference were ignored without a word."""
    monkeypatch.setattr(cli, "certify", lambda *a, **k: pytest.fail("certified despite a bad option"))
    csv = tmp_path / "wp.csv"
    csv.write_text("x,y,z\n0,0,0\n1,0,0\n2,1,0\n")
    _error(["certify"] + [a.format(csv=csv) for a in argv], capsys, match)


def test_simulate_options_that_do_not_apply(tmp_path, capsys, no_work):
    scen = tmp_path / "s.toml"
    scen.write_text('[reference]\nkind = "hover"\n[run]\nt_end = 0.1\n')
    _error(["simulate", scen, "--out", tmp_path / "o", "--period", "5"], capsys, "--period do not apply to a scenario file")
    _error(["simulate", "--csv"], capsys, "--csv writes result.csv into --out DIR")


SCENARIOS = [
    ("folder", None, "is a folder; pass the scenario's .toml file"),
    ("not-utf8", b'[reference]\nkind = "saddle"\n# \xff\n[run]\nt_end = 1.0\n', r"not UTF-8 text \(byte 0xff"),
    ("deep", b'[reference]\nkind = "saddle"\n[run]\nt_end = 1.0\n[output]\ncsv = ' + b"[" * 100_000 + b"]" * 100_000,
     "nested too deeply"),
    ("max-step-0", b'[reference]\nkind = "saddle"\n[solver]\nmax_step = 0\n[run]\nt_end = 1.0\n',
     r"\[solver\] max_step must be a positive"),
    ("t-end-1e15", b'[reference]\nkind = "saddle"\n[run]\nt_end = 1e15\n', r"run.t_end / run.dt .* samples to record"),
]


@pytest.mark.parametrize("content, match", [c[1:] for c in SCENARIOS], ids=[c[0] for c in SCENARIOS])
def test_bad_scenario_files_on_the_command_line(content, match, tmp_path, capsys):
    path = tmp_path / "s.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    err = _error(["simulate", path, "--out", tmp_path / "o"], capsys, match)
    assert str(path) in err


def test_animate_on_a_bad_result_folder(tmp_path, capsys):
    d = tmp_path / "r"
    d.mkdir()
    (d / "result.npz").write_bytes(b"not a zip")
    (d / "result.json").write_text("{not json")
    _error(["animate", d, "--out", tmp_path / "a.gif"], capsys, r"result.json is not valid JSON")
    (d / "result.json").write_text(json.dumps({"status": "completed"}))
    _error(["animate", d, "--out", tmp_path / "a.gif"], capsys, r"result.json is not a result of hierlin simulate")
    (d / "result.json").write_text(json.dumps({"status": "completed", "scenario": {"run": {"t_end": 1}},
                                               "scenario_file": "s.toml", "settings": {"params": {"l": 1.0}}}))
    _error(["animate", d, "--out", tmp_path / "a.gif"], capsys, r"result.npz cannot be read")
    assert not (tmp_path / "a.gif").exists()


def test_a_closed_pipe_ends_quietly():
    """``hierlin certify saddle | head -1``: a BrokenPipeError traceback before (the reader had
    gone when the output was written); now nothing on stderr and the status of a tool killed by
    SIGPIPE (141). The reader here closes its end before anything is written."""
    proc = subprocess.Popen([sys.executable, "-m", "hierlin.cli", "certify", "saddle", "--no-search"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert err == "", err
    assert proc.returncode == 141
