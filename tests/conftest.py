"""Settings shared by the whole test suite."""

import pytest

# tiny with an 8^3 loop grid, one CG iteration, few IK tries and a 14-image budget (about 9 steps
# an episode): enough for the agents' plumbing and a learning signal, seconds per episode.
MICRO = {
    "recon.loop_shape": 8,
    "recon.loop_iterations": 1,
    "recon.final_shape": 8,
    "recon.iterations": 2,
    "robot.n_rolls": 2,
    "robot.n_seeds": 1,
    "acquisition.budget": 14,
}


@pytest.fixture
def micro():
    """The MICRO env overrides."""
    return dict(MICRO)


@pytest.fixture(scope="session")
def micro_session():
    """The MICRO env overrides, for session-scoped fixtures (a copy: never changed in place)."""
    return dict(MICRO)
