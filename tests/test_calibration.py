"""Calibrate once: CameraCalibration and its file, phasepose.calibrate, the stack and the command line.

Oracle: the distortion the renders were made with (examples/lens_render.py), within the
stated sigma; the files round-trip exactly.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import phasepose
from phasepose import cli
from phasepose._output import read_poses

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import lens_render as lr

PERIODIC = phasepose.PeriodicPattern(period_um=9.0)
SHAPE = (320, 384)
LENS_CENTER = (-30.0, 25.0)
K1 = lr.lens_for_corner_shift(2.0, SHAPE, LENS_CENTER)


def _frames(n, seed, noise=20.0, prism=(0.0, 0.0)):
    """Frames through one lens at different poses, each with its own shear and anisotropy."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        fld = lr.Field(center_um=tuple(rng.uniform(0, 9, 2)), theta=rng.uniform(-0.7, 0.7), pixel_um=1.0,
                       strain=lr.strain(rng.uniform(-0.004, 0.004), rng.uniform(-0.003, 0.003), rng.uniform(0, 3)),
                       k1=K1, lens_center_px=LENS_CENTER, prism=prism)
        out.append((lr.render(PERIODIC, fld, SHAPE, noise=noise, rng=rng), fld))
    return out


@pytest.fixture(scope="module")
def frames():
    return _frames(3, seed=11)


@pytest.fixture(scope="module")
def calibration(frames):
    return phasepose.calibrate(np.array([f for f, _ in frames]), PERIODIC)


# The calibration object and its file -------------------------------------------------------------


def test_calibration_validation():
    cal = phasepose.CameraCalibration(k1=0.003, shape_px=(856, 1024))
    assert cal.radius_px == pytest.approx(0.5 * math.hypot(856, 1024))
    assert math.isnan(cal.sigma_k1)
    with pytest.raises(ValueError, match="give radius_px"):
        phasepose.CameraCalibration(k1=0.003)
    with pytest.raises(ValueError, match="k1 must be finite"):
        phasepose.CameraCalibration(k1=math.nan, radius_px=100.0)
    with pytest.raises(ValueError, match="center_px must be a pair"):
        phasepose.CameraCalibration(center_px=(1.0,), radius_px=100.0)
    with pytest.raises(ValueError, match="radius_px must be positive"):
        phasepose.CameraCalibration(radius_px=-1.0)
    with pytest.raises(ValueError, match="covariance must be a finite 6 x 6"):
        phasepose.CameraCalibration(radius_px=100.0, covariance=np.eye(3))
    with pytest.raises(ValueError, match="shape_px must be a pair"):
        phasepose.CameraCalibration(shape_px=(10.5, 20))


