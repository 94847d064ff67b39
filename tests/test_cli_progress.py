"""Progress of long commands (issue #16 item 2): on a terminal every long sub-command shows
progress on stderr; piped, or with --quiet, it shows none. Each command's run on a terminal goes
through subprocess with stderr on a pseudo-terminal (the ``pty`` module, 100 columns), end to
end; its quiet and piped runs, and reproduce and compare (the longest), run in process
(``conftest.run_cli``, stderr a (fake) terminal or a pipe, where the program asks
``sys.stderr.isatty()`` as it does in a subprocess)."""
import fcntl
import io
import os
import pty
import re
import struct
import subprocess
import sys
import termios

import pytest

from hierlin import _util
from conftest import run_cli

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")

#: What a tqdm bar draws ("| 3/36 [") and what the stage lines of reproduce start with.
BAR = "%|"


def _run(argv, *, tty: bool, timeout=300):
    """Run ``python -m hierlin.cli argv``; stdout on a pipe, stderr on a pseudo-terminal
    (``tty``) or a pipe. Returns (status, stdout, stderr)."""
    cmd = [sys.executable, "-m", "hierlin.cli", *map(str, argv)]
    if not tty:
        proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)
        return proc.returncode, proc.stdout, proc.stderr
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the last writer of the terminal has gone
            break
        if not data:
            break
        chunks.append(data)
    out = proc.stdout.read().decode()
    proc.wait(timeout=timeout)
    proc.stdout.close()
    os.close(master)
    return proc.returncode, out, b"".join(chunks).decode("utf-8", errors="replace")


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory):
    """A result folder of ``hierlin simulate examples/paper.toml`` (for animate; in process)."""
    d = tmp_path_factory.mktemp("scen") / "run"
    proc = run_cli("simulate", os.path.join(EXAMPLES, "paper.toml"), "--out", d)
    assert proc.returncode == 0, proc.stderr
    return d


COMMANDS = {
    # name: (argv with {d} a fresh folder, what its progress shows on a terminal)
    "tune": (["tune", "saddle", "--speeds", "0.75", "1", "1.5", "--no-confirm"], "candidate"),
    "montecarlo": (["montecarlo", "--n", "6", "--t-end", "1", "--out", "{d}/mc"], "sample"),
    "reproduce": (["reproduce", "--out", "{d}/rep"], "[1/8"),
    "animate": (["animate", "{s}", "--out", "{d}/a.gif", "--frames", "4"], "frame"),
}


@pytest.mark.xdist_group("compare")
def test_compare_progress_on_a_terminal_only(compare_quick, monkeypatch, tmp_path):
    """compare (the suite's one run, in process on a terminal, conftest.compare_quick) draws
    its bars and ends with what it wrote, the trajectory figures too; with --quiet every bar and
    line of it is disabled from the start (its first one is asked for disabled, then the run is
    stopped: the rest of the run draws through the same switch)."""
    from hierlin.studies import compare as cmp

    d, proc, _ = compare_quick
    assert "run/s" in proc.stderr and BAR in proc.stderr, proc.stderr[-2000:]
    listed = proc.stdout[proc.stdout.rindex("wrote:\n"):].splitlines()[1:]
    assert listed == [f"  {d / n}" for n in cmp.FILES + tuple(s.figure for s in cmp.SCENARIOS(True))], listed
    assert all((d / n.strip()).is_file() for n in listed)
    asked = []

    class Stop(Exception):
        pass

    def first_bar(enabled, *a, **kw):
        asked.append(enabled)
        raise Stop

    monkeypatch.setattr(cmp, "progress_bar", first_bar)
    with pytest.raises(Stop):
        run_cli("compare", "--quick", "--quiet", "--out", tmp_path / "cmp", tty=True)
    assert asked == [False]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_progress_on_a_terminal_only(name, tmp_path, scenario_dir, monkeypatch):
    argv, mark = COMMANDS[name]

    def args(tag):
        d = tmp_path / tag
        d.mkdir()
        return [a.replace("{d}", str(d)).replace("{s}", str(scenario_dir)) for a in argv]

    if name == "reproduce":  # the longest (~15 s): in process on a (fake) terminal, up to its first stage line
        from hierlin.studies import reproduce as rep

        asked, real = [], rep.progress_line

        class Stop(Exception):
            pass

        def first_line(enabled, text):   # drawn, then the run stopped: every stage draws through this switch
            asked.append((enabled, text.startswith(mark), real(enabled, text)))
            raise Stop

        monkeypatch.setattr(rep, "progress_line", first_line)
        with pytest.raises(Stop):
            run_cli(*args("tty"), tty=True)
        assert asked == [(True, True, True)]   # asked for, the first of 8, and printed on the terminal
        return   # quiet and piped: test_reproduce_draws_nothing_quiet_or_piped (the piped run is the whole)
    else:  # on a pseudo-terminal, end to end
        status, out, err = _run(args("tty"), tty=True)
    assert status == 0, err
    assert mark in err, err[-2000:]
    assert BAR in err, err[-2000:]
    runs = [("quiet", ["--quiet"], True)]
    if name in ("tune", "montecarlo"):  # a bar, each way of drawing, piped
        runs.append(("pipe", ["-q"] if name == "tune" else [], False))
    for tag, extra, tty in runs:  # in process: stderr a fake terminal (quiet) or a pipe
        proc = run_cli(*(args(tag) + extra), tty=tty)
        status, out2, err = proc.returncode, proc.stdout, proc.stderr
        assert status == 0, err
        assert mark not in err and BAR not in err and "\r" not in err.replace("\r\n", ""), (tag, err[-2000:])
        assert out2.strip(), f"{tag}: the results are printed with --quiet and when piped too"


