"""Errors meant for people: each names its cause."""

from __future__ import annotations

import subprocess

#: How the command line states an error, on one line of stderr (argparse's own form for
#: ``prog = "pnetsim"``); the implicit bench's workers print theirs alike, for it to read back.
ERROR_PREFIX = "pnetsim: error: "


def worker_reason(res: subprocess.CompletedProcess) -> str:
    """A failed worker's own one-line error ("pnetsim: error: …"), else its last line of
    output and exit status (a crash: rerun the worker command to see it)."""
    lines = [line.strip() for line in res.stderr.splitlines() if line.strip()]
    for line in lines:
        if line.startswith(ERROR_PREFIX):
            return line.removeprefix(ERROR_PREFIX)
    last = next((line for line in reversed(lines) if not line.startswith("-")), "no output")
    return f"exit status {res.returncode}, last line: {last}; rerun: {' '.join(res.args)}"


class PnetsimError(RuntimeError):
    """Base class of every error pnetsim raises on purpose (the CLI prints it on one line)."""


class SceneError(PnetsimError, ValueError):
    """A scene file (or a command-line override of it) is invalid.

    ``key`` is the dotted path of the offending entry, e.g. ``materials.sand.nu``.
    """

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"{key}: {problem}")


class SimulationError(PnetsimError):
    """A run cannot continue (unstable step, particle left the domain, NaN, ...)."""


class OptionsError(PnetsimError):
    """PETSc refused a command-line option's value (a type it does not have, a number that is
    not one, more processes per axis than the job has)."""
