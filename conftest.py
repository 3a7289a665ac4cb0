"""pytest for the whole repository (python/tests and train/tests): under CI a skipped test is a
failed test, so a run that could not check something says so instead of passing."""

import os


def pytest_sessionfinish(session, exitstatus):
    if os.environ.get("CI") != "true":
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        names = ", ".join(r.nodeid for r in skipped[:10])
        print(f"\nconftest.py: {len(skipped)} tests skipped under CI=true (a failure): {names}")
        session.exitstatus = 1
