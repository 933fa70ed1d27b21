"""The options many commands share, as ``typing.Annotated`` types: one name, one help text and
one set of limits for each, so ``--quiet`` or ``--workers`` mean the same in every command.

A command's own default goes in its signature (``workers: Workers = 1``). ``--out`` names a
different thing in each command, so :func:`out` takes that command's help text. The model is
``--model`` everywhere; commands that took it as their first argument still do, through
:data:`OldModelArgument` and :func:`the_model`, with a one-line deprecation warning
(:class:`DeprecatedSpelling`).

Only typer (with its click) and the standard library are imported here (``vla-steer --help`` stays instant).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from typer.core import TyperArgument, TyperCommand


# ----- the command class ------------------------------------------------------------------------------
class _Command(TyperCommand):
    """A command whose usage line leaves out its hidden (deprecated) arguments, and which refuses a
    non-finite number (``nan``, ``inf``) in any of its float options, before its range check (nan
    passes ``min``/``max`` comparisons) and before it runs."""

    #: Parameter names of which exactly one must be given (see :meth:`Commands.command`).
    one_of: tuple[str, ...] = ()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for param in self.params:
            param.process_value = _finite_numbers(param, param.process_value)

    def invoke(self, ctx: typer.Context) -> Any:
        """Check the command's paths (outputs.py) before its body runs: nothing is loaded or written
        for an input that is not there or an output that cannot be written."""
        from .outputs import check_paths

        self._check_one_of(ctx.params)  # a usage rule first: which of the inputs to check depends on it
        outputs = {p.name: _output_kind(p) or (EITHER, False) for p in self.params if p.name == OUTPUT}
        check_paths(self.params, ctx.params, outputs)
        return super().invoke(ctx)

    def _check_one_of(self, values: dict[str, Any]) -> None:
        if self.one_of and sum(values.get(name) is not None for name in self.one_of) != 1:
            from vla_steer.errors import VlaSteerError

            flags = [p.opts[0] for p in self.params if p.name in self.one_of]
            raise VlaSteerError(f"give exactly one of {' or '.join(flags)}")

    def collect_usage_pieces(self, ctx: typer.Context) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if not (isinstance(param, TyperArgument) and param.hidden):
                pieces.extend(param.get_usage_pieces(ctx))
        return pieces


def _finite_numbers(param: Any, process: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    """``param.process_value`` that refuses a non-finite float: in the value it returns, or in the text
    given when it refuses the value (a range check says 'nan' is out of range, not what is wrong)."""

    def refuse(values: Iterator[float]) -> None:
        bad = next((v for v in values if not math.isfinite(v)), None)
        if bad is not None:
            from vla_steer.errors import VlaSteerError

            flag = param.opts[0] if getattr(param, "opts", None) else param.human_readable_name
            raise VlaSteerError(f"{flag} is {bad}; expected a finite number")

    def process_value(ctx: Any, value: Any) -> Any:
        try:
            result = process(ctx, value)
        except Exception:
            refuse(_floats(value, parse=True))
            raise
        refuse(_floats(result))
        return result

    return process_value


def _floats(value: Any, parse: bool = False) -> Iterator[float]:
    """The floats in an option's value (a float, or a tuple or list of them: repeated or paired
    options); ``parse``: also the text that reads as a float."""
    if isinstance(value, float):
        yield value
    elif isinstance(value, str) and parse:
        try:
            yield float(value)
        except ValueError:
            pass
    elif isinstance(value, (tuple, list)):
        for item in value:
            yield from _floats(item, parse)


class Commands(typer.Typer):
    """A group of commands (merged into `vla-steer` or named, like `sae`) made with :class:`_Command`."""

    def command(self, *args: Any, one_of: tuple[str, ...] = (), **kwargs: Any) -> Any:
        """typer's ``command``; ``one_of``: the names of parameters of which exactly one must be given
        (refused before the command's paths are checked or its body runs)."""
        kwargs.setdefault("cls", type("Command", (_Command,), {"one_of": tuple(one_of)}) if one_of else _Command)
        return super().command(*args, **kwargs)


# ----- numbers ---------------------------------------------------------------------------------------
def above_zero(value: Optional[float]) -> Optional[float]:
    """An option's callback refusing a number that is not above 0 (typer's ``min`` admits the bound)."""
    if value is not None and not value > 0:
        raise typer.BadParameter(f"{value:g} is not above 0; expected a positive number")
    return value


#: ``--lr`` of a training command (its default goes in the signature).
LearningRate = Annotated[float, typer.Option("--lr", callback=above_zero, help="Learning rate (above 0).")]


# ----- artifacts used where they were not made --------------------------------------------------------
#: ``--allow-mismatch``: use an artifact whose recorded identity (an SAE's layer, a steering spec's or a
#: direction's model) differs from what the command asks; the run's config.json records that it was given.
AllowMismatch = Annotated[
    bool,
    typer.Option(
        "--allow-mismatch",
        help="Use an artifact made elsewhere (an SAE trained at another layer, a direction or steering "
        "spec derived on another model) instead of refusing it; recorded in the output's config.",
    ),
]


# ----- the model ------------------------------------------------------------------------------------
_MODEL = "Model directory, or a shipped checkpoint's name (`vla-steer models`)."

#: ``--model`` of a command that needs one (given here or, deprecated, as the first argument).
Model = Annotated[Optional[str], typer.Option("--model", help=_MODEL + " Required.", show_default=False)]
#: ``--model`` where a command needs one and never took it as an argument.
RequiredModel = Annotated[str, typer.Option("--model", help=_MODEL)]
#: ``--model`` of a command that runs without one or has a default.
OptionalModel = Annotated[Optional[str], typer.Option("--model", help=_MODEL)]
#: ``evaluate``'s ``--model``: also the two baselines that are not models.
PolicyModel = Annotated[
    str, typer.Option("--model", help=_MODEL + " Or 'random' (the floor) or 'expert' (the scripted expert).")
]
#: The first argument that used to name the model; hidden, still read.
OldModelArgument = Annotated[Optional[str], typer.Argument(hidden=True, metavar="MODEL", show_default=False)]


class DeprecatedSpelling(FutureWarning):
    """An old spelling of an option or argument: it still works; the message says what to write."""


def deprecated(message: str) -> None:
    """One line on stderr under `vla-steer` (``warning: ...``); recorded where warnings are recorded."""
    warnings.warn(message, DeprecatedSpelling, stacklevel=3)


class _MissingModel(typer.BadParameter):
    def format_message(self) -> str:
        return "Missing option '--model'."


def the_model(option: Optional[str], argument: Optional[str], command: str) -> str:
    """The model a command was given: ``--model``, or the deprecated first argument (with a
    :class:`DeprecatedSpelling` warning); neither, or both, is a usage error (exit 2)."""
    if option is not None and argument is not None:
        raise typer.BadParameter(
            f"the model is given twice ({argument!r} as an argument): give --model only", param_hint="'--model'"
        )
    if argument is not None:
        deprecated(f"`vla-steer {command} MODEL` is deprecated: write `vla-steer {command} --model {argument}`")
        return argument
    if option is None:
        raise _MissingModel("", param_hint="'--model'")
    return option


# ----- where results go ---------------------------------------------------------------------------------
#: What an ``--out`` must be (checked before the command runs: steering/cli/outputs.py).
FILE, DIR, EITHER = "file", "directory", None
#: The parameter every command writes to (``--out``, or a command's OUT argument).
OUTPUT = "out"


def out(help: str, kind: Any = EITHER, may_be_input: bool = False) -> Any:
    """The ``--out`` option, with what this command writes there: a ``kind`` of path (FILE, DIR, or
    a function of the command's values choosing one), checked before the command runs, with the
    rest of the rule for outputs (writable, not an input, not the working directory);
    ``may_be_input``: the command writes into a folder it reads (frontier's default)."""
    option = typer.Option("--out", help=help)
    option.output_kind = (kind, may_be_input)
    return option


def dir_when(test: Callable[[dict[str, Any]], Any]) -> Callable[[dict[str, Any]], Optional[str]]:
    """An ``--out`` kind that depends on the command's other values: DIR where ``test(values)``, else FILE."""
    return lambda values: DIR if test(values) else FILE


def _output_kind(param: Any) -> Optional[tuple[Any, bool]]:
    """``(kind, may_be_input)`` of a parameter made by :func:`out`; None for any other."""
    info = getattr(getattr(param, "type_descriptor", None), "parameter_info", None)
    return getattr(info, "output_kind", None)


Overwrite = Annotated[
    bool,
    typer.Option(
        "--overwrite",
        help="Delete what OUT holds and start over (refused when OUT "
        "holds a file the command reads). Without it, a command that resumes "
        "keeps what OUT holds of a run with the same settings; anything else in "
        "OUT stops it (exit 2).",
    ),
]


# ----- progress -----------------------------------------------------------------------------------------
def _no_progress_bars(ctx: typer.Context, quiet: bool) -> bool:
    if quiet and not ctx.resilient_parsing:
        from .running import hide_progress_bars

        ctx.call_on_close(hide_progress_bars())
    return quiet


Quiet = Annotated[
    bool,
    typer.Option(
        "--quiet", help="No progress bars or stage lines (stderr), the libraries' included.", callback=_no_progress_bars
    ),
]


# ----- how the work is spread ------------------------------------------------------------------------------
Workers = Annotated[
    Optional[int],
    typer.Option(
        "--workers",
        min=1,
        help="Worker processes (1: the work runs in this process). Where no default is shown: batched on "
        "the CPU, one per core (at most 8) while each fills a batch; 1 for --batch 1, a GPU, or weights over 1 GiB.",
    ),
]
Executor = Annotated[str, typer.Option("--executor", help="Where workers run: local (a process pool) or ray.")]
Address = Annotated[
    Optional[str],
    typer.Option(
        "--address", help="With --executor ray: the cluster, 'auto' or host:port (none: a local Ray is started)."
    ),
]
#: Closed-loop episodes in lockstep by default: the fastest setting measured (benchmarks/end_to_end.py).
DEFAULT_BATCH = 16
Batch = Annotated[
    int,
    typer.Option(
        "--batch",
        min=1,
        help="Closed-loop episodes each worker runs in lockstep, in two lanes that take turns (one lane's "
        "policy call while the other's envs step on a thread of their own); 1: one episode at a time.",
    ),
]
Threads = Annotated[
    Optional[int],
    typer.Option(
        "--threads",
        min=1,
        help="Torch threads of this process (where no default is shown: torch's, one per core; "
        "evaluate --batch > 1: the cores its env threads leave). Give 1 when several processes share the CPU.",
    ),
]
Seed = Annotated[
    int, typer.Option("--seed", min=0, help="Seed of every random choice: the same seed gives the same numbers.")
]


# ----- loading models that ship code -----------------------------------------------------------------------
TrustRemoteCode = Annotated[
    bool,
    typer.Option(
        "--trust-remote-code",
        help="Build a model directory that ships its own Python code (config.json auto_map, "
        "e.g. an OpenVLA checkpoint) by running that code: only for a checkpoint you trust. Off: such a directory is "
        "refused.",
    ),
]
Device = Annotated[
    str,
    typer.Option(
        "--device",
        help="Where the policy runs: cpu, cuda or cuda:N (the tiny VLA; the envs stay on the CPU, "
        "stepping beside the policy's calls).",
    ),
]
UnnormKey = Annotated[
    Optional[str],
    typer.Option(
        "--unnorm-key",
        help="OpenVLA: the dataset in config.json's norm_stats whose action statistics un-normalise "
        "actions (needed to act when it has several).",
    ),
]


def as_path(value: Optional[str]) -> Optional[Path]:
    """A model given as text, as the path type the library functions take (None stays None)."""
    return None if value is None else Path(value)
