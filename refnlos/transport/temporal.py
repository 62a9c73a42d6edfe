"""Temporal terms of the transient path integral, sampled inside it.

The transient path integral (Jarabo et al. 2014) of a path x̄ = x0 … x_k has, besides the spatial
throughput, three temporal factors: the emitter's time profile L_e(x0 → x1, Δt0), a scattering
delay Δt_i at every vertex (zero for ordinary surfaces) and the sensor's temporal importance W_e.
The recorded time is

    t = Σ_j OPL(x_j, x_j+1) + Δt0 + Σ_i Δt_i + Δt_s,

and refnlos samples every Δt from its distribution along with the path (each distribution is a
normalised 1D density, so the weights do not change and only time moves):

- ``emitter_profile``: one Δt0 per light path at emission (a pulse of finite duration);
- ``scattering_delays``: one Δt_i per scattering event (every path vertex, the relay-wall
  vertices included, and the wall point x_s of every connection) on a segment whose material
  has a profile;
- ``sensor_profile``: one Δt_s per deposit (connect: per connection, vicinity: per deposit), the
  sensor's impulse response (IRF).

For a path-independent emitter and sensor profile this gives H = H_δ ⊗ L_e ⊗ W_e exactly (H_δ:
the delta-pulse, ideal-sensor result), and for one scattering event on a delayed material per
recorded path H = H_δ ⊗ p_Δt; the tests check these convolutions.

Times are OPL metres (c = 1) like everything else. The profiles are small frozen dataclasses;
``sample(u)`` maps a uniform Float u ∈ [0, 1) to a delay with Dr.Jit (inverse CDF), ``cdf`` /
``pdf`` / :meth:`TimeProfile.kernel_on_bins` are NumPy, for tests and post-processing.

Delays use their own random stream per path (``tracer.path_rng`` with the batch seeds XOR-ed
by constants): the spatial paths of a render with profiles are the same as without them (same
seed and batch size), as long as the time-window culling stops the same paths (a path is only
culled when no delay, however small, could bring it back into the window).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np

from ..runtime.backend import aligned_array
from .scene_data import TransportError

__all__ = ["DeltaProfile", "GaussianProfile", "ExponentialDelay", "TabulatedProfile",
           "GateResponse", "TimeProfile", "convolve_bins", "TemporalSpec", "build_temporal"]

#: FWHM = GAUSS_FWHM · σ (2 √(2 ln 2)).
GAUSS_FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: PCG32's next_float32 gives u = k 2^-23, k < 2^23; samplers centre u in its cell by this much.
_U_HALF_STEP = 2.0 ** -24
#: |z| of the largest float32 Gaussian quantile the sampler returns is < this (≈ 5.3).
_GAUSS_ZMAX = 5.5
#: −log of the smallest 1 − u the exponential sampler sees (2^-24): 16.6 lifetimes.
_EXP_TMAX = 24.0 * math.log(2.0)


def _finite(name, v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TransportError(f"{name}: {v!r} is not a number (OPL metres)") from None
    if not math.isfinite(x):
        raise TransportError(f"{name}: {v!r} must be a finite length in OPL metres")
    return x


class TimeProfile:
    """Common NumPy side of the time profiles (1D delay distributions, OPL metres)."""

    #: The delay is always this value (a delta); None for spread profiles.
    fixed_m: Optional[float] = None

    # -- to be provided by the subclasses ----------------------------------------------
    def cdf(self, t_m):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def mean_m(self) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def support_m(self) -> Tuple[float, float]:  # pragma: no cover - abstract
        """(lo, hi): every delay ``sample`` returns lies in [lo, hi] (finite)."""
        raise NotImplementedError

    def params(self, T):
        """Run-time parameters of :meth:`sample` as opaque Dr.Jit values (uploaded outside any
        kernel loop; a change of value does not recompile the kernel)."""
        return None

    def sample(self, u, params=None):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------
    @property
    def is_identity(self) -> bool:
        """True for a zero delay (no code is compiled for it)."""
        return self.fixed_m == 0.0

    def kernel_on_bins(self, delta_t_m: float):
        """The delay as a kernel on time bins of width ``delta_t_m``.

        Returns ``(j0, K)``: an arrival uniformly distributed inside bin m is moved to bin
        m + j0 + i with probability K[i] (K sums to 1). Exactly, with G(x) = ∫_{−∞}^x F(s) ds
        the integrated CDF: K_j = ∫_0^1 [F((j+1−f)Δ) − F((j−f)Δ)] df
        = [G((j+1)Δ) − 2 G(jΔ) + G((j−1)Δ)] / Δ.
        """
        dt = float(delta_t_m)
        if not (dt > 0 and math.isfinite(dt)):
            raise TransportError(f"delta_t_m: {delta_t_m!r} must be a positive bin width")
        lo, hi = self.support_m
        j0 = int(math.floor(lo / dt)) - 1
        j1 = int(math.floor(hi / dt)) + 1
        x = np.arange(j0 - 1, j1 + 2, dtype=float) * dt
        G = self.integrated_cdf(x)
        K = (G[2:] - 2.0 * G[1:-1] + G[:-2]) / dt
        K = np.clip(K, 0.0, None)
        return j0, K / K.sum()

    def integrated_cdf(self, t_m):  # pragma: no cover - abstract
        """G(t) = ∫_{−∞}^t F(s) ds (NumPy)."""
        raise NotImplementedError



def _check_profile(name, p):
    if not isinstance(p, TimeProfile):
        raise TransportError(
            f"{name}: {p!r} is not a time profile; use DeltaProfile, GaussianProfile, "
            "ExponentialDelay, TabulatedProfile or GateResponse from refnlos.transport.temporal")
    return p


def _dr():
    from ..runtime.backend import drjit
    return drjit()


def _opaque(T, v):
    return T.dr.opaque(T.Float, float(v))


@dataclass(frozen=True)
class DeltaProfile(TimeProfile):
    """A fixed delay of ``delay_m`` OPL metres (default 0: the ideal delta pulse / sensor)."""

    delay_m: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "delay_m", _finite("DeltaProfile.delay_m", self.delay_m))

    @property
    def fixed_m(self):
        return self.delay_m

    def cdf(self, t_m):
        return np.where(np.asarray(t_m, float) >= self.delay_m, 1.0, 0.0)

    def integrated_cdf(self, t_m):
        return np.maximum(np.asarray(t_m, float) - self.delay_m, 0.0)

    def pdf(self, t_m):
        """A delta has no density: zero everywhere (its mass is at ``delay_m``)."""
        return np.zeros_like(np.asarray(t_m, float))

    @property
    def mean_m(self):
        return self.delay_m

    @property
    def support_m(self):
        return (self.delay_m, self.delay_m)

    def params(self, T):
        return (_opaque(T, self.delay_m),)

    def sample(self, u, params=None):
        d = self.delay_m if params is None else params[0]
        return 0.0 * u + d


@dataclass(frozen=True)
class GaussianProfile(TimeProfile):
    """A Gaussian pulse (or jitter) of full width at half maximum ``fwhm_m`` centred at
    ``mean_m`` (σ = FWHM / 2.3548). Sampled by the inverse CDF, z = √2 erf⁻¹(2u − 1): the
    float32 quantiles reach ±5.3σ (the mass beyond, < 1.2e-7, is not sampled)."""

    fwhm_m: float
    mean_m: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "fwhm_m", _finite("GaussianProfile.fwhm_m", self.fwhm_m))
        object.__setattr__(self, "mean_m", _finite("GaussianProfile.mean_m", self.mean_m))
        if not self.fwhm_m > 0:
            raise TransportError(f"GaussianProfile.fwhm_m: {self.fwhm_m!r} must be > 0 (OPL "
                                 "metres; use DeltaProfile for no spread)")

    @property
    def sigma_m(self) -> float:
        return self.fwhm_m / GAUSS_FWHM

    @property
    def support_m(self):
        s = _GAUSS_ZMAX * self.sigma_m
        return (self.mean_m - s, self.mean_m + s)

    def cdf(self, t_m):
        from scipy.special import ndtr
        return ndtr((np.asarray(t_m, float) - self.mean_m) / self.sigma_m)

    def integrated_cdf(self, t_m):
        from scipy.special import ndtr
        z = (np.asarray(t_m, float) - self.mean_m) / self.sigma_m
        return self.sigma_m * (z * ndtr(z) + np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi))

    def pdf(self, t_m):
        z = (np.asarray(t_m, float) - self.mean_m) / self.sigma_m
        return np.exp(-0.5 * z * z) / (math.sqrt(2 * math.pi) * self.sigma_m)

    def params(self, T):
        return (_opaque(T, self.mean_m), _opaque(T, math.sqrt(2.0) * self.sigma_m))

    def sample(self, u, params=None):
        dr = _dr()
        mu, s2 = ((self.mean_m, math.sqrt(2.0) * self.sigma_m) if params is None else params)
        x = dr.clip(2.0 * u - 1.0 + 2.0 * _U_HALF_STEP, -1.0 + 2.0 * _U_HALF_STEP,
                    1.0 - 2.0 * _U_HALF_STEP)
        return mu + s2 * dr.erfinv(x)


@dataclass(frozen=True)
class ExponentialDelay(TimeProfile):
    """An exponential delay p(τ) = exp(−τ/ℓ)/ℓ, τ ≥ 0, of mean ``lifetime_m`` = ℓ (a
    fluorescence-like re-emission delay; also a simple SPAD diffusion tail)."""

    lifetime_m: float

    def __post_init__(self):
        v = _finite("ExponentialDelay.lifetime_m", self.lifetime_m)
        if not v > 0:
            raise TransportError(f"ExponentialDelay.lifetime_m: {self.lifetime_m!r} must be > 0 "
                                 "(OPL metres)")
        object.__setattr__(self, "lifetime_m", v)

    @property
    def mean_m(self):
        return self.lifetime_m

    @property
    def support_m(self):
        return (0.0, (_EXP_TMAX + 1.0) * self.lifetime_m)

    def cdf(self, t_m):
        t = np.asarray(t_m, float)
        return np.where(t > 0, -np.expm1(-np.maximum(t, 0.0) / self.lifetime_m), 0.0)

    def integrated_cdf(self, t_m):
        t = np.maximum(np.asarray(t_m, float), 0.0)
        return t + self.lifetime_m * np.expm1(-t / self.lifetime_m)

    def pdf(self, t_m):
        t = np.asarray(t_m, float)
        return np.where(t >= 0, np.exp(-np.maximum(t, 0) / self.lifetime_m) / self.lifetime_m,
                        0.0)

    def params(self, T):
        return (_opaque(T, self.lifetime_m),)

    def sample(self, u, params=None):
        dr = _dr()
        ell = self.lifetime_m if params is None else params[0]
        # 1 − u − half a step ∈ (0, 1): the centre of u's cell, never log(0).
        return -ell * dr.log(dr.maximum(1.0 - u - _U_HALF_STEP, _U_HALF_STEP))


@dataclass(frozen=True)
class GateResponse(TimeProfile):
    """A box impulse response: the delay is uniform in [``t_open_m``, ``t_close_m``].

    This is the gate as an *impulse response* (IRF), normalised to unit area, so that
    H = H_δ ⊗ W_e with W_e(τ) = 1 / (t_close − t_open) on the gate and the time integral of H
    is unchanged. (A gated detector that integrates the signal over [t_g + a, t_g + b] and is
    indexed by its gate time t_g measures ∫ H(t_g + s) 1[a ≤ s ≤ b] ds = (b − a) ·
    (H ⊗ U[−b, −a])(t_g): use ``GateResponse(-b, -a)`` and multiply H by b − a.)
    """

    t_open_m: float
    t_close_m: float

    def __post_init__(self):
        a = _finite("GateResponse.t_open_m", self.t_open_m)
        b = _finite("GateResponse.t_close_m", self.t_close_m)
        if not b > a:
            raise TransportError(f"GateResponse.t_close_m: {self.t_close_m!r} must be > t_open_m "
                                 f"({self.t_open_m!r}); use DeltaProfile for a zero-width gate")
        object.__setattr__(self, "t_open_m", a)
        object.__setattr__(self, "t_close_m", b)

    @property
    def mean_m(self):
        return 0.5 * (self.t_open_m + self.t_close_m)

    @property
    def support_m(self):
        return (self.t_open_m, self.t_close_m)

    def cdf(self, t_m):
        t = np.asarray(t_m, float)
        return np.clip((t - self.t_open_m) / (self.t_close_m - self.t_open_m), 0.0, 1.0)

    def integrated_cdf(self, t_m):
        t = np.asarray(t_m, float)
        a, b = self.t_open_m, self.t_close_m
        q = np.clip(t, a, b)
        return (q - a) ** 2 / (2.0 * (b - a)) + np.maximum(t - b, 0.0)

    def pdf(self, t_m):
        t = np.asarray(t_m, float)
        w = self.t_close_m - self.t_open_m
        return np.where((t >= self.t_open_m) & (t < self.t_close_m), 1.0 / w, 0.0)

    def params(self, T):
        return (_opaque(T, self.t_open_m), _opaque(T, self.t_close_m - self.t_open_m))

    def sample(self, u, params=None):
        a, w = ((self.t_open_m, self.t_close_m - self.t_open_m) if params is None else params)
        return a + w * (u + _U_HALF_STEP)


@dataclass(frozen=True, eq=True)
class TabulatedProfile(TimeProfile):
    """A piecewise-constant density given as a table (a measured pulse or IRF histogram).

    ``times_m`` are the N + 1 increasing bin edges (OPL metres), ``weights`` the N non-negative
    probability masses of the bins (any scale; normalised here). Sampled by the inverse CDF:
    a binary search of u in the cumulative table (uploaded once, opaque) and a uniform position
    inside the bin. :meth:`from_bins` builds one from a start time, a bin width and counts.
    """

    times_m: Tuple[float, ...]
    weights: Tuple[float, ...]

    def __post_init__(self):
        try:
            t = np.asarray(self.times_m, dtype=float).ravel()
            w = np.asarray(self.weights, dtype=float).ravel()
        except (TypeError, ValueError):
            raise TransportError("TabulatedProfile: times_m and weights must be sequences of "
                                 "numbers") from None
        if len(w) == 0:
            raise TransportError("TabulatedProfile.weights: the table is empty; give at least "
                                 "one bin (N weights, N + 1 edges in times_m)")
        if len(t) != len(w) + 1:
            raise TransportError(f"TabulatedProfile.times_m: {len(t)} edges for {len(w)} weights; "
                                 "give N + 1 bin edges for N weights")
        if not np.all(np.isfinite(t)):
            raise TransportError("TabulatedProfile.times_m: contains NaN or inf; give finite "
                                 "edges in OPL metres")
        if not np.all(np.diff(t) > 0):
            raise TransportError("TabulatedProfile.times_m: the edges must be strictly increasing")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise TransportError("TabulatedProfile.weights: must be finite and >= 0 (NaN, inf or "
                                 "a negative weight found)")
        if not w.sum() > 0:
            raise TransportError("TabulatedProfile.weights: all zero; give at least one positive "
                                 "weight")
        object.__setattr__(self, "times_m", tuple(float(v) for v in t))
        object.__setattr__(self, "weights", tuple(float(v) for v in w))

    @classmethod
    def from_bins(cls, t_start_m: float, delta_t_m: float, weights) -> "TabulatedProfile":
        """The table of ``len(weights)`` bins of width ``delta_t_m`` starting at ``t_start_m``."""
        dt = _finite("TabulatedProfile.delta_t_m", delta_t_m)
        if not dt > 0:
            raise TransportError(f"TabulatedProfile.delta_t_m: {delta_t_m!r} must be > 0")
        n = len(np.asarray(weights).ravel())
        return cls(tuple(float(t_start_m) + dt * np.arange(n + 1)), tuple(np.ravel(weights)))

    def __repr__(self):
        n = len(self.weights)
        if n <= 8:
            return f"TabulatedProfile(times_m={self.times_m!r}, weights={self.weights!r})"
        return (f"TabulatedProfile(<{n} bins over [{self.times_m[0]!r}, {self.times_m[-1]!r}] m, "
                f"mean {self.mean_m:.6g} m>)")

    @property
    def _cum(self):
        w = np.asarray(self.weights)
        c = np.concatenate([[0.0], np.cumsum(w)])
        return c / c[-1]

    @property
    def mean_m(self):
        t = np.asarray(self.times_m)
        w = np.asarray(self.weights)
        return float(np.sum(w * 0.5 * (t[1:] + t[:-1])) / w.sum())

    @property
    def support_m(self):
        return (self.times_m[0], self.times_m[-1])

    def cdf(self, t_m):
        return np.interp(np.asarray(t_m, float), self.times_m, self._cum)

    def integrated_cdf(self, t_m):
        t = np.asarray(t_m, float)
        e = np.asarray(self.times_m)
        c = self._cum
        Ge = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(e))])
        i = np.clip(np.searchsorted(e, t, side="right") - 1, 0, len(e) - 2)
        x = np.clip(t, e[0], e[-1]) - e[i]
        slope = (c[i + 1] - c[i]) / (e[i + 1] - e[i])
        return Ge[i] + c[i] * x + 0.5 * slope * x * x + np.maximum(t - e[-1], 0.0)

    def pdf(self, t_m):
        t = np.asarray(t_m, float)
        e = np.asarray(self.times_m)
        w = np.asarray(self.weights) / np.sum(self.weights)
        i = np.clip(np.searchsorted(e, t, side="right") - 1, 0, len(w) - 1)
        inside = (t >= e[0]) & (t < e[-1])
        return np.where(inside, w[i] / np.diff(e)[i], 0.0)

    def params(self, T):
        dr = T.dr
        c = T.Float(aligned_array(self._cum, np.float32))
        e = T.Float(aligned_array(self.times_m, np.float32))
        dr.make_opaque(c, e)
        return (c, e)

    def sample(self, u, params=None):
        dr = _dr()
        Float = type(u)
        if params is None:
            params = (Float(aligned_array(self._cum, np.float32)),
                      Float(aligned_array(self.times_m, np.float32)))
        c, e = params
        n = len(self.weights)
        uc = u + _U_HALF_STEP
        # First edge index j in [1, n] with c[j] > u; bin j − 1.
        j = dr.binary_search(1, n, lambda i: dr.gather(Float, c, i) <= uc)
        i = j - 1
        c0 = dr.gather(Float, c, i)
        c1 = dr.gather(Float, c, j)
        e0 = dr.gather(Float, e, i)
        e1 = dr.gather(Float, e, j)
        den = c1 - c0
        frac = dr.select(den > 0, dr.clip((uc - c0) / den, 0.0, 1.0), 0.5)
        return e0 + frac * (e1 - e0)


def convolve_bins(H, profile: TimeProfile, delta_t_m: float):
    """Linear convolution of H along its last (time) axis with ``profile`` binned by
    :meth:`TimeProfile.kernel_on_bins` (same length; energy moved outside the window is lost).
    A post-processing approximation of what the sampled profile does inside the path integral
    (exact up to the arrival distribution inside each bin)."""
    H = np.asarray(H, float)
    j0, K = _check_profile("profile", profile).kernel_on_bins(delta_t_m)
    n = H.shape[-1]
    out = np.zeros_like(H)
    for i, k in enumerate(K):
        s = j0 + i
        if k == 0 or abs(s) >= n:
            continue
        if s >= 0:
            out[..., s:] += k * H[..., :n - s]
        else:
            out[..., :n + s] += k * H[..., -s:]
    return out


# ------------------------------------------------------------------------------------------
# Kernel side
# ------------------------------------------------------------------------------------------

#: Material profile index of materials without a scattering delay.
NO_PROFILE = 0xFFFFFFFF


class _Bound:
    """A profile with its uploaded parameters."""

    def __init__(self, T, profile: TimeProfile):
        self.profile = profile
        self.params = profile.params(T)

    def sample(self, rng):
        return self.profile.sample(rng.next_float32(), self.params)


@dataclass
class TemporalSpec:
    """The temporal terms of one render, ready for the kernel (:func:`build_temporal`).

    ``emitter`` / ``sensor``: the profiles (None: none or a zero delay); ``scattering``:
    {material index: profile} (zero delays left out); ``n_materials``, ``wall_material``: the
    engine's material table; ``metadata``: the reprs recorded in ``Capture.metadata``.
    """

    emitter: Optional[TimeProfile]
    sensor: Optional[TimeProfile]
    scattering: dict
    n_materials: int
    wall_material: int
    bounce_max: int
    metadata: dict
    _bound: dict = field(default_factory=dict, repr=False)

    @property
    def wall_delay(self) -> bool:
        """The relay-wall material has a scattering delay (drawn at x_s of each connection)."""
        return self.wall_material in self.scattering

    @property
    def cull_slack_m(self) -> float:
        """How much earlier than the geometric bound later delays can make a path arrive
        (the time-window culling is extended by it; 0 for non-negative delays). A path has at
        most bounce_max + 1 scattering events and one sensor delay per deposit."""
        s = 0.0
        if self.sensor is not None:
            s += max(0.0, -self.sensor.support_m[0])
        if self.scattering:
            lo = min(p.support_m[0] for p in self.scattering.values())
            s += (self.bounce_max + 1) * max(0.0, -lo)
        return s

    def upload(self, T) -> "TemporalSpec":
        """Upload the run-time parameters and the material → profile table (outside any
        kernel loop)."""
        b = {}
        if self.emitter is not None:
            b["emitter"] = _Bound(T, self.emitter)
        if self.sensor is not None:
            b["sensor"] = _Bound(T, self.sensor)
        if self.scattering:
            distinct = []
            for p in self.scattering.values():
                if p not in distinct:
                    distinct.append(p)
            b["scatter"] = [_Bound(T, p) for p in distinct]
            table = np.full(max(self.n_materials, 1), NO_PROFILE, np.uint32)
            for m, p in self.scattering.items():
                table[m] = distinct.index(p)
            t = T.UInt32(aligned_array(table, np.uint32))
            T.dr.make_opaque(t)
            b["mat_profile"] = t
            if self.wall_delay:
                b["wall"] = b["scatter"][distinct.index(self.scattering[self.wall_material])]
        self._bound = b
        return self

    # -- delays, called inside the kernel (each draws one uniform from ``rng``) -------------
    def emitter_delay(self, rng):
        """Δt0 of a new light path."""
        return self._bound["emitter"].sample(rng)

    def sensor_delay(self, rng):
        """Δt_s of one deposit."""
        return self._bound["sensor"].sample(rng)

    def wall_scatter_delay(self, rng):
        """Δt of the scattering at the wall point x_s of a connection."""
        return self._bound["wall"].sample(rng)

    def scatter_delay(self, m, rng):
        """Δt of a scattering event on material index ``m`` (0 where it has no profile)."""
        dr = _dr()
        b = self._bound
        idx = dr.gather(type(m), b["mat_profile"], m)
        u = rng.next_float32()
        d = dr.zeros(type(u), dr.width(u))
        for i, bp in enumerate(b["scatter"]):
            d = dr.select(idx == i, bp.profile.sample(u, bp.params), d)
        return d


def _materials(scene):
    """The scene's material table in the engine's index order (scene_data.prepare)."""
    from ..scene.geometry import flatten_scene
    mats = list(flatten_scene(scene).materials)
    if scene.wall is not None:
        mats.append(scene.wall.material)
    return mats


def build_temporal(scene, *, emitter_profile=None, sensor_profile=None, scattering_delays=None,
                   bounce_max: int = 11) -> Optional[TemporalSpec]:
    """Validate the temporal arguments of a render and map the scattering delays to material
    indices (by equality of the material dataclasses, the relay-wall material included).

    Returns None when no profile is given. A given zero delay (``DeltaProfile()``) is recorded
    in the metadata but compiles nothing."""
    meta = {}
    em = se = None
    if emitter_profile is not None:
        em = _check_profile("emitter_profile", emitter_profile)
        meta["emitter_profile"] = repr(em)
        em = None if em.is_identity else em
    if sensor_profile is not None:
        se = _check_profile("sensor_profile", sensor_profile)
        meta["sensor_profile"] = repr(se)
        se = None if se.is_identity else se
    scat = {}
    if scattering_delays is not None:
        if not isinstance(scattering_delays, Mapping):
            raise TransportError(
                f"scattering_delays: {type(scattering_delays).__name__} is not a mapping; give "
                "{material: profile} with materials of the scene")
        from ..scene.model import MATERIAL_TYPES
        mats = _materials(scene)
        md = {}
        for mat, prof in scattering_delays.items():
            if type(mat) not in MATERIAL_TYPES.values():
                raise TransportError(f"scattering_delays: key {mat!r} is not a refnlos material "
                                     f"({', '.join(c.__name__ for c in MATERIAL_TYPES.values())})")
            _check_profile(f"scattering_delays[{mat!r}]", prof)
            hits = [i for i, m in enumerate(mats) if m == mat]
            if not hits:
                raise TransportError(
                    f"scattering_delays: material {mat!r} is not used in the scene (its "
                    f"materials are {', '.join(sorted({repr(m) for m in mats}))}); use one of "
                    "them (materials are matched by equality)")
            md[repr(mat)] = repr(prof)
            if not prof.is_identity:
                for i in hits:
                    scat[i] = prof
        meta["scattering_delays"] = md
    if not meta:
        return None
    mats = _materials(scene)
    wall_mat = len(mats) - 1 if scene.wall is not None else -1
    return TemporalSpec(emitter=em, sensor=se, scattering=scat, n_materials=len(mats),
                        wall_material=wall_mat, bounce_max=int(bounce_max), metadata=meta)
