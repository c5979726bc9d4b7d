"""The tiles' Gauss-Newton step (normal equations from moments, the gain-scaled step) and the
lens path's start from the automatic test's nine tiles, against direct computations and
renders with a known field (examples/lens_render.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import phasepose
from phasepose._calibrate import lens_options
from phasepose._calibration import half_diagonal
from phasepose._lens import (
    FieldMap,
    lens_field,
    lens_start,
    measure_stage,
    nonrigid_part,
    start_map,
)
from phasepose._periodic import periodic_stages
from phasepose._tiles import normal_equations, tile_phases

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import lens_render as lr

PERIODIC = phasepose.PeriodicPattern(period_um=9.0)


@pytest.mark.parametrize("masked", [False, True])
def test_normal_equations_equal_those_of_the_explicit_matrix(masked):
    rng = np.random.default_rng(4)
    h, w = 21, 26
    d1, d2, shape_, r = rng.normal(size=(4, h, w))
    dx, dy = np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2
    wt = (rng.random((h, w)) > 0.3).astype(float) if masked else None
    X, Y = dx[None, :], dy[:, None]
    A = np.stack([c.ravel() for c in (d1, d2, d1 * X, d1 * Y, d2 * X, d2 * Y, np.ones_like(d1), shape_)], axis=1)
    ww = np.ones(h * w) if wt is None else wt.ravel()
    AtA, Atr, rr = normal_equations(d1, d2, shape_, r, wt, dx, dy)
    # rounding only: sums of ~500 products of order 1e2
    np.testing.assert_allclose(AtA, (A * ww[:, None]).T @ A, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(Atr, (A * ww[:, None]).T @ r.ravel(), rtol=1e-12, atol=1e-9)
    assert rr == pytest.approx(float(np.sum(ww * r.ravel() ** 2)), rel=1e-12)


def _rendered(shape, fld, noise=0.0, rng=None):
    return lr.render(PERIODIC, fld, shape, noise=noise, rng=rng)


def test_one_or_two_steps_from_the_prediction_under_a_gain_change():
    # A tile's true gain (vignetting: here the whole image at 0.6 of the fit's amplitudes) and
    # a small misfit: the derivatives' columns are at the fit's gain, and their coefficients,
    # scaled by the new gain over the old, are the phase steps. Noise-free: the tiles of the
    # lens render measured against the true map at 1 or 2 steps agree with T(x_c) to the
    # tile fit's second-order error (2e-4 px, as tests/test_lens.py's tiles test).
    shape = (400, 480)
    base = lr.Field(center_um=(2.0, -1.5), theta=0.2, pixel_um=1.0)
    opts = lens_options(PERIODIC, {})
    prep, _, _, fit = periodic_stages(_rendered(shape, base), roi=None, mask=None,
                                      period_range_px=opts["period_range_px"], harmonics=True,
                                      false_alarm=opts["false_alarm"], min_snr=opts["min_snr"], weighting="auto")
    img = _rendered(shape, lr.Field(center_um=(2.0, -1.5), theta=0.2, pixel_um=1.0, k1=0.006,
                                    lens_center_px=(-40.0, 30.0)))
    img = 0.6 * (img - img.mean())
    R = half_diagonal(shape)
    T = FieldMap(0.006, 0.0, (-40.0, 30.0), R)
    near = FieldMap(0.0058, 0.0, (-38.0, 28.0), R)  # off by up to ~0.05 px over the field
    misfit = np.max(np.abs(T.forward(np.array([[-240.0, -200.0]])) - near.forward(np.array([[-240.0, -200.0]]))))
    assert misfit > 0.02
    for steps in (1, 2):
        tiles = tile_phases(img, None, prep.xi, fit, near, predicted_iter=steps)
        g = [np.stack(np.meshgrid(np.linspace(x0, x1, 25), np.linspace(y0, y1, 25)), -1).reshape(-1, 2)
             for x0, x1, y0, y1 in tiles.bounds]
        expected = near.forward(tiles.centers) + np.array([(T.forward(q) - near.forward(q)).mean(0) for q in g])
        err = np.max(np.abs(tiles.positions - expected))
        # one step leaves the square of the misfit's phase (0.02 px at 9 px/period: 2e-4
        # rad^2, ~3e-4 px); without the gain scaling it would leave 40 % of the misfit
        assert err < 6e-4, (steps, err)


def test_the_test_tiles_start_the_lens_path_near_the_true_map():
    # The map fitted to the nine test tiles (against the affine fit) is the lens path's first
    # T: on a render through a lens and a shear, its non-rigid part is within 0.02 px of
    # the true field over the frame (against 2 px of lens), and the path from it ends where
    # the path from the identity does, within the iteration's tolerance.
    shape = (448, 512)
    lc = (-50.0, 40.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, strain=lr.strain(0.004, 0.0, 0.4), k1=k1,
                   lens_center_px=lc)
    img = _rendered(shape, fld, noise=20.0, rng=3)
    opts = lens_options(PERIODIC, {})
    st = measure_stage(img, PERIODIC, None, opts, None, field="auto")
    stat, p_start = lens_start(img, st, shape)
    assert stat is not None and p_start is not None
    R = half_diagonal(shape)
    start, _ = start_map(p_start, st.fit, R)
    E = np.asarray(lr.strain(0.004, 0.0, 0.4))
    w, V = np.linalg.eigh(np.eye(2) + E)
    S = V @ np.diag(w / math.sqrt(np.prod(w))) @ V.T  # the strain's unimodular part
    truth = FieldMap(k1, 0.0, lc, R, S)
    g = np.stack(np.meshgrid(np.linspace(-250, 250, 11), np.linspace(-220, 220, 11)), -1).reshape(-1, 2)
    off, _ = nonrigid_part(start, truth, g)
    assert np.max(np.hypot(*off.T)) < 0.02
    a = lens_field(img, PERIODIC, options=opts, start=(p_start, st))
    b = lens_field(img, PERIODIC, options=opts)
    assert a.iterations <= b.iterations
    diff, _ = nonrigid_part(a.field_map, b.field_map, g)
    assert np.max(np.hypot(*diff.T)) < 3e-4  # both within ~1e-4 px of their fixed point
    # the first tiles against the raw image's own (affine) fit through the start's map: one
    # rigid measurement, the pose within the bounds of tests/test_lens.py's lens renders
    # (sigma of the centre ~2e-4 px; Done-when 0.003 px, 20 urad)
    c = lens_field(img, PERIODIC, options=opts, start=(p_start, st), start_pass=True)
    assert c.iterations == 1
    p0, th0, s0, _ = fld.truth(shape)
    d = np.asarray(c.measurement.center_um) - p0
    d -= 9.0 * np.round(d / 9.0)
    assert np.hypot(*d) / s0 < 0.002 and abs(c.measurement.theta_rad - th0) < 20e-6