def test_save_load_round_trip_and_errors(tmp_path, calibration):
    p = tmp_path / "cal.json"
    calibration.save(p)
    back = phasepose.CameraCalibration.load(p)
    assert back == calibration
    np.testing.assert_array_equal(back.covariance, calibration.covariance)
    assert back.frames == 3 and back.shape_px == SHAPE
    d = json.loads(p.read_text())
    assert d["format"] == "phasepose.CameraCalibration" and d["version"] == 2
    # malformed files name the problem
    for data, match in (({"k1": 0.1}, "not a phasepose camera calibration"),
                        ({**d, "version": 99}, "newer than this phasepose reads"),
                        ({k: v for k, v in d.items() if k != "k2"}, "missing k2"),
                        ({**d, "k1": "big"}, "k1 must be a number"),
                        ({**d, "covariance": [[1, 2]]}, "covariance must be a finite 6 x 6")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(data))
        with pytest.raises(ValueError, match=match):
            phasepose.CameraCalibration.load(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        phasepose.CameraCalibration.load(bad)
    with pytest.raises(FileNotFoundError):
        phasepose.CameraCalibration.load(tmp_path / "none.json")


# calibrate ---------------------------------------------------------------------------------------


def test_calibrate_recovers_the_lens_within_its_sigma(calibration):
    cal = calibration
    # 3 frames of 320 x 384 px, noise 20 of 2400 grey levels: sigma(k1) ~ 1e-5 (0.2 %), sigma of
    # the centre ~ 0.2 px; 4 sigma keeps a correct calibration passing (examples/benchmark_lens.py
    # checks the sigmas against the scatter of repeated trials)
    assert abs(cal.k1 - K1) < 4 * cal.sigma_k1, (cal.k1, K1, cal.sigma_k1)
    assert abs(cal.k2) < 4 * cal.sigma_k2
    for k in range(2):
        assert abs(cal.center_px[k] - LENS_CENTER[k]) < 4 * cal.sigma_center_px[k]
    assert 0 < cal.sigma_k1 < 0.02 * K1 and max(cal.sigma_center_px) < 2.0
    assert np.all(np.abs(cal.prism) < 4 * np.array(cal.sigma_prism))  # none in the renders


def test_calibrate_recovers_a_thin_prism_and_the_file_keeps_it(tmp_path):
    # a prism that moves a point at r_n by (-0.5, 1.0) px (the shared real image's is about
    # (-0.7, 1.4) px, docs/lens.md)
    prism = (-0.5 / 250.0, 1.0 / 250.0)
    frames = _frames(2, seed=12, prism=prism)
    cal = phasepose.calibrate(np.array([f for f, _ in frames]), PERIODIC)
    for k in range(2):
        assert abs(cal.prism[k] - prism[k]) < 4 * cal.sigma_prism[k], (cal.prism, cal.sigma_prism)
    assert abs(cal.k1 - K1) < 4 * cal.sigma_k1
    cal.save(tmp_path / "cal.json")
    back = phasepose.CameraCalibration.load(tmp_path / "cal.json")
    assert back.prism == cal.prism and back.covariance.shape == (6, 6)
    img, fld = frames[0]
    d = np.subtract(phasepose.measure(img, PERIODIC, calibration=back).center_um, fld.truth(SHAPE)[0])
    assert np.hypot(*(d - 9.0 * np.round(d / 9.0))) < 0.003


def test_version_1_files_are_read_as_a_lens_without_prism(tmp_path):
    v1 = {"format": "phasepose.CameraCalibration", "version": 1, "k1": 0.003, "k2": 0.0, "center_px": [1.0, 2.0],
          "radius_px": 500.0, "shape_px": [400, 600], "covariance_params": ["k1", "k2", "center_x_px", "center_y_px"],
          "covariance": np.diag([1e-8, 1e-8, 0.25, 0.25]).tolist(), "frames": 2}
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    cal = phasepose.CameraCalibration.load(tmp_path / "v1.json")
    assert cal.prism == (0.0, 0.0) and cal.sigma_prism == (0.0, 0.0)
    assert cal.sigma_center_px == (0.5, 0.5) and cal.covariance.shape == (6, 6)


def test_measure_through_the_calibration(frames, calibration):
    for img, fld in frames[:2]:
        m = phasepose.measure(img, PERIODIC, calibration=calibration)
        p0 = fld.truth(SHAPE)[0]
        d = np.asarray(m.center_um) - p0
        d -= 9.0 * np.round(d / 9.0)
        # the undistorted frame keeps its shear (up to 0.4 %), which the affine model of its
        # fit takes up; the lens's own error (0.16 px uncorrected) is gone
        assert np.hypot(*d) < 0.003
        rigid = phasepose.measure(img, PERIODIC, field="rigid")
        assert np.hypot(*d) < np.hypot(*(np.asarray(rigid.center_um) - p0 - 9.0 * np.round(
            (np.asarray(rigid.center_um) - p0) / 9.0))) / 5


def test_calibrate_errors():
    img = np.zeros((64, 64))
    with pytest.raises(ValueError, match="a calibration is for one frame size"):
        phasepose.calibrate([np.ones((64, 64)), np.ones((64, 80))], PERIODIC)
    with pytest.raises(phasepose.PatternNotFoundError):
        phasepose.calibrate(img, PERIODIC)
    with pytest.raises(TypeError, match="unknown option"):
        phasepose.calibrate(img, PERIODIC, calibration=None)


# The stack and the command line ------------------------------------------------------------------


def test_stack_and_command_line(tmp_path, frames, calibration, capsys):
    stack = tmp_path / "stack.npy"
    np.save(stack, np.array([f for f, _ in frames]).astype(np.float32))
    pj = tmp_path / "pattern.json"
    phasepose.save_pattern(PERIODIC, pj)
    cal_file = tmp_path / "cal.json"
    code = cli.main(["calibrate", str(stack), "--pattern", str(pj), "-o", str(cal_file), "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "3 of 3 frames used: k1 = " in out and "wrote" in out
    cal = phasepose.CameraCalibration.load(cal_file)
    # the command is the library call (the same frames, in float32)
    assert cal.k1 == pytest.approx(calibration.k1, rel=1e-3)
    assert cli.main(["calibrate", str(stack), "--pattern", str(pj), "-o", str(cal_file)]) == 2
    assert "exists" in capsys.readouterr().err

    poses = tmp_path / "poses.csv"
    code = cli.main(["measure", str(stack), "-p", str(pj), "-o", str(poses), "--calibration", str(cal_file),
                     "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 0, err
    t = read_poses(poses)
    assert list(t["status"]) == ["ok"] * 3
    for k, (img, _) in enumerate(frames):
        m = phasepose.measure(img.astype(np.float32), PERIODIC, calibration=cal)
        assert t["x_um"][k] == pytest.approx(m.x_um, abs=1e-9)
    meta = json.loads((tmp_path / "poses.csv.json").read_text())
    assert meta["options"]["calibration"]["k1"] == cal.k1
    assert meta["options"]["tracking"] is False
    # a resume must use the same calibration
    other = tmp_path / "other.json"
    phasepose.CameraCalibration(k1=0.0, shape_px=SHAPE).save(other)
    code = cli.main(["measure", str(stack), "-p", str(pj), "-o", str(poses), "--calibration", str(other), "--resume",
                     "--no-progress"])
    assert code == 2 and "option calibration was" in capsys.readouterr().err
    with pytest.raises(ValueError, match="calibration must be a phasepose.CameraCalibration"):
        phasepose.measure_stack(stack, PERIODIC, calibration=0.003)
