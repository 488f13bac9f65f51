"""The package as users get it: the stub matches the built module, the abi3 wheel installs into a
fresh virtual environment and imports, the engine survives fork, import stays light."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest

import rmbp_rs

REPO = Path(__file__).resolve().parents[1]


def test_stub_matches_the_built_module():
    completed = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "rmbp_rs._core", "--ignore-missing-stub"],
        capture_output=True,
        text=True,
        cwd=REPO / "tests",  # not the repo root: stubtest must see the installed package
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr


def test_wheel_installs_into_a_fresh_venv(tmp_path):
    wheel = os.environ.get("RMBP_WHEEL")
    if not wheel:
        pytest.skip("RMBP_WHEEL is not set: scripts/test.sh builds the wheel and sets it")
    environment = tmp_path / "venv"
    venv.create(environment, with_pip=True)
    python = environment / "bin" / "python"
    subprocess.run([python, "-m", "pip", "install", "-q", wheel], check=True, timeout=600)
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    # Both packages, and the MVDesc weights the pipeline loads by default, ship in the wheel.
    for name in ("rmbp_rs/__init__.py", "rmbp_rs/py.typed", "mvdesc/model.py", "mvdesc/py.typed", "mvdesc/weights/mvdesc-32.pt"):
        assert name in names, name
    code = "import rmbp_rs, mvdesc, numpy as np; m = rmbp_rs.putative_matches(np.eye(3), np.eye(3)); print(len(m))"
    completed = subprocess.run([python, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip() == "3"
    assert (environment / "bin" / "rmbp").exists()


def test_import_is_light():
    code = "import sys, rmbp_rs; bad = {'torch', 'open3d'} & set(sys.modules); print(sorted(bad))"
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert completed.stdout.strip() == "[]"


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_engine_works_in_a_forked_child():
    rng = np.random.default_rng(0)
    source = rng.random((2000, 32), dtype=np.float32)
    rmbp_rs.putative_matches(source, source)  # start the thread pool in the parent first
    pid = os.fork()
    if pid == 0:  # child: must not hang on the parent's pool
        try:
            matches = rmbp_rs.putative_matches(source, source)
            os._exit(0 if len(matches) == 2000 else 1)
        except BaseException:
            os._exit(2)
    deadline_status = None
    for _ in range(600):
        finished, status = os.waitpid(pid, os.WNOHANG)
        if finished:
            deadline_status = status
            break
        import time

        time.sleep(0.1)
    if deadline_status is None:
        os.kill(pid, 9)
        pytest.fail("the forked child hung")
    assert os.waitstatus_to_exitcode(deadline_status) == 0
