"""Every registered ``sawam`` command's ``--help``: it exits 0, every argument has a help line and every option
with a default shows it. Generic over all commands (the branches of issue #28 fix the help of their own)."""
import argparse
import re

import pytest

from sawam.cli import build_parser, main


def _commands() -> dict[str, argparse.ArgumentParser]:
    """``{name: parser}`` of every registered ``sawam`` subcommand (argparse has no public accessor)."""
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _entries(text: str) -> dict[str, str]:
    """The option entries of a ``--help`` text: first option string -> its invocation and help, one line."""
    entries, key = {}, None
    for line in text.splitlines():
        m = re.match(r"  (-[\w-]+)", line)
        if m:
            key = m.group(1)
            entries[key] = line.strip()
        elif key and line.startswith("    "):
            entries[key] += " " + line.strip()
        else:
            key = None
    return entries


def _shows_default(action: argparse.Action) -> bool:
    return action.option_strings and action.default not in (None, False, [], (), argparse.SUPPRESS)


@pytest.mark.parametrize("name", _commands())
def test_every_command_has_help_for_every_flag_with_its_default(name, capsys):
    """``sawam NAME --help`` exits 0, gives every argument a help line and shows the default of every option that
    has one."""
    with pytest.raises(SystemExit) as done:
        main([name, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: sawam {name}")
    parser = _commands()[name]
    entries = _entries(text)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        flag = action.option_strings[0] if action.option_strings else action.dest
        assert action.help and action.help.strip() and action.help != argparse.SUPPRESS, f"sawam {name} {flag}: no help"
        if _shows_default(action):
            entry = entries[flag]
            value = f"{action.default:g}" if isinstance(action.default, float) else str(action.default)
            assert "default" in entry and value in entry, \
                f"sawam {name} {flag}: the help does not show the default {action.default!r}: {entry!r}"
