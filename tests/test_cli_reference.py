"""docs/cli.md is the reference generated from the Typer app, and it is current."""

from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
REGENERATE = ".venv/bin/python -m steering.cli.reference docs/cli.md"


def test_docs_cli_md_is_the_current_reference():
    from steering.cli.reference import render

    assert DOCS.is_file(), f"docs/cli.md is missing: generate it with `{REGENERATE}`"
    assert DOCS.read_text() == render(), f"docs/cli.md is not current: regenerate it with `{REGENERATE}`"


def test_the_reference_names_every_command_and_option():
    import typer

    from steering.cli import app

    text = DOCS.read_text()
    root = typer.main.get_command(app)

    def walk(group, ctx):
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            sub = typer.Context(command, info_name=name, parent=ctx)
            if hasattr(command, "commands"):
                yield from walk(command, sub)
            else:
                yield sub.command_path, command

    for path, command in walk(root, typer.Context(root, info_name="vla-steer")):
        assert f"### `{path}`" in text, path
        for param in command.params:
            if not param.hidden and param.param_type_name == "option":
                assert f"`{'/'.join([*param.opts, *param.secondary_opts])}" in text, (path, param.opts)
