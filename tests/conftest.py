import numpy as np
import pytest
from hypothesis import settings

# Deterministic property tests (scipy's conftest pattern).
settings.register_profile("lisc", derandomize=True, database=None, deadline=None,
                          max_examples=40)
settings.load_profile("lisc")


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def paper_design():
    """The full design pipeline at the paper set (computed once per session)."""
    from controllers import run_design
    return run_design()
