"""`rewind render-tasks`: headless pictures of every task."""

import numpy as np
from PIL import Image

from rewind.cli import main
from rewind.sim import TASKS


def test_render_tasks_writes_one_picture_per_task(tmp_path):
    assert main(["render-tasks", "--out", str(tmp_path), "--size", "60x80"]) == 0
    for task in TASKS:
        image = np.asarray(Image.open(tmp_path / f"{task}.png"))
        assert image.shape == (60, 80, 3)
        assert image.std() > 10
