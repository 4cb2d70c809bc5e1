"""The command line's shape: lazy loading (start-up imports), the registry against the command
functions, and option defaults that come from the library's models, not from literals."""

import ast
import inspect
import json
import subprocess
import sys
from importlib import import_module
from pathlib import Path

import pytest
from typer.testing import CliRunner

from server.cli import app
from server.cli.app import COMMANDS, GROUP_HELP, load_command

CLI_DIR = Path(__file__).resolve().parents[3] / "server" / "cli"


def _modules_after(code: str) -> set[str]:
    """The module names a fresh interpreter holds after running ``code``."""
    script = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_importing_the_app_loads_neither_open3d_nor_scipy() -> None:
    loaded = _modules_after("import server.cli.app")
    for heavy in ("open3d", "scipy.stats", "scipy", "cv2", "pipeline.twin.render"):
        assert heavy not in loaded, heavy


@pytest.mark.parametrize("args", [["--help"], ["detect", "--help"], ["bench", "--help"]])
def test_help_lists_commands_without_importing_them(args: list[str]) -> None:
    code = (
        "import sys\nfrom server.cli import main\n"
        f"sys.argv = ['stalkbot', *{args!r}]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass"
    )
    loaded = _modules_after(code)
    commands = sorted(m for m in loaded if m.startswith("server.cli.") and m != "server.cli.app")
    assert not commands, commands
    assert "open3d" not in loaded and "scipy" not in loaded
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    group = args[0] if len(args) > 1 else ""
    for name in COMMANDS[group]:
        assert name in result.output
    if not group:
        for name in GROUP_HELP:
            assert name in result.output


def test_every_registered_command_loads_with_its_own_help() -> None:
    runner = CliRunner()
    for group, commands in COMMANDS.items():
        for name, entry in commands.items():
            command = load_command(name, entry)
            module, function = entry[0].split(":")
            doc = inspect.getdoc(getattr(import_module(f"server.cli.{module}"), function))
            assert doc is not None and doc.split("\n\n")[0].replace("\n", " ") == entry[1], (
                f"{group} {name}: the registry's help is not the docstring's first line"
            )
            assert command.name == name
            args = [group, name, "--help"] if group else [name, "--help"]
            result = runner.invoke(app, args)
            assert result.exit_code == 0, (args, result.output)
            assert "Usage" in result.output


def test_an_unknown_command_is_a_usage_error() -> None:
    result = CliRunner().invoke(app, ["detect", "cylindre"])
    assert result.exit_code == 2
    assert "No such command" in result.output


def _literal_number(node: ast.expr | None) -> bool:
    if isinstance(node, ast.UnaryOp):
        node = node.operand
    return isinstance(node, ast.Constant) and type(node.value) in (int, float)


def test_no_command_option_default_is_a_number_written_in_the_cli() -> None:
    """Numbers belong to the library's parameter models (read with ``common.default``)."""
    offenders = []
    for path in sorted(CLI_DIR.glob("*.py")):
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef):
                continue
            for arg, value in zip(
                fn.args.args[len(fn.args.args) - len(fn.args.defaults) :],
                fn.args.defaults,
                strict=True,
            ):
                if _literal_number(value):
                    offenders.append(f"{path.name}:{fn.name}({arg.arg}={ast.unparse(value)})")
    assert not offenders, offenders
