"""The dispatcher knows every subcommand and loads modules lazily."""

import importlib.util
import subprocess
import sys

from darhp import cli


def test_every_command_module_path_is_unique():
    paths = [p for p, _, _ in cli.COMMANDS]
    assert len(paths) == len(set(paths))


def test_every_command_module_exists_and_has_entry_points():
    for _, module, _ in cli.COMMANDS:
        assert importlib.util.find_spec(module) is not None, module
        mod = importlib.import_module(module)
        assert callable(mod.add_arguments) and callable(mod.main), module


def test_help_lists_commands_without_importing_subcommands():
    code = (
        "import sys; from darhp import cli; import contextlib, io\n"
        "buf = io.StringIO()\n"
        "with contextlib.redirect_stdout(buf):\n"
        "    try: cli.main(['--help'])\n"
        "    except SystemExit: pass\n"
        "print('darhp.sim' in sys.modules, 'darhp.service' in sys.modules, 'evaluate' in buf.getvalue())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.split() == ["False", "False", "True"]
