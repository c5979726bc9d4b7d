"""Weighted least-squares fit of the lattice model: phases, rotation, scale, harmonics.

The model is that of :mod:`phasepose._lattice.model`, rigid (one rotation and one scale:
``(phi1, phi2, theta, kappa)``) or affine (the two carrier vectors free: ``(phi1, phi2, k1x,
k1y, k2x, k2y)``; plane waves stay plane waves, so every pass is the same). A rigid fit
also makes the score test of the affine model (:func:`phasepose._lattice.hessian.affine_score`)
from its last pass's sums, at no cost in passes. With uniform weights the fit is the
maximum-likelihood estimator under white Gaussian noise, and for a cosine lattice (four
components) the model is exact, so the fit has no bias at all.

Each Gauss-Newton iteration is one pass over the image (:mod:`phasepose._lattice.passes`).
A cheap pass projects the image and subtracts the model's projection, known in closed
form; a final one synthesises the model and projects the (inverse-variance weighted)
residual block by block of rows, and samples the noise (:mod:`phasepose._lattice.noise`).
The gradient is exact; the Hessian uses the large-field approximation
(:mod:`phasepose._lattice.hessian`), which only affects the convergence rate, never the
fixed point. Where the model leaves a large structured residual (a real lens's distortion)
and Gauss-Newton contracts slowly, Newton's residual-curvature terms join near the optimum
(:mod:`phasepose._lattice.newton`).

:func:`fit_lattice` drives an iteration state (:class:`_Iteration`) through its steps:
``start``, then per pass ``begin_pass``, ``cheap_pass`` or ``final_pass``,
``gauss_newton_step``, and the stopping rules ``cheap_passes_done`` or ``final_converged``;
``result`` makes the covariance.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from . import hessian, model, noise, passes
from .newton import newton_step, residual_curvature

__all__ = ["FIELD_MODELS", "WEIGHTINGS", "LatticeFit", "carrier_snr", "fit_lattice", "sample_start"]

log = logging.getLogger(__name__)

#: The values of ``fit_lattice``'s ``weighting`` (the words of :func:`phasepose.measure`).
WEIGHTINGS = ("auto", "uniform")
#: The lattice models that ``fit_lattice`` fits (its ``field``).
FIELD_MODELS = ("rigid", "affine")


@dataclass
class LatticeFit:
    """Result of :func:`fit_lattice`.

    Attributes
    ----------
    phi : ndarray (2,)
        Phases of the two fundamental carriers at the image centre, rad.
    theta : float
        Direction of the first carrier (camera frame), rad; for an affine fit that of the
        carriers' nearest rotation (``K = kappa Q P``, :attr:`carriers`).
    kappa : float
        Carrier wavenumber, rad/px (period ``2 pi / kappa`` px); for an affine fit
        ``sqrt(det K)``.
    a0 : float
        Mean level of the model (grey levels).
    orders : ndarray (M, 2) of int
        Harmonic orders ``(n1, n2)`` of the components.
    amps : ndarray (M,)
        Signed amplitudes of the components (grey levels).
    cov : ndarray (4, 4) or (6, 6)
        Covariance of ``(phi1, phi2, theta, kappa)`` (residual variance times inverse
        Hessian; rad^2, rad/px for ``kappa``), or of ``(phi1, phi2, k1x, k1y, k2x, k2y)``
        for an affine fit; NaN for a start without a noise sample.
    sigma_amps : ndarray (M,)
        Standard uncertainty of the amplitudes (grey levels).
    residual_rms : float
        RMS of the weighted residual (grey levels); NaN when not sampled.
    n_pixels : float
        Number (sum of weights) of pixels fitted.
    iterations : int
        Passes over the pixels.
    converged : bool
        Whether a stopping rule was met within ``max_iter`` passes.
    variance : (alpha, beta, floor) or None
        The pixel noise variance model ``max(alpha + beta mu, floor)`` (grey levels^2;
        ``beta`` in grey levels), given or estimated; None: none.
    weighted : bool
        Whether the last passes were weighted by the inverse of ``variance``.
    noise_rms : float
        RMS of the residual's noise part, the lattice-periodic misfit removed (grey levels).
    contraction : float
        Largest ratio of successive cheap Gauss-Newton steps seen (NaN: none).
    carriers : ndarray (2, 2) or None
        Affine fit: the carrier vectors ``k1, k2`` as rows, rad/px (the phase of order
        ``n`` is ``n @ (K @ xi + phi)``). None for a rigid fit (``K = kappa R(theta)^T``).
    score : float
        Rigid fit: the score statistic of the affine model at its last pass
        (:func:`phasepose._lattice.hessian.affine_score`; chi-square with 2 degrees of
        freedom on a rigid lattice); NaN without a noise level and for a start without a
        noise sample (binned_start). An affine fit chosen by
        that test carries the rigid fit's (NaN: none).
    strain : ndarray (2,) or None
        Rigid fit: the one-step estimate of the (anisotropic scale, shear) strains that
        goes with ``score``, dimensionless.
    """

    phi: np.ndarray
    theta: float
    kappa: float
    a0: float
    orders: np.ndarray
    amps: np.ndarray
    cov: np.ndarray
    sigma_amps: np.ndarray
    residual_rms: float
    n_pixels: float
    iterations: int
    converged: bool
    variance: tuple[float, float, float] | None = None
    weighted: bool = False
    noise_rms: float = math.nan
    contraction: float = math.nan
    carriers: np.ndarray | None = None
    score: float = math.nan
    strain: np.ndarray | None = None

    @property
    def field(self) -> str:
        """``"affine"`` when the carriers were fitted freely, else ``"rigid"``."""
        return "rigid" if self.carriers is None else "affine"

    def carrier_matrix(self) -> np.ndarray:
        """The carrier vectors as rows (2, 2), rad/px, rigid or affine."""
        return model.carrier_matrix(self.kappa, self.theta) if self.carriers is None else self.carriers.copy()


def carrier_snr(fit: LatticeFit) -> float:
    """Amplitude signal-to-noise ratio of the weaker fundamental.

    Parameters
    ----------
    fit : LatticeFit

    Returns
    -------
    float
        ``min |a| / sigma_a`` over the two fundamentals (inf for a noise-free image).
    """
    a = np.abs(fit.amps[:2])
    s = fit.sigma_amps[:2]
    return float(np.min(np.where(s > 0, a / np.where(s > 0, s, 1.0), np.inf)))


# Smallest contraction (ratio of successive steps) assumed when predicting the next step: the
# large-field Hessian is exact only to about the inverse number of periods.
_MIN_CONTRACTION = 1e-3
# Largest error (in sigma) that the accepted one-step estimate may leave by the contraction
# seen in the cheap iterations (lattices the model describes leave far less; a lens's
# distortion contracts slowly enough to leave about 1 sigma of a 3-sigma step).
_ONE_STEP_LEFT = 0.1
# Steps (rad) below which a stalled iteration has reached the float32 rounding floor of the
# synthesised model: 1e-6 rad of phase is ~1e-7 period.
_ROUNDING_FLOOR = 1e-6
# Newton's residual-curvature terms (:mod:`phasepose._lattice.newton`) join once a
# Gauss-Newton contraction above _NEWTON_CONTRACTION has been seen (lattices the model
# describes contract far faster; a large structured residual, such as missing dots in an
# unmasked crop or a lens's distortion, does not) and the last step is below _NEWTON_STEP
# rad: there Newton's quadratic model holds, while from a few times farther its first step
# can go astray. A Newton step more than _NEWTON_TRUST times the Gauss-Newton one (a
# contraction above 0.75) is not taken.
_NEWTON_CONTRACTION = 0.05
_NEWTON_STEP = 0.02
_NEWTON_TRUST = 4.0
# Two successive final Gauss-Newton passes contracting by less than this predict what is
# left. Gauss-Newton's steps can alternate between the pose and the amplitudes (asymmetric
# dots: two alike, then ten times smaller), a sequence that never shows so small a ratio.
_FINAL_CONTRACTION = 0.05
# Largest phase change (rad, :func:`_step_size`) of a step longer than the one before: beyond
# about half a radian the model's phases are no longer linear in the parameters, and a
# Gauss-Newton step that grows there overshoots (fields whose lattice is not rigid, large
# residuals).
_TRUST_RADIUS = 0.5


def _step_size(dp, p, grid: model.Grid) -> float:
    """The largest phase change a parameter step makes (rad): the phases, the rotation at
    the field's edge, and kappa relative; for affine parameters the carriers' change at
    the field's edge."""
    if len(dp) == 6:
        return max(abs(dp[0]), abs(dp[1]), float(np.max(np.abs(dp[2:]))) * grid.half_width)
    return max(abs(dp[0]), abs(dp[1]), abs(dp[2]) * grid.half_width, abs(dp[3] / p[3]))


