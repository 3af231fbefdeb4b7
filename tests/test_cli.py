"""The ``egoloc`` command: global options, and the commands that parse their own arguments."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

from egoloc.cli import OWN_PARSER, SUBCOMMANDS, main


def test_options_before_an_own_parser_command_are_egolocs(tmp_path, capsys):
    code = main(
        ["-v", "locate", "--video", str(tmp_path / "v.mp4"), "--query", str(tmp_path / "k.jpg")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "The query photo" in err and "does not exist" in err
    assert logging.getLogger("egoloc").level == logging.DEBUG
    with pytest.raises(SystemExit) as e:  # -v after the command is not one of its options
        main(["locate", "-v", "--video", "v.mp4", "--query", "k.jpg"])
    assert e.value.code == 2


def test_listing_the_commands_imports_none_of_them():
    assert OWN_PARSER <= set(SUBCOMMANDS)
    modules = sorted(module for module, _ in SUBCOMMANDS.values())
    code = (
        "import sys, egoloc.cli; egoloc.cli.build_parser(); "
        f"sys.exit(any(m in sys.modules for m in {modules!r}))"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
