"""Test configuration: every test runs under a JIT variant (llvm_ad_rgb unless BSBLC_TEST_VARIANT says)."""
import os

import mitsuba as mi
import numpy as np
import pytest

VARIANT = os.environ.get("BSBLC_TEST_VARIANT", "llvm_ad_rgb")
mi.set_variant(VARIANT)


@pytest.fixture(autouse=True)
def restore_variant():
    """Tests that switch variants (test_registry.py) must not leave the next tests in another
    one: classes and structures defined at import time belong to the session's variant."""
    yield
    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)


@pytest.fixture(scope="module")
def env_file(tmp_path_factory):
    """A tiny, strongly non-uniform environment map (an EXR file)."""
    rng = np.random.default_rng(1)
    data = (rng.random((8, 16, 3)) ** 3 * 4 + 0.05).astype(np.float32)
    path = str(tmp_path_factory.mktemp("env") / "env.exr")
    mi.Bitmap(data).write(path)
    return path