def _polar_carriers(K: np.ndarray) -> tuple[float, float]:
    """``(kappa, theta)`` of carriers ``K``: ``sqrt(det K)`` and the angle of the nearest
    rotation, ``K = kappa R(theta)^T`` for a rigid lattice."""
    return math.sqrt(abs(float(np.linalg.det(K)))), math.atan2(K[0, 1] - K[1, 0], K[0, 0] + K[1, 1])


@dataclass(frozen=True)
class _Options:
    """The weighting and stopping options of one fit (see :func:`fit_lattice`)."""

    weighting: str = "auto"
    estimate_variance: bool = True
    max_iter: int = 40
    tol: float = 1e-8
    noise_tol: float = 0.01
    contraction: float | None = None
    finish: bool = True
    sample_noise: bool = True
    first_final: bool = False
    field: str = "rigid"

    def __post_init__(self):
        if self.field not in FIELD_MODELS:
            raise ValueError(f"field must be 'rigid' or 'affine' (got {self.field!r})")
        if self.weighting not in WEIGHTINGS:
            hint = (" (uniform weights without a variance model: weighting='uniform', estimate_variance=False)"
                    if self.weighting == "none" else "")
            raise ValueError(f"weighting must be 'auto' or 'uniform' (got {self.weighting!r}){hint}")


