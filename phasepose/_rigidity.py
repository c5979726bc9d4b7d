"""Whether a rigid whole-field fit holds: its central crop must measure the same lattice.

A rigid fit of a field that is not rigid reports the field's mean: the mean displacement
as the centre point, the mean magnification as the pixel size. Some fields leave no
affine strain for the affine score test to see (:func:`phasepose._pipeline.affine_supported`)
and still move those means far from the local map at the image centre that
:func:`phasepose.measure` reports: a radial lens centred on a square frame (the mean scale
is not the central one), a thin prism (a displacement even in position, whose mean is not
the central one), a radial lens with its centre a few tens of px off a square frame. The
central crop's own rigid fit measures the lattice near the centre; a rigid field gives the
two fits the same phases at the image centre, direction and wavenumber, within the crop's
noise, and such fields do not.

The statistic is the squared Mahalanobis distance of the crop's ``(phi1, phi2, theta,
kappa)`` from the whole field's, in the crop fit's covariance (the whole field's own,
about a tenth of it, is left out: the test is a little conservative). On a rigid lattice
it is a chi-squared of 4 degrees of freedom; measured on periodic synth renders (512 x 512
to 3088 x 2076, 6.5 to 37.5 px per period) its square root is 0.9-3.6. A coded target's
crop is masked by its missing dots and fitted with fewer harmonics than the field, which
biases it a little: mostly up to 4.4 on coded renders of 512 x 512 to 2048 x 2048 at 6.5
to 14.7 px per period, with rare outliers (8.5 once in 37 at 856 x 1024, 7.4 once in 25 at
2048 x 2048), and 8-10 on the robot camera's 3088 x 2076 frame at 37.5 px per period,
where the crop holds 24 periods. Fields that bias the centre
point by 0.001 px or the pixel size by 1e-4 give square roots of 30 and more (a lens moving
the corners of a square frame by 0.2 px: 34; a prism of 1e-4: 84; 2 px: about 500).
``python examples/benchmark_rigidity.py`` prints both.
"""

from __future__ import annotations

import math

import numpy as np

from ._lattice import LatticeFit

__all__ = ["RIGIDITY_MAX_CHI2", "crop_disagreement"]

#: The crop's disagreement (chi-squared, 4 degrees of freedom) above which the rigid fit is
#: not taken to hold over the field: its square root 15, half the smallest of the fields
#: above and 1.5 times the largest of the coded renders' crops (a false alarm costs only
#: the lens test's tiles).
RIGIDITY_MAX_CHI2 = 225.0


def crop_disagreement(crop: LatticeFit, fit: LatticeFit) -> float:
    """The squared Mahalanobis distance of a rigid crop fit from the rigid whole-field fit.

    Parameters
    ----------
    crop : LatticeFit
        The central crop's rigid fit (phases at the image centre, rad; its covariance of
        ``(phi1, phi2, theta, kappa)``).
    fit : LatticeFit
        The whole field's rigid fit, in the same coordinates.

    Returns
    -------
    float
        Dimensionless; NaN where either fit is affine or the crop's covariance is not
        usable (then nothing is concluded).
    """
    if crop.carriers is not None or fit.carriers is not None:
        return math.nan
    d = np.array([*(np.asarray(crop.phi) - np.asarray(fit.phi)), crop.theta - fit.theta, crop.kappa - fit.kappa])
    # the phases modulo pi: the two fits may be in different gauges of the dots' sign
    d[:2] = (d[:2] + math.pi / 2) % math.pi - math.pi / 2
    cov = np.asarray(crop.cov, float)[:4, :4]
    if not np.all(np.isfinite(cov)):
        return math.nan
    try:
        return float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return math.nan
