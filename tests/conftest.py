import pytest
import torch


def quadratic_objective(target: torch.Tensor):
    """Cost sum_t ||u_t - target_t||^2 for actions (N, H, nu)."""

    def objective(actions: torch.Tensor) -> torch.Tensor:
        return ((actions - target) ** 2).sum(dim=(1, 2))

    return objective


@pytest.fixture
def quad():
    return quadratic_objective