@dataclass
class _Step:
    """One parameter step: its size (rad, :func:`_step_size`), the phases' standard
    uncertainty at the pass (rad; 0 when the noise is not known yet), and whether it is a
    Newton step."""

    size: float
    sigma_phi: float
    newton: bool


@dataclass
class _Iteration:
    """The state of a lattice fit between passes over the pixels, and its steps."""

    image: np.ndarray
    grid: model.Grid
    orders: np.ndarray
    options: _Options
    p: np.ndarray  # (phi1, phi2, theta, kappa): rad, rad, rad, rad/px; affine: (phi1, phi2, k1x, k1y, k2x, k2y)
    a0: float
    amps: np.ndarray
    bases: model.Bases | None  # at ``p``; None: made when the next pass needs them
    projected: np.ndarray | None  # the image's projections at the starting bases, for the first pass
    variance: tuple[float, float, float] | None
    scale: float | None  # residual variance per pixel, or the weighted chi-square per degree of freedom
    occupancy: np.ndarray | None
    dof: float
    omega: np.ndarray = field(init=False)
    Phi: np.ndarray = field(init=False)
    iterations: int = 0
    converged: bool = False
    final: bool = field(init=False)  # the passes synthesise the model (and sample the noise)
    weighted: bool = False  # the final passes divide by the variance model
    one_step: bool = False  # this pass is the first weighted one: a one-step estimate
    ss: float = math.nan  # sum of squares of the residual
    noise_rms: float = math.nan
    prev_step: float = math.inf
    newton_prev: bool = False
    slow: float = 0.0  # the slowest contraction of the cheap steps (this fit's or its start's)
    rho: float | None = field(init=False)  # the contraction expected of the next step
    observed: list = field(default_factory=list)  # ratios of successive cheap Gauss-Newton steps
    observed_final: list = field(default_factory=list)  # the same of the final passes
    last_final: tuple | None = None  # (step, whether a Newton step) of the last final pass
    before: tuple | None = None  # the parameters and bases before the last step (for a start's noise)
    damped: int = 0  # steps cut to the trust radius
    score_pass: tuple | None = None  # rigid: what the last pass gives the affine score test

    def __post_init__(self):
        self.omega = self.frequencies()
        self.Phi = self.orders @ self.p[:2]
        self.final = self.options.first_final
        c = self.options.contraction
        self.rho = None if c is None else max(float(c), _MIN_CONTRACTION)

    @property
    def affine(self) -> bool:
        """Whether the carrier vectors are free (``p`` has six entries)."""
        return len(self.p) == 6

    def frequencies(self) -> np.ndarray:
        """The components' frequencies at the current parameters, rad/px."""
        if self.affine:
            return self.orders @ self.p[2:].reshape(2, 2)
        return model.component_frequencies(self.orders, self.p[3], self.p[2])

    def make_bases(self) -> model.Bases:
        """The components' plane-wave factors at the current parameters."""
        return _bases(self.orders, self.p, self.grid)

    def design(self) -> np.ndarray:
        """The pose design at the current parameters (:mod:`phasepose._lattice.hessian`)."""
        if self.affine:
            return hessian.affine_design(self.orders)
        return hessian.pose_design(self.orders, self.omega, self.p[3])

    @classmethod
    def start(cls, image, grid, orders, *, kappa, theta, phi, amps, a0, noise_var, variance, options, carriers=None):
        """The starting state: the parameters given, and projections of the image for any
        left out (the phases from the fundamentals', the levels by projection)."""
        M = orders.shape[0]
        p = np.array([0.0, 0.0, float(theta), float(kappa)]) if phi is None else np.array(
            [phi[0], phi[1], float(theta), float(kappa)])
        if options.field == "affine":
            K = model.carrier_matrix(kappa, theta) if carriers is None else np.asarray(carriers, dtype=float)
            p = np.concatenate([p[:2], K.ravel()])
        bases = _bases(orders, p, grid)
        a0, amps, projected = _projected_start(image, grid, orders, bases, p, phi is None, amps, a0)
        return cls(image=image, grid=grid, orders=orders, options=options, p=p, a0=float(a0),
                   amps=np.asarray(amps, dtype=float).copy(), bases=bases, projected=projected,
                   variance=variance, scale=noise_var,
                   occupancy=hessian.phase_occupancy(grid, p[3], p[2], p[:2],
                                                     carriers=p[2:].reshape(2, 2) if len(p) == 6 else None),
                   dof=max(grid.n - (5 + M), 1.0))

    def sample_noise(self, a0, amps, Phi, p, bases, target=noise.NOISE_SAMPLE):
        """Sample the noise of the model at these parameters (:func:`noise.noise_sample`):
        the residual's mean square, the noise level and, if wanted, the variance model.
        Returns the model's factors and the sample."""
        left, right_t = model.synthesis_factors(a0, amps, Phi, bases)
        r_n, mu_n, w_n, n_eff, ss_rate = noise.noise_sample(self.image, left, right_t, self.grid, p, target=target)
        self.ss = ss_rate * self.grid.n
        if self.variance is None and self.options.estimate_variance:
            self.variance = noise.variance_model_from(r_n, mu_n, w_n, n_eff, a0, amps)
        self.noise_rms = math.sqrt(float(np.sum(r_n**2)) / max(n_eff, 1.0))
        return left, right_t, r_n, mu_n, n_eff

    def begin_pass(self) -> bool:
        """Count the pass and make the bases at the current parameters; returns whether
        Newton's residual-curvature terms are wanted."""
        self.iterations += 1
        if self.bases is None:
            self.bases = self.make_bases()
        c = self.options.contraction
        self.slow = max(self.observed + ([] if c is None else [float(c)]), default=0.0)
        # Newton's terms where Gauss-Newton has contracted slowly (a large structured
        # residual), once close enough for Newton's quadratic model to hold; not at the
        # float32 rounding floor, where steps stall without any structure.
        slow_gn = max([self.slow] + self.observed_final)
        return _ROUNDING_FLOOR < self.prev_step < _NEWTON_STEP and slow_gn > _NEWTON_CONTRACTION

    def cheap_pass(self, newton: bool):
        """The residual's component sums without synthesising it (an unmasked image)."""
        return passes.residual_projection(self.image, self.a0, self.amps, self.Phi, self.bases, self.grid,
                                          projected=self.projected if self.iterations == 1 else None,
                                          curvature=newton)

    def final_pass(self, newton: bool):
        """Sample the noise, then project the synthesised residual, weighted by the inverse
        of the variance model when there is one and ``weighting`` is ``"auto"``."""
        left, right_t, r_n, mu_n, n_eff = self.sample_noise(self.a0, self.amps, self.Phi, self.p, self.bases)
        use_weights = self.options.weighting == "auto" and self.variance is not None
        if use_weights:
            self.one_step = not self.weighted
            self.weighted = True
            # Inverse-variance weighting with the variance of this model (IRLS): from the
            # uniform-weight optimum, the first weighted Newton step is already an
            # efficient one-step estimator (Le Cam).
            chi2_rate = float(np.sum(r_n**2 / noise.variance_of(mu_n, self.variance))) / max(n_eff, 1.0)
        else:
            chi2_rate = float(np.sum(r_n**2)) / max(n_eff, 1.0)
        self.scale = chi2_rate * self.grid.n / self.dof
        # not with the weights: their dependence on the pose is not in those terms
        newton = newton and not use_weights
        Z, factor = passes.residual_rows(self.image, self.grid.weights, left, right_t, self.bases.columns32(newton),
                                         self.variance if use_weights else None,
                                         model.model_minimum(self.a0, self.amps, self.orders))
        Z = passes.tapered_rows(Z, self.grid, factor)
        sums = passes.reduce_rows(Z, self.Phi, self.bases, self.grid)
        return sums, (passes.curvature_sums(Z, self.Phi, self.bases) if newton else None)

    def gauss_newton_step(self, sums, curvature) -> _Step:
        """Solve the normal equations (or Newton's, with ``curvature``) and move the
        parameters by the step."""
        S, Sx, Sy, Ssum = sums
        G = self.design()
        g = hessian.pose_gradient(self.amps, G, S, Sx, Sy)
        cells = hessian.cell_averages(self.a0, self.amps, self.orders, self.variance if self.weighted else None,
                                      self.occupancy)
        if not self.affine:  # the affine score test at this pass's parameters (made in ``result``)
            self.score_pass = (self.amps.copy(), float(self.p[3]), float(self.p[2]), (S, Sx, Sy), cells)
        Hp, Ha = hessian.hessians(self.amps, G, self.grid.moments, cells)
        Hinv = np.linalg.inv(Hp)
        dp = Hinv @ g
        ga = np.concatenate([[Ssum], S.real])
        da = np.linalg.solve(Ha, ga)
        used_newton = False
        if curvature is not None:
            R, C = residual_curvature(self.amps, self.orders, self.omega, self.p[3], G, S, Sx, Sy, *curvature)
            nt = newton_step(Hp, Ha, R, C, g, ga)
            # near the optimum the Newton step is the Gauss-Newton one over (1 - contraction)
            if nt is not None and (_step_size(nt[0], self.p, self.grid)
                                   <= _NEWTON_TRUST * _step_size(dp, self.p, self.grid)):
                dp, da = nt
                used_newton = True
        if not self.options.finish:  # this pass's parameters and factors, for the noise sample of a start
            self.before = (self.a0, self.amps.copy(), self.Phi, self.p.copy(), self.bases)
        size = _step_size(dp, self.p, self.grid)
        if size > _TRUST_RADIUS and size > self.prev_step:
            # A long step that follows a shorter one: the iteration is not contracting, and
            # so far outside the model's linear range (a phase change of a sizeable fraction
            # of a period somewhere in the field) Gauss-Newton overshoots: the step's
            # direction is taken only as far as the trust radius. (A long first step from a
            # distant start, followed by shorter ones, is taken whole.)
            shrink = _TRUST_RADIUS / size
            dp = dp * shrink
            da = da * shrink
            self.damped += 1
        self.p += dp
        self.a0 += da[0]
        self.amps += da[1:]
        self.omega = self.frequencies()
        self.bases = None  # the factors at the new parameters, made when the next pass needs them
        self.Phi = self.orders @ self.p[:2]
        step = _Step(_step_size(dp, self.p, self.grid),
                     math.sqrt(self.scale * min(Hinv[0, 0], Hinv[1, 1])) if self.scale is not None else 0.0,
                     used_newton)
        log.debug("iteration %d (%s%s): step %.3g, sigma %.3g", self.iterations, "final" if self.final else "cheap",
                  ", newton" if used_newton else "", step.size, step.sigma_phi)
        return step

    def final_converged(self, step: _Step) -> bool:
        """The stopping rules after a final pass."""
        o = self.options
        size, sigma = step.size, step.sigma_phi
        # The one-step estimator leaves the weighted iteration's contraction times its step:
        # trusted only where no cheap iteration of this fit (or of the fit it starts from)
        # has contracted slowly (``slow``, a lower bound of that contraction): a large
        # structured residual (a real lens's distortion) makes it large, and 3 sigma would
        # leave about 1 sigma.
        trusted = self.slow * size < _ONE_STEP_LEFT * sigma
        if size < max(o.tol, o.noise_tol * sigma) or (self.weighted and self.one_step and trusted
                                                       and size < 3 * sigma):
            return True
        # After two Newton passes that contracted by rho < 1/2, what is left is below
        # rho step / (1 - rho): Newton's convergence only speeds up. For two Gauss-Newton
        # passes only a contraction below _FINAL_CONTRACTION is trusted the same way.
        if self.last_final is not None and self.last_final[0] > 0 and self.last_final[1] == step.newton:
            rho_f = size / self.last_final[0]
            still_left = rho_f * size / (1.0 - rho_f) if rho_f < 1.0 else math.inf
            trusted_rho = 0.5 if step.newton else _FINAL_CONTRACTION
            if rho_f < trusted_rho and still_left < max(o.tol, o.noise_tol * sigma):
                return True
            if not step.newton:
                self.observed_final.append(rho_f)
        self.last_final = (size, step.newton)
        # At the float32 rounding floor (steps of ~1e-8 rad that no longer shrink): done.
        if size < _ROUNDING_FLOOR and size > 0.3 * self.prev_step:
            return True
        self.one_step = False
        return False

    def cheap_passes_done(self, step: _Step) -> bool:
        """Record the contraction of a cheap pass; returns whether the final passes start."""
        size, sigma = step.size, step.sigma_phi
        if self.prev_step < math.inf and self.prev_step > 0 and not (step.newton or self.newton_prev):
            self.observed.append(size / self.prev_step)
            self.rho = max(self.observed[-1], _MIN_CONTRACTION)
        if size < self.options.tol or (self.scale is not None and size < sigma) or (self.scale is None and size < 1e-4):
            # close: the next Newton step lands within ~1 % of sigma; make it the final one
            return True
        if size < _ROUNDING_FLOOR and size > 0.3 * self.prev_step:
            # stalled at the float32 rounding of the image's projection (noise-free images:
            # ~1e-8 rad, above tol): the synthesising pass takes over
            return True
        # the next step is predicted to be small beside the noise: the final step takes it
        # along (what it leaves is rho times smaller again)
        return self.scale is not None and self.rho is not None and self.rho * size < sigma

    def end_pass(self, step: _Step) -> None:
        """Remember the step for the next pass's rules."""
        self.prev_step = step.size
        self.newton_prev = step.newton

    def sample_start_noise(self) -> None:
        """The noise level of a start (a fit that ends with its cheap passes).

        The parameters before the last step give it as well as the new ones would, without
        new factors: that step is under 1e-4 rad (or sigma), and of it a phase offset is a
        periodic misfit, which the noise sample removes, and the rest is small beside the
        noise.
        """
        self.sample_noise(*self.before, target=noise.START_NOISE_SAMPLE)
        self.scale = self.noise_rms**2 * self.grid.n / self.dof

    def result(self) -> LatticeFit:
        """The fit, with the covariance at the last parameters."""
        M = self.orders.shape[0]
        scale = self.scale if self.scale is not None else 0.0
        P = len(self.p)
        if not self.options.finish and not self.options.sample_noise:  # a start alone: no covariance (NaN)
            cov, sigma_amps = np.full((P, P), math.nan), np.full(M, math.nan)
        else:
            G = self.design()
            cells = hessian.cell_averages(self.a0, self.amps, self.orders, self.variance if self.weighted else None,
                                          self.occupancy)
            cov, sigma_amps = hessian.covariance(self.amps, G, self.grid, cells, scale)
        ss, n = self.ss, self.grid.n
        score, strain, carriers = math.nan, None, None
        if self.affine:
            carriers = self.p[2:].reshape(2, 2).copy()
            kappa, theta = _polar_carriers(carriers)
        else:
            kappa, theta = float(self.p[3]), float(self.p[2])
            if self.score_pass is not None and self.scale is not None and (self.options.finish
                                                                           or self.options.sample_noise):
                amps, k_, t_, sums, cells_ = self.score_pass
                score, strain = hessian.affine_score(amps, self.orders, k_, t_, sums, self.grid, cells_, self.scale)
        return LatticeFit(
            phi=self.p[:2].copy(), theta=theta, kappa=kappa, a0=float(self.a0),
            orders=self.orders, amps=self.amps, cov=cov, sigma_amps=sigma_amps,
            residual_rms=float(np.sqrt(ss / n)) if ss == ss else math.nan, n_pixels=n,
            iterations=self.iterations, converged=self.converged, variance=self.variance, weighted=self.weighted,
            noise_rms=self.noise_rms, contraction=max(self.observed) if self.observed else math.nan,
            carriers=carriers, score=score, strain=strain,
        )


