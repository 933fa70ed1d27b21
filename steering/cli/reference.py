"""The CLI reference (docs/cli.md), rendered from the Typer app: every command with its usage, help,
arguments and options, grouped as `vla-steer --help` groups them.

Regenerate: ``python -m steering.cli.reference docs/cli.md`` (no path: print it).
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path
from typing import Any, Optional

import typer
from typer.core import TyperArgument, TyperOption

INTRO = """\
# CLI reference

Every command of `vla-steer`, generated from the command definitions by
`python -m steering.cli.reference docs/cli.md` (tests/test_cli_reference.py fails when this file is
not current). `vla-steer COMMAND --help` prints the same.

## Conventions

- **Exit codes**: 0 done; 1 the work could not be done (for example every episode of a run
  crashed); 2 a usage or input error, printed as one line `error: ...` with no traceback; 130
  interrupted (Ctrl-C).
- **Warnings** are one line each on stderr: `warning: ...`. A deprecated spelling still works and
  warns once, saying what to write instead.
- **The model** is `--model` in every command: a model directory or a shipped checkpoint's name
  (`vla-steer models`). Commands that used to take it as their first argument still accept that
  (deprecated). A command whose one input is a file or a run takes it as an argument (`report RUN`,
  `experiment run SPEC`, `render-demo DEMOS`, `sae frontier SWEEPS...`).
- **Runs and `--overwrite`**: a command that writes a run (a folder or store it fills as it works)
  resumes what `--out` holds when it was made with the same settings, and stops (exit 2) when it
  holds anything else or when the command cannot resume and `--out` is not empty. `--overwrite`
  deletes `--out` and starts over; it is refused when `--out` holds a file the command reads.
  Commands that write single files replace them (each file is written atomically).
- **Progress** goes to stderr; `--quiet` turns off every progress bar and stage line of the
  command, the libraries' included.
- **Shared options** mean the same everywhere: `--seed` (every random choice), `--workers`
  (processes), `--executor` / `--address` (local pool or Ray), `--batch` (closed-loop episodes in
  lockstep per worker), `--threads` (torch threads of the process), `--trust-remote-code`,
  `--unnorm-key`.
"""

_DEPRECATED_ARGUMENTS = {"old_model": "the model as the first argument: write `--model MODEL`"}


def _text(help_text: Optional[str]) -> str:
    """Help as Markdown: the escapes for rich's markup dropped, paragraphs kept, lines joined."""
    if not help_text:
        return ""
    paragraphs = inspect.cleandoc(help_text).replace("\\[", "[").split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in paragraphs)


def _range(param: Any) -> str:
    low, high = getattr(param, "min", None), getattr(param, "max", None)
    if low is None and high is None:
        return ""
    if high is None:
        return f" (>= {low})"
    if low is None:
        return f" (<= {high})"
    return f" ({low} to {high})"


def _type(param: Any, ctx: typer.Context) -> str:
    shown = param.display_type(ctx).strip("<>")
    shown = shown.removeprefix("list[").removesuffix("]") if param.multiple else shown
    return shown.replace(" range", "").upper() + _range(param)


def _default(param: Any) -> Optional[str]:
    default = param.default
    if param.is_flag:
        if param.secondary_opts:
            return (param.opts if default else param.secondary_opts)[0]
        return None
    if default is None or default == "" or param.required or callable(default):
        return None
    if isinstance(default, (list, tuple)):
        return " ".join(str(v) for v in default) if default else None
    return str(default)


def _option(param: Any, ctx: typer.Context) -> str:
    names = "/".join([*param.opts, *param.secondary_opts])
    kind = "" if param.is_flag else " " + _type(param, ctx)
    notes = ["required"] if param.required else []
    default = _default(param)
    if default is not None:
        notes.append(f"default `{default}`")
    if param.multiple:
        notes.append("repeatable")
    line = f"- `{names}{kind}`" + (f" ({', '.join(notes)})" if notes else "")
    help_text = _text(param.help)
    return line + (f": {help_text}" if help_text else "")


