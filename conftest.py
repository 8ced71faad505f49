"""Repository-wide pytest options."""

import pytest


def pytest_addoption(parser):
    parser.addoption('--no-skips', action='store_true', help='fail the run if any test was skipped (CI)')


def pytest_sessionfinish(session, exitstatus):
    if not session.config.getoption('--no-skips'):
        return
    reporter = session.config.pluginmanager.get_plugin('terminalreporter')
    skipped = len(reporter.stats.get('skipped', [])) if reporter else 0
    if skipped:
        reporter.write_line(f'--no-skips: {skipped} test(s) were skipped; CI requires the whole suite to run', red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