def _projected_start(image, grid: model.Grid, orders, bases: model.Bases, p, phases: bool, amps, a0):
    """The parameters of a start left out (None), by projection of the image: the phases
    (``phases``: set in ``p``) from the fundamentals', the levels. Returns ``a0``,
    ``amps`` and the projections (None when nothing was left out)."""
    # ``image`` comes masked (zero where the weights are): the taper is applied on the
    # column and row factors of every projection.
    n_w = grid.moments[0, 0]
    projected = None
    if phases or amps is None or a0 is None:
        projected = passes.image_rows(image, bases, grid)
        S0, _, _, total = passes.reduce_rows(projected, np.zeros(orders.shape[0]), bases, grid)
        if phases:
            # D ~ (a/2) N e^{i(Phi - phi_true)}: phi_true = -arg S at Phi = 0
            p[0] = -np.angle(S0[0])
            p[1] = -np.angle(S0[1])
        if a0 is None:
            a0 = total / n_w
        if amps is None:
            amps = (S0 * np.exp(1j * (orders @ p[:2]))).real / (0.5 * n_w)
    return a0, amps, projected


def sample_start(image: np.ndarray, grid_xi: tuple[np.ndarray, np.ndarray], weights: np.ndarray | None, *,
                 kappa: float, theta: float, orders: np.ndarray, phi: np.ndarray | None = None,
                 taper: tuple[np.ndarray, np.ndarray] | None = None, estimate_variance: bool = True) -> LatticeFit:
    """The start of a rigid fit and its noise sample, without a pass of the fit.

    The parameters that :func:`fit_lattice` takes from projections of the image at the
    wavenumber and direction given (the phases, unless given, from the fundamentals'; the
    amplitudes and the mean level), and the noise level and variance model of a start's
    noise sample there (:data:`phasepose._lattice.noise.START_NOISE_SAMPLE` pixels): what a
    fit with ``finish=False`` that ends after one cheap pass takes them from, for a start
    already within the basin (the previous frame of a sequence).

    Parameters
    ----------
    image, grid_xi, weights, kappa, theta, orders, taper
        As for :func:`fit_lattice`.
    phi : (2,) or None
        The phases (rad); None: from the projections of the fundamentals.
    estimate_variance : bool
        Estimate the variance model from the noise sample.

    Returns
    -------
    LatticeFit
        At the start: converged, with no iterations, NaN covariance and amplitude
        uncertainties; its ``noise_rms``, ``residual_rms`` and ``variance`` from the sample.
    """
    orders = np.asarray(orders, dtype=int)
    grid = model.Grid(grid_xi[0], grid_xi[1], weights, taper)
    p = np.array([0.0 if phi is None else phi[0], 0.0 if phi is None else phi[1], float(theta), float(kappa)])
    bases = _bases(orders, p, grid)
    a0, amps, _ = _projected_start(image, grid, orders, bases, p, phi is None, None, None)
    Phi = orders @ p[:2]
    left, right_t = model.synthesis_factors(a0, amps, Phi, bases)
    r_n, mu_n, w_n, n_eff, ss_rate = noise.noise_sample(image, left, right_t, grid, p, target=noise.START_NOISE_SAMPLE)
    variance = noise.variance_model_from(r_n, mu_n, w_n, n_eff, a0, amps) if estimate_variance else None
    M = orders.shape[0]
    return LatticeFit(phi=p[:2].copy(), theta=float(theta), kappa=float(kappa), a0=float(a0), orders=orders,
                      amps=np.asarray(amps, dtype=float), cov=np.full((4, 4), math.nan), sigma_amps=np.full(M, math.nan),
                      residual_rms=math.sqrt(ss_rate), n_pixels=grid.n, iterations=0, converged=True,
                      variance=variance, noise_rms=math.sqrt(float(np.sum(r_n**2)) / max(n_eff, 1.0)))


