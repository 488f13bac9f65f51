"""`rmbp demo`, the README's first command: the project's own RGB-D scene, fused into two
fragments and registered, forward and inverse, against the truth from the camera poses."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rmbp_rs.demo import run_registration_demo


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    # One render and one pair of fragments (cached in the folder) for both directions.
    return tmp_path_factory.mktemp("demo")


@pytest.mark.parametrize("inverse", [False, True])
def test_demo_registers_its_own_scene(workdir, inverse, tmp_path):
    png = tmp_path / "demo.png"
    report = run_registration_demo(workdir, png=png, inverse=inverse)
    assert report.converged, report.reason
    assert report.rotation_error_deg < 2.0, report
    assert report.translation_error < 0.05, report
    assert report.num_inliers >= 20
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_command(tmp_path):
    completed = subprocess.run(
        [sys.executable, "-m", "rmbp_rs", "demo", "--json", "--png", str(tmp_path / "out.png")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert completed.returncode == 0, completed.stderr
    report = json.loads(completed.stdout)
    assert report["converged"] and report["rotation_error_deg"] < 2.0
    assert (tmp_path / "out.png").exists()


def test_demo_with_mvdesc_describes_the_rendered_images(workdir):
    pytest.importorskip("torch", reason="MVDesc needs torch")
    report = run_registration_demo(workdir, descriptor="mvdesc")
    assert report.converged, report.reason
    assert report.rotation_error_deg < 2.0 and report.translation_error < 0.05, report
    assert report.seconds["register.descriptors"] > 0
