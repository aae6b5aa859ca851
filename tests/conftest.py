import os

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, max_examples=60, deadline=None)
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def summer():
    from twin.scenario import load_scenario

    return load_scenario("kolkata-summer")


@pytest.fixture(scope="session")
def params(summer):
    return summer.params
