"""Every command's --help, and each subcommand's, prints its usage and exits 0 (an option's help
text with a bare '%' once made argparse raise TypeError for drisf-replay --help and drisf-eval)."""

from __future__ import annotations

import importlib
import re

import pytest

COMMANDS = {
    'drisf-replay': 'drisf_ros.bag.replay',
    'drisf-fleet': 'drisf_ros.bag.fleet',
    'drisf-eval': 'drisf_ros.eval.cli',
    'drisf-bench': 'drisf_ros.bench.cli',
    'drisf-demo': 'drisf_ros.eval.demo',
    'drisf-bags': 'bags.tools',
}


def _help(main, argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        main([*argv, '--help'])
    out = capsys.readouterr().out
    assert stop.value.code == 0, (argv, out)
    assert out.startswith('usage:'), (argv, out[:200])
    return out


def test_the_commands_are_those_setup_py_installs() -> None:
    text = open('setup.py').read()
    installed = set(re.findall(r"'(drisf-[a-z]+) = ", text))
    assert set(COMMANDS) <= installed, installed


@pytest.mark.parametrize('command', sorted(COMMANDS))
def test_help_of_every_command_and_subcommand(command: str, capsys) -> None:
    main = importlib.import_module(COMMANDS[command]).main
    out = _help(main, [], capsys)
    usage = out.split('\n\n', 1)[0]
    found = re.search(r'\{([a-z0-9_,-]+)\}', usage)
    subcommands = found.group(1).split(',') if found else []
    if command in ('drisf-eval', 'drisf-bench', 'drisf-bags'):
        assert subcommands, usage
    for sub in subcommands:
        _help(main, [sub], capsys)
