"""tune_malloc: applied once on Linux/glibc, and not at all with the opt-out environment variable."""

from __future__ import annotations

import subprocess
import sys

import pytest

CODE = "from torchrl_mgspa.training.malloc import tune_malloc; a = tune_malloc(); b = tune_malloc(); print(a, a is b)"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_tune_malloc_applies_once_and_honours_the_opt_out():
    on = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=60)
    assert on.returncode == 0, on.stderr
    assert on.stdout.strip() == "{'mmap_threshold': 268435456, 'trim_threshold': 1073741824} True"
    off = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=60,
                         env={"TORCHRL_MGSPA_NO_MALLOC_TUNING": "1", "PATH": "/usr/bin:/bin"})
    assert off.returncode == 0, off.stderr
    assert off.stdout.strip() == "None True"