@pytest.mark.xdist_group("reproduce")
def test_reproduce_draws_nothing_quiet_or_piped(reproduced, monkeypatch, tmp_path):
    """Piped (the suite's one piped run, conftest.reproduced), reproduce prints its results and
    draws no stage line; with --quiet on a terminal its first stage line is asked for disabled
    (then the run is stopped: every stage draws through the same switch)."""
    from hierlin.studies import reproduce as rep

    _, proc = reproduced
    assert "[1/8" not in proc.stderr and "\r" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stdout.strip(), "the results are printed when piped"
    asked = []

    class Stop(Exception):
        pass

    def first_line(enabled, text):
        asked.append(enabled)
        raise Stop

    monkeypatch.setattr(rep, "progress_line", first_line)
    with pytest.raises(Stop):
        run_cli("reproduce", "--quiet", "--out", tmp_path / "rep", tty=True)
    assert asked == [False]


def test_every_command_takes_quiet():
    """--quiet is accepted by every sub-command (argparse would refuse it with status 2)."""
    import hierlin.cli as cli

    parser = cli._parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) >= set(cli.COMMANDS)
    for name, p in sub.choices.items():
        assert any("--quiet" in a.option_strings for a in p._actions), name
    proc = run_cli("certify", "saddle", "--no-search", "--quiet")
    assert proc.returncode == 0 and "REGULAR" in proc.stdout.upper() and proc.stderr == "", proc.stderr


class _FakeTerminal(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self._tty = tty

    def isatty(self):
        return self._tty


@pytest.mark.parametrize("tty", [True, False])
def test_progress_ticker_and_lines(monkeypatch, tty):
    """Work without a count (certify, codegen, a scenario run) shows its elapsed time on a
    terminal after the delay, and erases the line at the end; nothing off a terminal."""
    import time

    fake = _FakeTerminal(tty)
    monkeypatch.setattr(sys, "stderr", fake)
    with _util.progress_ticker(True, "working", delay=0.0, interval=0.01):
        time.sleep(0.1)
    assert _util.progress_line(True, "[1/2] stage") is tty
    assert _util.progress_line(False, "[2/2] stage") is False
    text = fake.getvalue()
    if tty:
        assert re.search(r"\rworking \.\.\. \d+ s", text) and text.count("[1/2] stage") == 1 and "[2/2]" not in text
        assert text.split("[1/2]")[0].endswith("\r")  # the ticker's line is erased before the next
    else:
        assert text == ""
    fake2 = _FakeTerminal(True)
    monkeypatch.setattr(sys, "stderr", fake2)
    with _util.progress_ticker(False, "quiet", delay=0.0, interval=0.01):
        time.sleep(0.05)
    with _util.progress_ticker(True, "quick", delay=5.0):
        pass  # done before the delay: nothing shown
    assert fake2.getvalue() == ""


def test_bar_width_on_a_terminal_without_a_size(monkeypatch):
    """A pseudo-terminal whose size was never set reports 0 columns, where tqdm draws an empty
    bar: the bar gets 80 columns there."""
    monkeypatch.setattr(os, "get_terminal_size", lambda fd=None: os.terminal_size((0, 0)))
    fake = _FakeTerminal(True)
    monkeypatch.setattr(sys, "stderr", fake)
    bar = _util.progress_bar(True, 4, unit="step")
    bar.update(4)
    bar.refresh()
    bar.close()
    assert "4/4" in fake.getvalue()
