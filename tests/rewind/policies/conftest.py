from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

# --import-mode=importlib keeps test directories off sys.path; the tiny seeded configs shared by
# these tests live next to this file in policy_helpers.py.
sys.path.insert(0, str(Path(__file__).parent))

from policy_helpers import synthetic_episodes

from rewind.data.episode import Episode


@pytest.fixture(autouse=True)
def _two_threads() -> None:
    torch.set_num_threads(2)


@pytest.fixture
def episodes() -> list[Episode]:
    return synthetic_episodes()
