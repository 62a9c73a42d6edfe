"""f-k migration (2D Stolt) for confocal captures (Lindell, Wetzstein, O'Toole 2019, in 2D).

Exploding-reflector model: a confocal histogram recorded at OPL t = 2r + κ_j is a wave field
ψ(a, τ) emitted at τ = 0 by the hidden reflectors and recorded on the wall at the one-way distance
τ = (t − κ_j)/2, travelling at unit speed in τ. In 2D its dispersion relation is
ω_τ² = k_a² + k_z², so (Stolt)

    Ψ(k_a, k_z) = k_z / √(k_a² + k_z²) · Φ(k_a, ω_τ = √(k_a² + k_z²)),   k_z > 0,

with Φ the 2D Fourier transform of ψ(a, τ) and the image |ψ(a, z)| its inverse transform.

Steps: (1) resample each SPAD row onto τ_m = mΔτ (Δτ = Δt/2, linear interpolation between bin
centres, device delays removed); (2) amplitude ψ = √max(H, 0) · τ (undoes the 2D 1/r² radiometric
falloff of a point, the analogue of Lindell's √(H·z²) in 3D; ``amplitude_scaling=False`` uses H);
(3) zero-pad to (2N, 2M) and FFT; (4) Stolt interpolation (linear, complex) along ω_τ; (5) inverse
FFT, crop to the SPADs × the depth range.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from refnlos.imaging.planar import device_delays, planar_wall, resample_rows, to_image
from refnlos.imaging.reconstruction import Reconstruction


def confocal_tau_data(capture, laser_delta: Optional[float] = None, max_depth_m=None):
    """(wall, ψ[j, m], τ_m): confocal rows on the one-way distance grid τ_m = mΔt/2."""
    if capture.mode != "confocal":
        raise ValueError(f"capture.mode: this solver needs a 'confocal' capture, got "
                         f"{capture.mode!r}")
    if not np.all(np.isfinite(capture.H)):
        raise ValueError("capture.H: contains NaN or inf values")
    wall = planar_wall(capture)
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    kappa = device_delays(capture, laser_delta)[wall.order]
    dtau = capture.delta_t_m / 2.0
    t_end = capture.t_start_m + capture.n_bins * capture.delta_t_m
    tau_max = (t_end - kappa.min()) / 2.0
    if max_depth_m is not None:
        if not max_depth_m > 0:
            raise ValueError(f"max_depth_m: {max_depth_m!r} must be positive")
        tau_max = min(tau_max, float(max_depth_m))
    M = int(np.floor(tau_max / dtau)) + 1
    if M < 2:
        raise ValueError("capture: the time window holds no signal after the device delays")
    tau = np.arange(M) * dtau
    tq = 2.0 * tau[None, :] + kappa[:, None]
    psi = resample_rows(capture.H[wall.order], capture.t_start_m, capture.delta_t_m, tq)
    return wall, psi, tau


def reconstruct_fk(capture, *, laser_delta: Optional[float] = None, max_depth_m=None,
                   amplitude_scaling: bool = True) -> Reconstruction:
    """f-k migration of a confocal capture on a vertical wall with evenly spaced SPADs.

    Parameters
    ----------
    capture : confocal :class:`refnlos.capture.Capture`.
    laser_delta : δ for the laser-device distance (1 for a laser).
    max_depth_m : deepest depth reconstructed (default: the whole time window).
    amplitude_scaling : ψ = √max(H,0)·τ (True) or ψ = H (False).

    Returns
    -------
    :class:`Reconstruction` (camera ``"fk"``, filter ``"none"``) on x = depth along the wall
    normal (spacing Δt/2) and y = SPAD positions.
    """
    import scipy.fft  # here, not at module level: ~0.15 s of every import

    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    wall, psi, tau = confocal_tau_data(capture, laser_delta, max_depth_m)
    N, M = psi.shape
    if amplitude_scaling:
        psi = np.sqrt(np.maximum(psi, 0.0)) * tau[None, :]
    h = wall.spacing_m
    dtau = tau[1] - tau[0]
    Na, Mt = 2 * N, 2 * M
    Phi = scipy.fft.fftshift(scipy.fft.fft2(psi, s=(Na, Mt)))
    ka = scipy.fft.fftshift(2 * np.pi * scipy.fft.fftfreq(Na, d=h))      # (Na,)
    w = scipy.fft.fftshift(2 * np.pi * scipy.fft.fftfreq(Mt, d=dtau))    # (Mt,) ω_τ grid
    kz = w                                                                # target k_z grid
    wq = np.sqrt(ka[:, None] ** 2 + kz[None, :] ** 2)                     # ω_τ(k_a, k_z)
    dw = w[1] - w[0]
    # linear interpolation of Φ(k_a, ·) at wq on the uniform (shifted) ω grid
    u = (wq - w[0]) / dw
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    ok = (i0 >= 0) & (i0 + 1 < Mt)
    i0c = np.clip(i0, 0, Mt - 2)
    rows = np.arange(Na)[:, None]
    val = (1 - f) * Phi[rows, i0c] + f * Phi[rows, i0c + 1]
    val = np.where(ok & (kz[None, :] > 0), val, 0.0)
    val *= np.abs(kz[None, :]) / np.maximum(wq, 1e-9)
    vol = scipy.fft.ifft2(scipy.fft.ifftshift(val))[:N, :M]
    img, x_m, y_m = to_image(np.abs(vol), wall.a_m, tau, wall)
    params = dict(method="fk", mode="confocal", laser_delta=float(laser_delta),
                  amplitude_scaling=bool(amplitude_scaling), delta_t_m=float(capture.delta_t_m),
                  t_start_m=float(capture.t_start_m), first_and_last=bool(capture.first_and_last),
                  depth_step_m=float(dtau))
    return Reconstruction(img.astype(np.float32), x_m, y_m, "fk", "none", params=params)
