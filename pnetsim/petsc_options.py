"""PETSc's options database read with errors for people (``pnetsim.errors.OptionsError``).

A value PETSc refuses raises ``petsc4py.PETSc.Error`` whose text is PETSc's traceback: an error
code, then ``[rank] Function() at file:line`` frames and PETSc's own message lines. Users see
the last message line (the most specific: "Unable to find requested KSP type cgg") and what
was being set up, on one line.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from petsc4py import PETSc

from pnetsim.errors import OptionsError

_RANK = re.compile(r"^\[\d+\]\s*")
_FRAME = re.compile(r"^\w+\(\) at \S+:\d+$")  # "SNESSetType() at .../snes.c:5121"


def petsc_reason(exc: PETSc.Error) -> str:
    """PETSc's own last message line in ``exc`` (its rank prefix and traceback frames dropped)
    and the error code: "Unable to find requested KSP type cgg (PETSc error 86)". Where a
    Python callback raised (petsc4py's error 101, which carries no message line), that
    exception instead: "ValueError in a pnetsim callback: … (PETSc error 101)"."""
    cause = exc.__cause__
    if cause is not None and not isinstance(cause, PETSc.Error):
        return f"{type(cause).__name__} in a pnetsim callback: {cause} (PETSc error {exc.ierr})"
    lines = [_RANK.sub("", line).strip() for line in str(exc).splitlines()[1:]]
    text = [line for line in lines if line and not _FRAME.match(line)]
    return f"{text[-1]} (PETSc error {exc.ierr})" if text else f"PETSc error {exc.ierr}"


def configure(call: Callable[[], object], what: str, hint: str) -> None:
    """``call()`` (``setFromOptions``, ``setUp``); where PETSc refuses, an ``OptionsError``
    naming ``what`` was being set up, PETSc's reason and ``hint``. Collective like ``call``:
    the options database is the same on every rank, so every rank raises alike."""
    try:
        call()
    except PETSc.Error as exc:
        raise OptionsError(
            f"PETSc could not set up the {what}: {petsc_reason(exc)}; {hint}"
        ) from None


def option_choice(name: str, choices: tuple[str, ...], default: str | None = None) -> str:
    """The PETSc option ``-name``, one of ``choices`` (``default``, or the first choice, where it
    is not set); any other value is an ``OptionsError`` naming the option and the value."""
    value = PETSc.Options().getString(name, choices[0] if default is None else default)
    if value not in choices:
        raise OptionsError(f"-{name}: must be one of {', '.join(choices)}, got {value!r}")
    return value


def option_bool(name: str, default: bool) -> bool:
    """The logical PETSc option ``-name`` (PETSc's spellings: true/false, yes/no, on/off, 1/0;
    given bare, true), ``default`` where it is not set; any other value is an ``OptionsError``
    naming the option and the value."""
    opts = PETSc.Options()
    try:
        return opts.getBool(name, default)
    except PETSc.Error:
        raise OptionsError(
            f"-{name}: must be true or false, got {opts.getString(name)!r}"
        ) from None
