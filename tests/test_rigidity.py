"""The rigidity test of field="auto": fields without an affine part go through the lens.

Oracle: synth renders through a known distortion, against ``synth.local_pose`` (the field's
closed form at the image centre).
"""

import math

import numpy as np
import pytest

import phasepose
import synth
from phasepose._lens import measure_stage
from phasepose._measure import measure_options
from phasepose._rigidity import RIGIDITY_MAX_CHI2, crop_disagreement

PAT = phasepose.PeriodicPattern(period_um=9.0)


def _stage(img):
    opts = measure_options({})
    opts["guard_bits"] = None
    return measure_stage(img, PAT, None, opts, None, field="auto")


def _centre_error_px(m, truth):
    d = (np.subtract(m.center_um, truth.center_um) + 4.5) % 9.0 - 4.5  # a periodic target: modulo the period
    return float(np.hypot(*d)) / truth.pixel_size_um


def test_rigid_lattice_agrees_with_its_crop():
    cam = synth.Camera(shape=(512, 512), pixel_size_um=9.0 / 11.0)
    st = _stage(synth.render(PAT, (1.3, -2.1, 0.17), cam, rng=3))
    chi2 = crop_disagreement(st.crop, st.fit)
    # a chi-squared of 4 degrees of freedom: above 50 with probability 1e-9
    assert 0.0 <= chi2 < RIGIDITY_MAX_CHI2


def test_affine_fits_are_not_compared():
    cam = synth.Camera(shape=(512, 512), pixel_size_um=9.0 / 11.0)
    st = _stage(synth.render(PAT, (0.0, 0.0, 0.1), cam, rng=1))
    affine = st.fit.__class__(**{**st.fit.__dict__, "carriers": np.eye(2)})
    assert math.isnan(crop_disagreement(st.crop, affine))


@pytest.mark.parametrize("dist, shape", [
    # a lens centred on a square frame, moving its corners by 2 px: the rigid fit's pixel
    # size is the mean magnification, ~1e-3 off the central one
    ({"k1": 2.0 / (0.5 * math.hypot(768, 768))}, (768, 768)),
    # a thin prism alone: its displacement is even in position, the rigid fit's centre
    # point is its mean, ~0.05 px off
    ({"s1": 2.5e-4}, (640, 768)),
])
def test_fields_without_affine_part_go_through_the_lens(dist, shape):
    cam = synth.Camera(shape=shape, pixel_size_um=1.0, distortion=synth.Distortion(**dist))
    pose = (2.0, -1.0, 0.2)
    img = synth.render(PAT, pose, cam, rng=5)
    truth = synth.local_pose(pose, cam)
    st = _stage(img)
    assert st.measurement.field.model == "rigid"  # the affine score test does not see these fields
    assert crop_disagreement(st.crop, st.fit) > 10 * RIGIDITY_MAX_CHI2
    m = phasepose.measure(img, PAT)
    assert m.field.model == "lens"
    # the bounds of the lens renders (docs/benchmarks.md): centre point within 0.003 px,
    # rotation within 20 urad; the pixel size within 1e-5 (the rigid fit's is ~1e-3 off
    # on the square frame)
    assert _centre_error_px(m, truth) < 0.003
    assert abs(m.theta_rad - truth.theta_rad) < 20e-6
    assert abs(m.pixel_size_um / truth.pixel_size_um - 1.0) < 1e-5
