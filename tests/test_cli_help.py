"""The command line describes itself and the docs stay true to the repository (issue #16 item 8):
``hierlin --help`` lists every sub-command with a line of its own, ``--version`` prints the
version, every option of every sub-command has help text that shows its default, ``animate``
names the suffixes it writes; README and docs cite the paper instead of a file users lack, the
LICENSE agrees with pyproject, docs/scenarios.md counts the examples. The CLI in process
(``conftest.run_cli``), ``--version`` through subprocess."""
import argparse
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import hierlin
import hierlin.cli as cli
from conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
#: User-facing docs: everything but the developers' evidence file.
USER_DOCS = [ROOT / "README.md"] + sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "paper-discrepancies.md")


def _hierlin(*argv, cwd=None, columns=80):
    """The command line in process (argparse wraps help to $COLUMNS)."""
    return run_cli(*argv, cwd=cwd, columns=columns)


def _subparsers():
    action = next(a for a in cli._parser()._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_top_level_help_lists_every_command_with_a_line():
    proc = _hierlin("--help")
    assert proc.returncode == 0, proc.stderr
    names = list(_subparsers())
    assert len(names) >= 8 and set(cli.COMMANDS) <= set(names)
    for name in names:
        # one line each on an 80-column terminal: "    NAME  description"
        assert re.search(rf"^ {{4}}{re.escape(name)} +{re.escape(cli.COMMANDS[name])}$", proc.stdout, re.M), \
            f"{name} is not listed with its one-line description:\n{proc.stdout}"


def test_version():
    """End to end: the program as a user starts it, in a fresh interpreter."""
    proc = subprocess.run([sys.executable, "-m", "hierlin.cli", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"hierlin {hierlin.__version__}"
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert pyproject["project"]["version"] == hierlin.__version__


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_option_has_help_and_shows_its_default(name):
    """In-process on the parser: each option has help text; one with a real default shows it
    ("(default: X)", added by the formatter); one whose default is None says in words what
    happens without it. Then the sub-command's --help through subprocess shows those words."""
    p = _subparsers()[name]
    proc = _hierlin(name, "--help")
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.split())
    assert " ".join(cli.COMMANDS[name][1:].split()) in text  # the description heads the help
    for action in p._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        label = action.option_strings[-1] if action.option_strings else action.dest
        assert action.help, f"{name} {label} has no help text"
        flag = action.nargs == 0
        if flag or action.required or (not action.option_strings and action.nargs is None):
            continue  # a flag, a required option or a required positional has no default to show
        shown = p.formatter_class("hierlin")._get_help_string(action)
        assert "default" in shown, f"{name} {label}: the help does not state the default: {shown!r}"
        if "%(default)s" in shown:
            assert f"(default: {action.default})" in text, (name, label)


def test_montecarlo_help_shows_every_default():
    text = " ".join(_hierlin("montecarlo", "--help").stdout.split())
    for option, default in (("--n N", "32"), ("--controller", "sampled-data"), ("--period T", "7"),
                            ("--t-end S", "14"), ("--rate HZ", "200"), ("--seed SEED", "0"),
                            ("--executor", "local"), ("--connect-timeout S", "5.0")):
        after = text.split(option + " ", 2)[-1]
        assert f"(default: {default})" in after.split(" --")[0], (option, after[:200])


def test_quiet_is_everywhere():
    for name, p in _subparsers().items():
        assert "--quiet" in p.format_help(), name


def test_animate_names_the_suffixes_it_writes(tmp_path):
    proc = _hierlin("animate", tmp_path, "--out", tmp_path / "x.mp4")
    assert proc.returncode == 2
    assert "must end in .gif or .html (got '.mp4'); e.g. --out" in proc.stderr and "x.gif" in proc.stderr
    assert not (tmp_path / "x.mp4").exists()
    assert ".gif or .html" in " ".join(_hierlin("animate", "--help").stdout.split())


def test_docs_cite_the_paper_and_not_files_users_lack():
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "Feedback Control for a Drone with a Suspended Load via Hierarchical Linearization" in readme
    for doc in USER_DOCS:
        text = doc.read_text()
        for bad in (r"(?<![/\w])shared/", r"paper\.md", r"\bissue #\d", r"\bissue \d", r"the issue's", r"issue text"):
            found = re.search(bad, text, re.I)
            assert not found, f"{doc.name}: {found.group(0)!r} in user docs (cite the paper; say what, not which ticket)"
    assert "shared/paper.md" not in hierlin.__doc__


def test_license_agrees_with_pyproject():
    license_text = (ROOT / "LICENSE").read_text()
    assert license_text.startswith("MIT License")
    assert "Permission is hereby granted, free of charge" in license_text
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == {"text": "MIT"}
    assert "License :: OSI Approved :: MIT License" in project["classifiers"]
    assert "LICENSE" in (ROOT / "README.md").read_text()


def test_scenarios_doc_counts_the_examples():
    words = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight"}
    examples = sorted(p.name for p in (ROOT / "examples").glob("*.toml"))
    text = (ROOT / "docs" / "scenarios.md").read_text()
    assert f"ships {words[len(examples)]} scenario files" in " ".join(text.split())
    listed = re.findall(r"^\| `examples/([^`]+\.toml)` \|", text, re.M)
    assert sorted(listed) == examples
