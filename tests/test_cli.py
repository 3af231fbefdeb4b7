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


def test_ablate_is_a_typed_main_with_the_pipeline_section(tmp_path, capsys):
    # a missing dataset is one line naming it, before any model is loaded
    code = main(["ablate", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "nope" in err and "dataset folder" in err and len(err.splitlines()) == 1
    code = main(["ablate", "--data", str(tmp_path), "--out", str(tmp_path), "--tables",
                 "[decision, bogus]"])  # fmt: skip
    assert code == 2 and "names among" in capsys.readouterr().err
    # every pipeline setting is an option (dashes or underscores)
    with pytest.raises(SystemExit) as e:
        main(["ablate", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "--pipeline.consensus.recency" in text and "--depth_weights" in text


def test_underscored_spells_options_for_jsonargparse():
    from egoloc.utils.argv import underscored

    argv = ["--query-box=1,2", "--at-frame", "3", "--no-report", "x-y", "--", "--a-b"]
    assert underscored(argv, {"--no-report": "--report=false"}) == [
        "--query_box=1,2", "--at_frame", "3", "--report=false", "x-y", "--", "--a_b",
    ]  # fmt: skip
