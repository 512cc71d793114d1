"""Shared fixtures: named standard plants, as python-control's tests name their systems."""

import gc

import pytest

from servotune.kernel.model import PAPER_MODEL, FopdtModel

# Plants the tests sweep so that nothing is tuned to the paper's one.
STANDARD_PLANTS = {
    "paper": PAPER_MODEL,
    "fast-lag": FopdtModel(1.5, 0.15, 0.02),
    "slow-lag": FopdtModel(0.6, 0.9, 0.06),
    "integer-delay": FopdtModel(1.0, 0.4, 0.03),
    "no-delay": FopdtModel(2.0, 0.3, 0.0),
}


@pytest.fixture
def paper_model():
    return PAPER_MODEL


@pytest.fixture(params=list(STANDARD_PLANTS), ids=list(STANDARD_PLANTS))
def standard_plant(request):
    return STANDARD_PLANTS[request.param]


@pytest.fixture(autouse=True, scope="session")
def _one_cli_parser():
    """The in-process CLI tests call ``servotune.cli.main`` hundreds of times, and each call built
    the whole argument parser again (every command registering its options). The parser is
    deterministic and ``parse_args`` leaves it unchanged, so the run builds it once."""
    import functools

    import servotune.cli

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(servotune.cli, "build_parser", functools.lru_cache(maxsize=None)(servotune.cli.build_parser))
        yield


@pytest.fixture(autouse=True)
def _paced_runs_collect_only_the_tests_objects():
    """A paced run makes a full garbage collection before its first cycle (``runtime.loop``'s
    ``_PausedCollector``): in this process's heap, everything earlier tests left, each costs 0.1-0.5 s,
    on about a hundred runs. What existed before the test is frozen out of the collector's sight
    for the test (``gc.freeze`` moves it to the permanent generation; it is given back after), so a
    run's collection walks only what the test made; the run still collects, freezes, disables and
    unfreezes as on the rig."""
    gc.freeze()
    yield
    gc.unfreeze()
