"""Test-suite settings shared by every test module.

Hypothesis runs derandomized (the same examples every run, no example database) when ``CI`` is
set, as ``.ci/run`` does, so a CI failure reproduces locally with ``CI=1``; elsewhere it draws
new examples each run and prints a reproduction blob for every failure. ``HYPOTHESIS_PROFILE``
picks a profile explicitly.

The persistent compile cache stays off (``JAXRT_CACHE_DIR=""``) unless the caller set the
variable, so the suite neither reads nor fills the user's cache; the processes tests start
inherit that. ``tests/test_startup.py`` checks the cache itself in folders of its own.
"""

import os

os.environ.setdefault("JAXRT_CACHE_DIR", "")

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(
    os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev")
)


def pytest_report_header(config):
    import jaxrt

    where = os.path.dirname(jaxrt.__file__)
    return [
        f"jaxrt {jaxrt.__version__} imported from {where}",
        f"hypothesis profile: {settings().derandomize and 'ci (derandomized)' or 'dev'}",
    ]
