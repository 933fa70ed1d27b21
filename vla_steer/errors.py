"""Errors a user can cause. The CLI prints their message (no traceback) and exits with code 2."""

from __future__ import annotations


class VlaSteerError(Exception):
    """Base class: the message names the file, key or value and what was expected."""


class DatasetError(VlaSteerError):
    """A demonstration file that is missing, unreadable or not in LIBERO's schema."""


class UnknownNameError(VlaSteerError):
    """An unknown task, style, preset or other name; the message lists the valid ones."""

    def __init__(self, kind: str, value: str, valid: list[str] | tuple[str, ...]):
        self.kind, self.value, self.valid = kind, value, list(valid)
        super().__init__(f"unknown {kind} {value!r}; expected one of: {', '.join(self.valid)}")


class ModelError(VlaSteerError):
    """A model directory or module that lacks a file, a key or an expected layout."""


class RunInUseError(VlaSteerError):
    """A run directory another process is writing (its episode log is locked)."""


#: The one flag that lets an artifact be used where it was not made (its recorded layer or model
#: differs from what the use asks); the output's config records that it was given.
ALLOW_MISMATCH = "--allow-mismatch"


def refuse_mismatch(
    where: str, recorded: str, asked: str, allow_mismatch: bool, error: type[VlaSteerError] = VlaSteerError
) -> None:
    """Refuse (``error``) an artifact ``where`` whose ``recorded`` identity differs from what its use
    ``asked``, unless ``allow_mismatch``: then warn once and go on."""
    message = f"{where} records {recorded}, but {asked}"
    if allow_mismatch:
        import warnings

        warnings.warn(f"{message} (used anyway: {ALLOW_MISMATCH})", UserWarning, stacklevel=3)
        return
    raise error(f"{message}; expected the same (pass {ALLOW_MISMATCH} to use it anyway)")


def check_prompt_length(positions: int, context: int, instruction: str, model: str) -> None:
    """Refuse (ModelError) an input of ``positions`` that does not fit ``model``'s ``context`` (the
    positions it was built for): past it a model runs on without a word and computes nonsense."""
    if positions > context:
        words = len(instruction.split())
        raise ModelError(
            f"instruction {instruction[:40]!r}... ({words} words) needs {positions} positions but {model} "
            f"takes at most {context}; expected a shorter instruction"
        )
