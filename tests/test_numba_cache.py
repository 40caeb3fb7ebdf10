"""numba's cache must live in the folder keyed by the compiled sources (sitl/__init__.py), whichever
package a program imports first: numba reads NUMBA_CACHE_DIR once, when it is first imported, and
its own cache beside the sources checks only the timestamp of the file of the function it loads."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("first_import", ["mavlink_bridge.px4_wire", "mavlink_bridge.px4", "sitl.kernel"])
def test_numba_cache_dir_is_the_keyed_folder_whatever_is_imported_first(first_import, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-c", f"import {first_import}, numba.core.config as c; print(c.CACHE_DIR)"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    cache_dir = Path(out.stdout.strip())
    assert cache_dir.parent == tmp_path / "sitl-multicopter" and cache_dir.name.startswith("numba-")