def _bases(orders, p, grid: model.Grid) -> model.Bases:
    """The components' plane-wave factors at the parameters ``p`` (rigid or affine)."""
    if len(p) == 6:
        return model.component_bases(orders, 0.0, 0.0, grid, carriers=p[2:].reshape(2, 2))
    return model.component_bases(orders, p[3], p[2], grid)


def fit_lattice(
    image: np.ndarray,
    grid_xi: tuple[np.ndarray, np.ndarray],
    weights: np.ndarray | None,
    *,
    kappa: float,
    theta: float,
    phi: np.ndarray | None,
    orders: np.ndarray,
    amps: np.ndarray | None = None,
    a0: float | None = None,
    noise_var: float | None = None,
    variance: tuple[float, float, float] | None = None,
    weighting: str = "auto",
    estimate_variance: bool = True,
    taper: tuple[np.ndarray, np.ndarray] | None = None,
    max_iter: int = 40,
    tol: float = 1e-8,
    noise_tol: float = 0.01,
    contraction: float | None = None,
    finish: bool = True,
    sample_noise: bool = True,
    first_final: bool = False,
    field: str = "rigid",
    carriers: np.ndarray | None = None,
    grid: model.Grid | None = None,
) -> LatticeFit:
    """Gauss-Newton fit of the lattice model to ``image`` (float32, mean-subtracted preferred).

    Parameters
    ----------
    image : ndarray (H, W) float32
        The image (grey levels), zero where ``weights`` are.
    grid_xi : (xi_x (W,), xi_y (H,))
        Pixel coordinates of the columns and rows relative to the full image's centre, px.
    weights : ndarray (H, W) of 0/1 (float32 or uint8), or None
        The mask (None: all pixels).
    kappa, theta : float
        Starting wavenumber (rad/px) and carrier direction (rad); must be within the basin
        (frequency error times the half-size of the field well below 1 rad).
    phi : (2,) or None
        Starting phases (rad); None estimates them from the fundamentals' projections.
    orders : (M, 2) int
        Harmonic orders to model; the first two must be (1, 0) and (0, 1).
    amps : (M,) or None
        Starting amplitudes (grey levels); None estimates them by projection.
    a0 : float or None
        Starting mean level (grey levels); None estimates it.
    noise_var : float or None
        Known residual variance per pixel (grey levels^2), for the noise-relative stopping
        test; None measures it when the fit is near the optimum (one extra pass).
    variance : (alpha, beta, floor) or None
        Pixel noise variance model ``max(alpha + beta mu, floor)`` (grey levels^2; shot
        noise: ``beta`` is the gain, grey levels), e.g. from a previous fit of a crop; None:
        estimated if ``estimate_variance``.
    weighting : {"auto", "uniform"}
        As in :func:`phasepose.measure`. ``"auto"``: when there is a variance model, the
        final iterations are weighted by its inverse: the first weighted Newton step from
        the uniform optimum is an efficient one-step estimator (taken as the result when it
        is under 3 sigma and no cheap iteration has contracted slowly; else the weighted
        iterations go on to ``noise_tol``), and the covariance is that of the weighted fit.
        ``"uniform"``: uniform weights throughout.
    estimate_variance : bool
        Estimate the variance model, when none is given, from the residual at the
        uniform-weight optimum (it is found where the variance follows the signal, as shot
        noise does). It is returned with either ``weighting``; False: none is estimated.
    taper : (tx (W,), ty (H,)) or None
        Separable apodisation of the fitted field (:func:`phasepose._lattice.model.edge_taper`);
        the covariance is then the sandwich form.
    max_iter : int
        Most passes over the pixels.
    tol : float
        Convergence on the largest step of the phases (rad), of ``theta`` times the
        half-width (rad) and of ``kappa`` relative: 1e-8 rad is 1e-8 px per rad of phase,
        two orders above the float32 rounding floor of the model synthesis (~1e-10).
    noise_tol : float
        Also stop when the step is below this fraction of the phases' standard uncertainty:
        what is left is then negligible beside the noise.
    contraction : float or None
        Expected ratio of successive Gauss-Newton steps (the ``contraction`` of a previous
        fit of the same image, e.g. its central crop). With it, the final (synthesising)
        iterations start as soon as the next step is predicted to be below the phases'
        standard uncertainty, saving the cheap iteration that would only confirm it: the
        final step takes it along with the shift to the weighted optimum (about one sigma),
        within the 3 sigma of the one-step acceptance, and leaves the contraction times that.
        Above 0.05 (here or in this fit's own Gauss-Newton steps, cheap or final), the
        unweighted passes take Newton steps once the last step is under 0.02 rad.
    finish : bool
        False: stop once the cheap (non-synthesising) iterations have converged, with the
        noise level and variance model taken from a pixel subsample there, instead of the
        final synthesising passes: a starting point for a fit of a larger field, which
        makes those passes itself. With ``sample_noise=False`` as well, not even the noise
        sample: the start of a fit that samples the noise itself (the noise level used is
        then ``noise_var``); its covariance and amplitude uncertainties are then NaN.
    sample_noise : bool
        See ``finish``.
    first_final : bool
        Make the first pass a final (synthesising) one: the start is already within the
        noise of the optimum (e.g. from a fit of a binned copy of the image).
    field : {"rigid", "affine"}
        The lattice model: one rotation and one scale, or the two carrier vectors free.
    carriers : ndarray (2, 2) or None
        ``field="affine"``: the starting carrier vectors (rows, rad/px), e.g. of an
        affine fit of a smaller region; None: those of ``kappa`` and ``theta``.
    grid : Grid or None
        The :class:`~phasepose._lattice.model.Grid` of ``grid_xi``, ``weights`` and
        ``taper``, if already made (e.g. with the mask's moments summed in a pass over the
        mask that the caller made anyway); None: made here.

    Returns
    -------
    LatticeFit

    Raises
    ------
    ValueError
        For a ``weighting`` other than ``"auto"`` or ``"uniform"``, a ``field`` other than
        ``"rigid"`` or ``"affine"``.
    """
    options = _Options(weighting=weighting, estimate_variance=estimate_variance, max_iter=max_iter, tol=tol,
                       noise_tol=noise_tol, contraction=contraction, finish=finish, sample_noise=sample_noise,
                       first_final=first_final, field=field)
    orders = np.asarray(orders, dtype=int)
    if grid is None:
        grid = model.Grid(grid_xi[0], grid_xi[1], weights, taper)
    fit = _Iteration.start(image, grid, orders, kappa=kappa, theta=theta, phi=phi, amps=amps, a0=a0,
                           noise_var=noise_var, variance=variance, options=options, carriers=carriers)
    while fit.iterations < options.max_iter:
        newton = fit.begin_pass()
        sums, curvature = fit.final_pass(newton) if fit.final else fit.cheap_pass(newton)
        step = fit.gauss_newton_step(sums, curvature)
        if fit.final:
            if fit.final_converged(step):
                fit.converged = True
                break
        elif fit.cheap_passes_done(step):
            fit.final = True
            if not options.finish:  # a start for a larger fit: it makes the final passes itself
                if options.sample_noise:
                    fit.sample_start_noise()
                fit.converged = True
                break
        fit.end_pass(step)
    return fit.result()
