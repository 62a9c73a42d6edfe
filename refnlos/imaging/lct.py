r"""Light-cone transform (LCT, O'Toole, Lindell, Wetzstein 2018) derived for flatland.

Derivation (2D). A confocal measurement of a hidden albedo ρ(a', z') with radiometric falloff
1/r^α (α = 2 in flatland: 1/r per leg, cosines dropped as in the 3D LCT), r = √((a − a')² + z'²):

    τ(a, t) = ∫∫ ρ(a', z') r^{−α} δ(2r − t) da' dz'.

With v = (t/2)² and δ(2r − t) = ½ δ(r − √v) = r δ(r² − v):

    τ(a, 2√v) = v^{(1−α)/2} ∫∫ ρ(a', z') δ((a − a')² + z'² − v) da' dz'.

Substituting u = z'² (dz' = du / (2√u)):

    v^{(α−1)/2} τ(a, 2√v) = ∫∫ [ρ(a', √u) / (2√u)] δ((a − a')² + u − v) da' du,

a shift-invariant 2D convolution in (a, v) with the kernel h(a, w) = δ(a² − w) (a parabola).
In flatland α = 2, so the time axis is resampled to v = (t/2)² and scaled by **v^{1/2}**
(REFERENCE §5; in 3D α = 4 gives O'Toole's v^{3/2}). Inversion: Wiener deconvolution of
R_t{τ} = v^{1/2} τ(a, 2√v) with the discretised parabola, then ρ(a, z) = 2z · R_z^{-1}(a, u = z²)
resampled onto a uniform depth grid, and clipped at 0 (Lindell's max(·, 0)).

Discretisation: v_m = m Δv on M points up to v_max = τ_max²; h[j, m] = 1 at m = round((jh)²/Δv)
for lateral offsets |j| < N, normalised to unit L2 norm; arrays zero-padded to (2N, 2M).
``method="backprojection"`` replaces the Wiener inverse by the adjoint (conj(ĥ)).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from refnlos.imaging.fk import confocal_tau_data
from refnlos.imaging.planar import resample_rows, device_delays, to_image
from refnlos.imaging.reconstruction import Reconstruction


def reconstruct_lct(capture, *, snr: float = 1e-1, method: str = "wiener",
                    laser_delta: Optional[float] = None, max_depth_m=None,
                    alpha: float = 2.0) -> Reconstruction:
    """2D LCT of a confocal capture on a vertical wall with evenly spaced SPADs.

    Parameters
    ----------
    capture : confocal :class:`refnlos.capture.Capture`.
    snr : Wiener signal-to-noise ratio (the inverse adds 1/snr to |ĥ|²).
    method : ``wiener`` (deconvolution) or ``backprojection`` (adjoint only).
    laser_delta : δ for the laser-device distance.
    max_depth_m : deepest depth (default: the whole time window).
    alpha : radiometric falloff exponent (2 in flatland); the time scaling is v^{(α−1)/2}.

    Returns
    -------
    :class:`Reconstruction` (camera ``"lct"``, filter ``"none"``): x = depth along the wall
    normal (spacing Δt/2), y = SPAD positions.
    """
    import scipy.fft  # here, not at module level: ~0.15 s of every import

    if method not in ("wiener", "backprojection"):
        raise ValueError(f"method: {method!r} is not one of 'wiener', 'backprojection'")
    if not (np.isfinite(snr) and snr > 0):
        raise ValueError(f"snr: {snr!r} must be a positive number")
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    wall, _, tau = confocal_tau_data(capture, laser_delta, max_depth_m)
    N, M = capture.n_spads, len(tau)
    h = wall.spacing_m
    v_max = tau[-1] ** 2
    dv = v_max / (M - 1)
    v = np.arange(M) * dv
    kappa = device_delays(capture, laser_delta)[wall.order]
    tq = 2.0 * np.sqrt(v)[None, :] + kappa[:, None]
    data = resample_rows(capture.H[wall.order], capture.t_start_m, capture.delta_t_m, tq)
    data *= v[None, :] ** ((alpha - 1.0) / 2.0)

    Na, Mv = 2 * N, 2 * M
    psf = np.zeros((Na, Mv))
    j = np.arange(-(N - 1), N)
    m = np.rint((j * h) ** 2 / dv).astype(np.int64)
    ok = m < Mv
    psf[j[ok] % Na, m[ok]] = 1.0
    psf /= np.linalg.norm(psf)
    fpsf = scipy.fft.fft2(psf)
    if method == "wiener":
        inv = np.conj(fpsf) / (np.abs(fpsf) ** 2 + 1.0 / snr)
    else:
        inv = np.conj(fpsf)
    R = scipy.fft.ifft2(scipy.fft.fft2(data, s=(Na, Mv)) * inv).real[:N, :M]  # R(a, u)
    # ρ(a, z) = 2z · R(a, u = z²) on the uniform depth grid z = τ
    z = tau
    uq = z ** 2
    rho = np.empty((N, M))
    for i in range(N):
        rho[i] = 2.0 * z * np.interp(uq, v, R[i])
    rho = np.maximum(rho, 0.0)
    img, x_m, y_m = to_image(rho, wall.a_m, z, wall)
    params = dict(method="lct", lct_method=method, snr=float(snr), alpha=float(alpha),
                  mode="confocal", laser_delta=float(laser_delta),
                  delta_t_m=float(capture.delta_t_m), t_start_m=float(capture.t_start_m),
                  first_and_last=bool(capture.first_and_last), depth_step_m=float(tau[1]))
    return Reconstruction(img.astype(np.float32), x_m, y_m, "lct", "none", params=params)
