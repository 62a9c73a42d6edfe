"""Phasor-field reconstruction by 2D Rayleigh–Sommerfeld diffraction (RSD), per frequency.

For a vertical relay wall with evenly spaced SPADs (lateral coordinate a, spacing h) and voxels at
depth z and lateral position b, the phasor-field confocal-camera image at virtual time 0 is

    U(b, z) = Σ_ω P̂(ω) · E_ω(b, z) · Σ_j Ĥ'_j(ω) G_ω(√((b − a_j)² + z²)),

where
- Ĥ'_j(ω) = Σ_n H[j, n] e^{−iω(t_n − κ_j)} is the temporal spectrum of SPAD j with its device
  delay κ_j removed (t_n the bin centres, ω in rad per metre of OPL);
- P̂(ω) = (σ√(2π)/Δt) exp(−σ²(ω − ω₀)²/2), ω₀ = 2π/λ: the spectrum of the phasor kernel
  K(t) = exp(−t²/2σ²) e^{iω₀t} (the same filter as the backprojection's, so both agree);
- G_ω(r) = e^{iπ/4} √(πω/2) · H₀⁽¹⁾(ωr) ≈ e^{iωr}/√r: the 2D free-space Green's function
  (Hankel function, amplitude ∝ 1/√r), normalised so that its phase matches backprojection;
- E_ω(b, z) = G_ω(|x_l − x_v|) for a single capture (virtual point illumination at the laser spot)
  and, for a confocal capture, the sensor propagator is squared instead (G_ω² : the light travels
  |s − x_v| twice), with E = 1.

The sum over j is a 1D convolution along the wall: evaluated with zero-padded FFTs for every
(frequency, depth) pair at once. Lateral output positions are the SPAD positions extended by
``pad`` spacings on each side. Frequencies are kept where |P̂| > 10⁻³ max.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from refnlos.imaging import filters
from refnlos.imaging.planar import device_delays, planar_wall, to_image
from refnlos.imaging.reconstruction import Reconstruction


def green_2d(omega: np.ndarray, r: np.ndarray, exact_below: float = 30.0) -> np.ndarray:
    """G_ω(r) = e^{iπ/4}·√(πω/2)·H₀⁽¹⁾(ωr) (≈ e^{iωr}/√r) for ω ≥ 0 and G_{−|ω|} = conj(G_{|ω|})
    (the Green's function of a real time signal), G_0 = 0; broadcasting. Uses scipy's
    ``hankel1`` for |ω|r < ``exact_below`` and the 3-term asymptotic series above (rel. error
    < 1e-6 there).

    Negative frequencies occur when the phasor band reaches below 0, i.e. for σ ≲ 0.59 λ
    (|ω − ω₀| < 3.7/σ kept by :func:`reconstruct_rsd`); √(πω/2) of a negative ω used to turn the
    whole image into NaN."""
    import scipy.special

    omega = np.asarray(omega, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    shape = np.broadcast_shapes(omega.shape, r.shape)
    w = np.broadcast_to(omega, shape).ravel()
    rr = np.broadcast_to(r, shape).ravel()
    w_abs = np.abs(w)
    x = np.maximum(w_abs * rr, 1e-12)
    # asymptotic: H0(x) ≈ sqrt(2/(πx)) e^{i(x − π/4)} (1 − i/(8x) − 9/(128x²) + 75i/(1024x³))
    inv = 1.0 / x
    series = 1.0 - 1j * inv / 8.0 - 9.0 * inv ** 2 / 128.0 + 75j * inv ** 3 / 1024.0
    g = np.exp(1j * x) * series / np.sqrt(np.maximum(rr, 1e-12))
    small = x < exact_below
    if np.any(small):
        g[small] = (np.exp(1j * np.pi / 4) * np.sqrt(np.pi * w_abs[small] / 2.0)
                    * scipy.special.hankel1(0, x[small]))
    g[w_abs == 0] = 0.0
    neg = w < 0
    g[neg] = np.conj(g[neg])
    g = g.reshape(shape)
    return g[()] if shape == () else g


def reconstruct_rsd(capture, *, wavelength_m: float = 0.03, sigma_m: float = 0.03,
                    cycles: Optional[float] = None,
                    depths_m: Optional[Sequence[float]] = None,
                    depth_range_m=(0.05, 1.5), depth_step_m: Optional[float] = None,
                    pad: Optional[int] = None, laser_delta: Optional[float] = None,
                    freq_threshold: float = 1e-3, depth_chunk: int = 16) -> Reconstruction:
    """Phasor-field RSD reconstruction of a ``single`` or ``confocal`` capture (module docstring).

    Parameters
    ----------
    capture : :class:`refnlos.capture.Capture` with SPADs evenly spaced on a vertical wall.
    wavelength_m, sigma_m, cycles : phasor wavelength λ and envelope σ (metres) or σ = cycles·λ/6.
    depths_m : depths z (metres from the wall, into the hidden side); default
        ``arange(depth_range_m[0], depth_range_m[1], depth_step_m)``, step = SPAD spacing.
    pad : lateral padding (SPAD spacings each side; default n_spads // 2).
    laser_delta : δ of the laser-device distance (1 for a laser).
    freq_threshold : keep frequencies with |P̂(ω)| above this fraction of its maximum.
    depth_chunk : depths propagated together (memory/speed trade-off).

    Returns
    -------
    :class:`Reconstruction` (camera ``"rsd"``, filter ``"phasor"``): x along the wall normal
    (voxel depths), y along the wall (SPAD positions ± pad).
    """
    import scipy.fft  # here, not at module level: ~0.15 s of every import

    if capture.mode not in ("single", "confocal"):
        raise ValueError(f"capture.mode: RSD supports 'single' and 'confocal' captures, got "
                         f"{capture.mode!r} (use reconstruct() for exhaustive captures)")
    if not (np.isfinite(wavelength_m) and wavelength_m > 0):
        raise ValueError(f"wavelength_m: {wavelength_m!r} must be a positive length in metres")
    sigma = filters.phasor_sigma(wavelength_m, sigma_m, cycles)
    dt = capture.delta_t_m
    if wavelength_m < 2 * dt:
        raise ValueError(f"wavelength_m: {wavelength_m} m is below the Nyquist limit "
                         f"2·delta_t_m = {2 * dt} m")
    if not np.all(np.isfinite(capture.H)):
        raise ValueError("capture.H: contains NaN or inf values")
    wall = planar_wall(capture)
    h = wall.spacing_m
    N = capture.n_spads
    pad = N // 2 if pad is None else int(pad)
    if pad < 0:
        raise ValueError(f"pad: {pad!r} must be >= 0")
    if depths_m is None:
        step = h if depth_step_m is None else float(depth_step_m)
        if not step > 0:
            raise ValueError(f"depth_step_m: {depth_step_m!r} must be positive")
        z0, z1 = depth_range_m
        if not (0 < z0 < z1):
            raise ValueError(f"depth_range_m: {depth_range_m!r} must satisfy 0 < z0 < z1")
        depths = np.arange(z0, z1, step)
    else:
        depths = np.asarray(depths_m, dtype=np.float64).reshape(-1)
        if len(depths) == 0 or np.any(depths <= 0):
            raise ValueError("depths_m: needs positive depths (metres from the wall)")

    # temporal spectra with device delays removed
    H = capture.H[wall.order].astype(np.float64)
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    kappa = device_delays(capture, laser_delta)[wall.order]
    nt = capture.n_bins
    L_t = scipy.fft.next_fast_len(nt + int(np.ceil(6 * sigma / dt)) + 1)
    omega_all = 2 * np.pi * scipy.fft.fftfreq(L_t, d=dt)
    w0 = 2 * np.pi / wavelength_m
    P = (sigma * np.sqrt(2 * np.pi) / dt) * np.exp(-0.5 * sigma ** 2 * (omega_all - w0) ** 2)
    keep = np.nonzero(P > freq_threshold * P.max())[0]
    omega = omega_all[keep]
    t0 = capture.t_start_m + 0.5 * dt
    Hw = scipy.fft.fft(H, L_t, axis=1)[:, keep]                      # (N, F)
    Hw *= np.exp(-1j * omega[None, :] * (t0 - kappa[:, None]))       # e^{-iω(t_n − κ)}
    Hw *= P[keep][None, :]

    # lateral FFT convolution: offsets m − (N − 1 + pad), output o at c[o + N − 1]
    n_out = N + 2 * pad
    M = 2 * (N - 1 + pad) + 1
    L = scipy.fft.next_fast_len(N + M - 1)
    offsets = (np.arange(M) - (N - 1 + pad)) * h
    Fd = scipy.fft.fft(Hw.T, L, axis=1)                               # (F, L)
    b = wall.a_m[0] + (np.arange(n_out) - pad) * h                   # output lateral coords
    confocal = capture.mode == "confocal"
    if not confocal:
        xl = capture.laser_points[0]
    U = np.zeros((n_out, len(depths)), dtype=np.complex128)
    for c0 in range(0, len(depths), depth_chunk):
        z = depths[c0:c0 + depth_chunk]
        r = np.sqrt(offsets[None, :] ** 2 + z[:, None] ** 2)          # (Z, M)
        G = green_2d(omega[:, None, None], r[None, :, :])            # (F, Z, M)
        if confocal:
            G = G * G
        Fk = scipy.fft.fft(G, L, axis=2)
        conv = scipy.fft.ifft(Fd[:, None, :] * Fk, axis=2)[:, :, N - 1:N - 1 + n_out]  # (F,Z,O)
        if not confocal:
            vx = wall.wall_x_m + wall.normal_x * z                   # (Z,)
            rl = np.sqrt((vx[:, None] - xl[0]) ** 2 + (b[None, :] - xl[1]) ** 2)  # (Z, O)
            conv = conv * green_2d(omega[:, None, None], rl[None, :, :])
        U[:, c0:c0 + depth_chunk] = conv.sum(axis=0).T
    img, x_m, y_m = to_image(np.abs(U), b, depths, wall)
    field, _, _ = to_image(U, b, depths, wall)
    params = dict(method="rsd", mode=capture.mode, wavelength_m=float(wavelength_m),
                  sigma_m=float(sigma), cycles=cycles, n_frequencies=int(len(omega)),
                  pad=pad, laser_delta=float(laser_delta), delta_t_m=float(dt),
                  t_start_m=float(capture.t_start_m), first_and_last=bool(capture.first_and_last),
                  depth_min_m=float(depths.min()), depth_max_m=float(depths.max()))
    return Reconstruction(img.astype(np.float32), x_m, y_m, "rsd", "phasor",
                          phase=np.angle(field).astype(np.float32),
                          complex_image=field.astype(np.complex64), params=params)
