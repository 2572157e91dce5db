"""Hypothesis profiles for the whole suite.

``make test`` (and CI) runs derandomized: the same examples every run, so a
pass or a failure repeats. ``make fuzz`` (``CDPR_FUZZ_RANDOM=1``) draws new
examples each run to look for new failures; a failing one found that way
goes into the test as an ``@example``.
"""

import os

from hypothesis import settings

settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("explore" if os.environ.get("CDPR_FUZZ_RANDOM") == "1" else "repeatable")


def pytest_collection_modifyitems(items):
    """Hand the real-time (``slow``) test files to the workers first.

    ``make test`` runs whole files per pytest-xdist worker in collection order; a
    minute-long file started last keeps one worker busy while the other idles.
    Longest first packs the two workers tighter. The order within each group stays.
    """
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
