import pytest


@pytest.fixture(scope="session")
def gaussian_field(open_body):
    """The joint-Gaussian skinning field of the open body (scale 0.12 m)."""
    from fite_core.skinning.gaussian import JointGaussianField

    return JointGaussianField(open_body, 0.12)
