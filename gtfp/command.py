"""How every command of gtfp ends (the recipes, ``python -m gtfp.eval``): a user error in one line,
Ctrl-C as an interruption with exit status 130, never as a traceback or an error."""
from __future__ import annotations

import argparse
import signal
import sys
from typing import Any, Callable, Sequence

__all__ = ["INTERRUPTED", "USER_ERRORS", "DefaultsHelpFormatter", "run_command"]

INTERRUPTED = 130
"""The exit status of a run stopped by Ctrl-C (128 + SIGINT, as a shell reports it)."""
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, RuntimeError)
"""What a recipe reports in one line: bad input, a file it cannot read or write (a full disk), a failed stage."""


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each option's default, once: not where its help already says it, and not for
    an option whose default is "not given" (``None``, ``False``, empty)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help = action.help or ""
        unset = action.default is None or action.default is False or action.default == [] \
            or action.default == argparse.SUPPRESS
        if "default" in help.lower() or unset:
            return help
        return super()._get_help_string(action)


def _interrupted(err: BaseException) -> bool:
    """Whether ``err`` is, or came from, a ``KeyboardInterrupt``: libraries wrap it (tensordict's
    ``to_module`` turns it into ``RuntimeError: Converting a tensordict to boolean value ...``)."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return True
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return False


def run_command(prog: str, main: Callable[[list[str]], Any], argv: Sequence[str] | None = None,
                errors: tuple[type[BaseException], ...] = USER_ERRORS) -> None:
    """``main(argv)`` (default: ``sys.argv[1:]``) as a command: exits 1 with ``prog: message`` on one of
    ``errors``, and :data:`INTERRUPTED` with ``prog: interrupted; ...`` on Ctrl-C.

    Ctrl-C is recognised however a library reported it: a SIGINT handler records that one arrived
    (then raises ``KeyboardInterrupt`` as Python's own does), so whatever exception it became, the run
    ends as interrupted, not as an error. Every stage resumes from its checkpoints, hence the advice.
    """
    sigint = {"seen": False}

    def on_sigint(signum: int, frame: Any) -> None:
        sigint["seen"] = True
        signal.default_int_handler(signum, frame)

    installed = signal.getsignal(signal.SIGINT) is signal.default_int_handler  # not if ignored (a background job)
    if installed:
        signal.signal(signal.SIGINT, on_sigint)
    try:
        main(list(sys.argv[1:] if argv is None else argv))
    except BaseException as err:
        if sigint["seen"] or _interrupted(err):
            print(f"{prog}: interrupted; run the same command to resume", file=sys.stderr, flush=True)
            sys.exit(INTERRUPTED)
        if isinstance(err, errors):
            sys.exit(f"{prog}: {err}")
        raise
    finally:
        if installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