def _argument(param: Any) -> str:
    name = (param.metavar or param.name or "").upper()
    notes = ["required" if param.required else "optional"] + (["one or more"] if param.nargs == -1 else [])
    help_text = _text(getattr(param, "help", None))
    return f"- `{name}` ({', '.join(notes)})" + (f": {help_text}" if help_text else "")


def _usage(command: Any, ctx: typer.Context) -> str:
    pieces = [ctx.command_path, "[OPTIONS]"]
    for param in command.params:
        if isinstance(param, TyperArgument) and not param.hidden:
            name = (param.metavar or param.name or "").upper() + ("..." if param.nargs == -1 else "")
            pieces.append(name if param.required else f"[{name}]")
    return " ".join(pieces)


def _command(command: Any, ctx: typer.Context) -> list[str]:
    usage = _usage(command, ctx)
    lines = [f"### `{ctx.command_path}`", "", f"```\n{usage}\n```", ""]
    if command.help:
        lines += [_text(command.help), ""]
    shown = [p for p in command.params if not p.hidden]
    arguments = [p for p in shown if isinstance(p, TyperArgument)]
    options = [p for p in shown if isinstance(p, TyperOption)]
    if arguments:
        lines += ["Arguments:", "", *(_argument(p) for p in arguments), ""]
    if options:
        lines += ["Options:", "", *(_option(p, ctx) for p in options), ""]
    deprecated = [_DEPRECATED_ARGUMENTS[p.name] for p in command.params if p.name in _DEPRECATED_ARGUMENTS]
    deprecated += [
        f"`{'/'.join([*p.opts, *p.secondary_opts])}`" for p in command.params if isinstance(p, TyperOption) and p.hidden
    ]
    if deprecated:
        lines += ["Deprecated, still accepted: " + "; ".join(deprecated) + ".", ""]
    return lines


def _walk(group: Any, ctx: typer.Context) -> list[tuple[str, Any, typer.Context]]:
    """(panel, command, its context) of every command under ``group``, in the order --help lists them."""
    found = []
    for name in group.list_commands(ctx):
        command = group.get_command(ctx, name)
        if command is None or command.hidden:
            continue
        sub = typer.Context(command, info_name=name, parent=ctx)
        panel = getattr(command, "rich_help_panel", None) or "Commands"
        if hasattr(command, "commands"):
            found += [(panel, c, c_ctx) for _, c, c_ctx in _walk(command, sub)]
        else:
            found.append((panel, command, sub))
    return found


def render(app: Optional[typer.Typer] = None) -> str:
    """docs/cli.md: the conventions, a contents list, then every command."""
    if app is None:
        from steering.cli import app
    root = typer.main.get_command(app)
    ctx = typer.Context(root, info_name="vla-steer")
    commands = _walk(root, ctx)
    panels: dict[str, list[tuple[Any, typer.Context]]] = {}
    for panel, command, sub in commands:
        panels.setdefault(panel, []).append((command, sub))
    lines = [INTRO, "## Commands", ""]
    for panel, members in panels.items():
        names = ", ".join(
            f"[`{c.command_path.removeprefix('vla-steer ')}`](#{_anchor(c.command_path)})" for _, c in members
        )
        lines.append(f"- **{panel}**: {names}")
    lines.append("")
    for panel, members in panels.items():
        lines += [f"## {panel}", ""]
        for command, sub in members:
            lines += _command(command, sub)
    return "\n".join(lines).rstrip() + "\n"


def _anchor(heading: str) -> str:
    """GitHub's anchor of a `### \\`vla-steer x y\\`` heading."""
    return "".join(ch for ch in heading.lower().replace(" ", "-") if ch.isalnum() or ch in "-_")


def main(argv: Optional[list[str]] = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if argv:
        Path(argv[0]).write_text(text)
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
