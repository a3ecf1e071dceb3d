"""How a command ends: a user error in one line (exit 1), Ctrl-C as an interruption (exit 130), however a
library reported it."""
from __future__ import annotations

import subprocess
import sys

import pytest

from gtfp.command import INTERRUPTED, run_command


def _wrapped_interrupt(argv):
    """What tensordict's ``to_module`` does with a KeyboardInterrupt raised inside it."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as err:
        raise RuntimeError("Converting a tensordict to boolean value is not permitted") from err


def _bad_input(argv):
    raise ValueError(f"{argv[0]}: line 3: not a number")


def test_errors_end_in_one_line_and_an_interruption_in_130(capsys):
    with pytest.raises(SystemExit) as done:
        run_command("prog", _wrapped_interrupt, [])
    assert done.value.code == INTERRUPTED == 130
    assert capsys.readouterr().err == "prog: interrupted; run the same command to resume\n"
    with pytest.raises(SystemExit) as done:
        run_command("prog", _bad_input, ["data.txt"])
    assert done.value.code == "prog: data.txt: line 3: not a number"
    with pytest.raises(TypeError):  # a bug is not a user error: its traceback stays
        run_command("prog", lambda argv: None + 1, [])


_SIGINT_SWALLOWED = """
import os, signal, time
from gtfp.command import run_command

signal.signal(signal.SIGINT, signal.default_int_handler)  # as from a terminal: a background job inherits SIG_IGN

def main(argv):
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
    except KeyboardInterrupt:
        pass  # a library that catches it and fails in its own words, the interrupt lost
    raise RuntimeError("Converting a tensordict to boolean value is not permitted")

run_command("prog", main)
"""


def test_a_real_sigint_ends_as_interrupted_even_when_a_library_swallows_it():
    done = subprocess.run([sys.executable, "-c", _SIGINT_SWALLOWED], capture_output=True, text=True, timeout=60)
    assert done.returncode == 130 and done.stderr == "prog: interrupted; run the same command to resume\n"


def test_help_states_each_default_once_and_never_none(capsys):
    from gtfp.pipeline.eval_command import main

    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "the --run seeds (default: all trained) --" in text and "extra radius (default: 0.0)" in text


def test_the_package_is_typed_and_exports_its_main_classes_lazily():
    from pathlib import Path

    import gtfp

    assert (Path(gtfp.__file__).parent / "py.typed").is_file()
    done = subprocess.run([sys.executable, "-c", "import sys, gtfp; print('torch' in sys.modules)"],
                          capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "False"  # importing gtfp loads nothing heavy
    import importlib

    for name in gtfp.__all__[1:]:
        module = importlib.import_module(gtfp._WHERE[name])
        assert getattr(gtfp, name) is getattr(module, name) and name in module.__all__
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        gtfp.Nope
