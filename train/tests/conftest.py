import os
import subprocess

import numpy as np
import pytest
from PIL import Image

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="session")
def thermalloc_bin():
    """The engine's command line: THERMALLOC_BIN, else a release build of this checkout."""
    path = os.environ.get("THERMALLOC_BIN") or os.path.join(ROOT, "target", "release", "thermalloc")
    if not os.path.exists(path):
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
    return path


def write_png(path, arr):
    Image.fromarray(arr).save(path)
    return path


def random_frame(rng, h, w, sixteen):
    y, x = np.mgrid[0:h, 0:w]
    base = 0.3 + 0.3 * y / h + 0.2 * np.sin(x / 5.0) + rng.uniform(-0.05, 0.05, (h, w))
    base = np.clip(base, 0, 1)
    return (4000 + base * 8000).astype(np.uint16) if sixteen else (base * 255).astype(np.uint8)
