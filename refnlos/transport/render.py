"""Public entry points of the engine: :func:`render` and :func:`render_progressive`.

Normalisation (REFERENCE §2): every lane of a batch traces one light path of *unit* laser power;
the deposits of all batches are summed in float64 and divided by the number of paths traced per
laser spot, so H estimates ∫_bin L_o(x_s → x_s0, t) dt independently of the sample count and the
batch size. Batch b uses the PCG32 stream (initstate, initseq) = splitmix64-derived from
(seed, b), each lane its own sequence, so a render is reproducible for a given seed, backend and
batch size.
"""
from __future__ import annotations

import math
import time
from types import SimpleNamespace
from typing import Callable, Iterator, Optional

import numpy as np

from ..capture import Capture
from ..options import CaptureMode, Estimator
from ..scene.model import Scene
from ..runtime import backend as _backend
from ..runtime.resources import check_memory
from .scene_data import TransportError, prepare
from .temporal import build_temporal
from .tracer import Kernel

#: Default number of light paths per batch, summed over the laser spots of the batch.
DEFAULT_LANES = 1 << 20
_MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def batch_seed(seed: int, batch: int):
    """(initstate, initseq) of batch ``batch`` of a render with ``seed`` (64-bit integers)."""
    s = _splitmix64((int(seed) & _MASK64) ^ _splitmix64(int(batch) + 1))
    q = _splitmix64(s ^ 0xDA3E39CB94B95BDB)
    return s, q


#: Bytes of per-lane kernel state counted by the memory check (loop state, RNG, ...).
LANE_STATE_BYTES = 256


def check_render_memory(mode: str, n_rows: int, n_spads: int, n_bins: int, n_lanes: int, *,
                        deterministic: bool = False, kernel_float64: bool = False,
                        available: Optional[int] = None) -> int:
    """Check that a render's large allocations fit in the available memory (before any work).

    Counted: the float64 H accumulator, the float32 result, the H of one kernel launch (float32,
    float64 with ``kernel_float64``) and its host copy, the bounce-3 quadrature H (``deterministic``, float64) and the per-lane
    kernel state. Raises :class:`TransportError` naming the sizes and the fix. Returns the total.
    """
    n = int(n_rows) * int(n_spads) * int(n_bins)
    shape = f"{mode} H {n_rows} x {n_spads} x {n_bins}" if mode == "exhaustive" else (
        f"{mode} H {n_spads} x {n_bins}")
    kb = 8 if kernel_float64 else 4
    items = [("H accumulator (float64)", 8 * n), ("H result (float32)", 4 * n),
             (f"kernel H + host copy (float{8 * kb})", 2 * kb * n)]
    if deterministic:
        items.append(("bounce-3 quadrature H (float64)", 8 * n))
    items.append((f"lane state ({n_lanes} lanes)", LANE_STATE_BYTES * int(n_lanes)))
    return check_memory(
        items, what=f"capture ({shape})", available=available, error=TransportError,
        fix="Reduce capture.n_bins, the SPAD count (spads.count) or the laser points "
            "(capture.laser_points), or use a smaller batch_size / fewer lanes.")


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused (directly or through its chain) by a KeyboardInterrupt."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _version() -> str:
    try:
        from .. import __version__
        return __version__
    except Exception:  # pragma: no cover
        return "unknown"


def check_gpu_render_memory(mode: str, n_rows: int, n_spads: int, n_bins: int, n_lanes: int, *,
                            kernel_float64: bool = False,
                            available: Optional[int] = None) -> int:
    """Check that the GPU part of a CUDA render fits in the GPU's free memory (before any work):
    the H of one kernel launch and the per-lane kernel state (the accumulator and the result stay
    on the host, :func:`check_render_memory`). Same rule as every memory check
    (:func:`refnlos.runtime.resources.check_memory` with ``device="cuda"``); no check when the
    free GPU memory is unknown. Raises :class:`TransportError`; returns the GPU bytes."""
    n = int(n_rows) * int(n_spads) * int(n_bins)
    kb = 8 if kernel_float64 else 4
    items = [(f"kernel H (float{8 * kb})", kb * n),
             (f"lane state ({n_lanes} lanes)", LANE_STATE_BYTES * int(n_lanes))]
    return check_memory(
        items, what=f"capture on the GPU ({mode} H {n_rows} x {n_spads} x {n_bins})",
        available=available, error=TransportError, device="cuda",
        fix="Reduce capture.n_bins or the SPAD / laser point count, use a smaller batch_size / "
            "fewer lanes, or render with backend='llvm'.")


class _Run:
    """Validated parameters and the compiled kernel of one render."""

    def __init__(self, scene: Scene, samples, seed, estimator, mode, backend, batch_size,
                 threads, specialise=True, bvh=None, tally=False, lanes=None, first_batch=0,
                 extruded=False, available_memory=None, occluder_lists=True,
                 wavelength_nm=None, reproducible=False, emitter_profile=None,
                 sensor_profile=None, scattering_delays=None, cells=True):
        if not isinstance(scene, Scene):
            raise TypeError(f"render: scene must be a refnlos Scene, got {type(scene).__name__}")
        cap = scene.capture
        self.scene = scene
        self.mode = CaptureMode.canonical(mode or cap.mode, error=TransportError)
        self.estimator = Estimator.canonical(estimator or cap.estimator, error=TransportError)
        self.samples = int(cap.samples if samples is None else samples)
        if self.samples < 1:
            raise TransportError(f"samples: {self.samples} must be >= 1 light paths per spot")
        self.seed = int(cap.seed if seed is None else seed)
        if not (cap.delta_t_m > 0 and math.isfinite(cap.delta_t_m)):
            raise TransportError(f"capture.delta_t_m: {cap.delta_t_m} must be positive")
        if cap.n_bins < 1:
            raise TransportError(f"capture.n_bins: {cap.n_bins} must be >= 1")
        if cap.bounce_min < 1 or cap.bounce_max < cap.bounce_min:
            raise TransportError(
                f"capture.bounce_min/bounce_max: [{cap.bounce_min}, {cap.bounce_max}] must satisfy "
                "1 <= bounce_min <= bounce_max")
        # Every estimator needs r: connect and deterministic use the vicinity rule for wall hits
        # after a specular vertex.
        if not cap.capture_radius_m > 0:
            raise TransportError(
                f"capture.capture_radius_m: {cap.capture_radius_m} must be > 0")
        self.backend = _backend.resolve_backend(backend)
        self.T = _backend.types(self.backend)
        _backend.set_threads(threads)
        self.threads = threads
        self.sd = prepare(scene, self.mode, bvh=bvh)
        n_spots = len(self.sd.laser_spots)
        n_rows = n_spots if self.mode == "exhaustive" else 1
        self.first_batch = int(first_batch)
        if self.first_batch < 0:
            raise TransportError(f"first_batch: {first_batch} must be >= 0 (the index of the "
                                 "first batch to trace)")
        self.extruded = bool(extruded)
        self.reproducible = bool(reproducible)
        if self.extruded and self.estimator == "deterministic":
            raise TransportError(
                "estimator: 'deterministic' has no extruded (3D line-source) mode; use "
                "estimator='connect' with extruded=True")
        n_lanes = int(lanes) if lanes else (1 << 20 if self.backend == "cuda" else 1 << 17)
        check_render_memory(self.mode, n_rows, len(self.sd.spads), cap.n_bins, n_lanes,
                            deterministic=self.estimator == "deterministic",
                            kernel_float64=bool(reproducible), available=available_memory)
        if batch_size is None:
            batch_size = max(1, min(self.samples, DEFAULT_LANES // n_spots))
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise TransportError(f"batch_size: {batch_size} must be >= 1 paths per spot")
        self.n_spots = n_spots
        if self.backend == "cuda":  # the GPU's share, against the GPU's free memory
            check_gpu_render_memory(self.mode, n_rows, len(self.sd.spads), cap.n_bins, n_lanes,
                                    kernel_float64=bool(reproducible))
        self.temporal = build_temporal(
            scene, emitter_profile=emitter_profile, sensor_profile=sensor_profile,
            scattering_delays=scattering_delays, bounce_max=cap.bounce_max)
        if self.temporal is not None and self.estimator == "deterministic":
            raise TransportError(
                "estimator: 'deterministic' (bounce-3 quadrature) cannot sample the temporal "
                "profiles (emitter_profile / sensor_profile / scattering_delays); use "
                "estimator='connect'")
        det = self.estimator == "deterministic" and cap.bounce_min <= 3 <= cap.bounce_max
        self.kernel = Kernel(
            self.T, self.sd, mode=self.mode,
            estimator="connect" if self.estimator == "deterministic" else self.estimator,
            skip_bounce=3 if det else 0,
            bounce_min=cap.bounce_min, bounce_max=cap.bounce_max, delta_t_m=cap.delta_t_m,
            t_start_m=cap.t_start_m, n_bins=cap.n_bins, first_and_last=cap.first_and_last,
            capture_radius_m=cap.capture_radius_m, specialise=specialise, tally=tally,
            lanes=lanes, extruded=self.extruded, occluder_lists=occluder_lists,
            wavelength_nm=wavelength_nm, accumulate64=bool(reproducible),
            temporal=self.temporal, cells=cells)
        self.flux = None
        self.backhits = 0
        self.n_batches = -(-self.samples // self.batch_size)
        self.H_det = None
        if det:
            from .deterministic import third_bounce_quadrature
            self.H_det = third_bounce_quadrature(self.kernel)

    def batches(self):
        """Yield (batch index, paths per spot in it, H sum of the batch, vertices)."""
        for i in range(self.n_batches):
            b = self.first_batch + i
            n = min(self.batch_size, self.samples - i * self.batch_size)
            s, q = batch_seed(self.seed, b)
            try:
                H, nv = self.kernel.run(n, s, q)
            except RuntimeError as e:
                # Ctrl-C while Dr.Jit traces the loop body arrives wrapped in a RuntimeError
                # ("dr.while_loop(): encountered an exception"): hand it on as what it is.
                if _interrupted(e):
                    raise KeyboardInterrupt from None
                raise
            self.backhits += self.kernel.last_backhits
            if self.kernel.last_flux is not None:
                self.flux = self.kernel.last_flux if self.flux is None else (
                    self.flux + self.kernel.last_flux)
            yield b, n, H, nv

    def capture(self, H_sum, paths, vertices, elapsed, interrupted=False,
                batches_done=0) -> Capture:
        sd, cap = self.sd, self.scene.capture
        if self.H_det is not None:
            H = (H_sum / max(paths, 1) + self.H_det).astype(np.float32)
        else:
            # Divide in float64, round once to float32, without a float64 temporary.
            H = np.empty(H_sum.shape, np.float32)
            np.divide(H_sum, float(max(paths, 1)), out=H, casting="unsafe")
        if self.mode != "exhaustive":
            H = H[0]
        n_l = len(sd.laser_spots)
        meta = dict(
            estimator=self.estimator, seed=self.seed, samples=int(paths),
            bounce_min=cap.bounce_min, bounce_max=cap.bounce_max, backend=self.backend,
            batch_size=self.batch_size, elapsed_s=float(elapsed), scene_name=self.scene.name,
            paths_per_second=float(paths * n_l / elapsed) if elapsed > 0 else float("nan"),
            vertices=int(vertices), version=_version(), mode=self.mode,
            capture_radius_m=cap.capture_radius_m, interrupted=bool(interrupted),
            threads=self.threads, bvh=sd.bvh is not None, first_batch=self.first_batch,
            reproducible=self.reproducible, lanes=self.kernel.lanes,
            batches_done=int(batches_done), extruded=self.extruded,
        )
        if self.temporal is not None:
            meta.update(self.temporal.metadata)   # reprs of the given profiles
        if self.flux is not None:
            # Diagnostic: flux arriving at vertex k (index k), per path and laser spot.
            meta["flux_per_bounce"] = (self.flux / max(paths * n_l, 1)).tolist()
            meta["inside_hits"] = int(self.backhits)
        return Capture(
            H=H, mode=self.mode, spad_points=sd.spads,
            spad_normals=sd.spad_normals, laser_points=sd.laser_spots,
            laser_normals=np.tile(sd.wall_n, (n_l, 1)), laser_origin=sd.laser_origin,
            sensor_origin=sd.sensor_origin, delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m,
            first_and_last=cap.first_and_last, samples=int(paths), metadata=meta)


def render_progressive(scene: Scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
                       estimator: Optional[str] = None, mode: Optional[str] = None,
                       backend: Optional[str] = None, batch_size: Optional[int] = None,
                       threads: Optional[int] = None, progress: bool = False,
                       callback: Optional[Callable] = None, first_batch: int = 0,
                       extruded: bool = False, reproducible: bool = False,
                       emitter_profile=None, sensor_profile=None, scattering_delays=None,
                       **internal) -> Iterator[Capture]:
    """Render batch by batch, yielding the running estimate after each batch.

    Each yielded :class:`~refnlos.capture.Capture` is normalised by the paths traced so far
    (``.samples``). Parameters are those of :func:`render`.
    """
    run = _Run(scene, samples, seed, estimator, mode, backend, batch_size, threads,
               first_batch=first_batch, extruded=extruded, reproducible=reproducible,
               emitter_profile=emitter_profile, sensor_profile=sensor_profile,
               scattering_delays=scattering_delays, **internal)
    for acc in _accumulate(run, progress, callback):
        yield run.capture(acc.H_sum, acc.paths, acc.vertices, acc.elapsed,
                          batches_done=acc.done)


def _accumulate(run, progress, callback):
    """Run the batches of ``run``, yielding the running sums after each one (one namespace,
    updated in place: H_sum, paths, vertices, done, elapsed). Shared by :func:`render` and
    :func:`render_progressive`; a KeyboardInterrupt propagates to the caller."""
    acc = SimpleNamespace(
        H_sum=np.zeros((run.kernel.n_rows, len(run.sd.spads), run.kernel.n_bins)),
        paths=0, vertices=0, done=0, elapsed=0.0)
    t0 = time.perf_counter()
    bar = _bar(progress, run)
    try:
        for b, n, H, nv in run.batches():
            acc.H_sum += H
            del H
            acc.paths += n
            acc.vertices += nv
            acc.done += 1
            if bar is not None:
                bar.update(1)
            acc.elapsed = time.perf_counter() - t0
            if callback is not None:
                callback(_info(run, b, acc.paths, acc.vertices, acc.elapsed))
            yield acc
    finally:
        if bar is not None:
            bar.close()


def _bar(progress, run):
    if not progress:
        return None
    from tqdm.auto import tqdm
    return tqdm(total=run.n_batches, unit="batch",
                desc=f"render {run.scene.name} ({run.estimator}, {run.mode})")


def _info(run, b, paths, vertices, elapsed):
    return SimpleNamespace(batch=b, n_batches=run.n_batches, samples=paths, vertices=vertices,
                           elapsed_s=elapsed, total_samples=run.samples)


def render(scene: Scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
           estimator: Optional[str] = None, mode: Optional[str] = None,
           backend: Optional[str] = None, batch_size: Optional[int] = None,
           threads: Optional[int] = None, progress: bool = False,
           callback: Optional[Callable] = None, first_batch: int = 0, extruded: bool = False,
           reproducible: bool = False, emitter_profile=None, sensor_profile=None,
           scattering_delays=None, **internal) -> Capture:
    """Simulate the transient NLOS capture H of ``scene``.

    Parameters
    ----------
    scene : Scene
        An NLOS scene (with a relay wall). Capture settings come from ``scene.capture``; the
        keyword arguments below override them.
    samples : int, optional
        Light paths per laser spot (default ``scene.capture.samples``).
    seed : int, optional
        Random seed (default ``scene.capture.seed``).
    estimator : {"connect", "vicinity", "deterministic"}, optional
        ``connect``: unbiased deterministic connection of every hidden vertex to every SPAD;
        ``vicinity``: Flatland's capture disc of radius ``capture_radius_m`` (biased by O(r));
        ``deterministic``: bounce 3 by quadrature over the hidden segments
        (:mod:`refnlos.transport.deterministic`) plus ``connect`` for bounces >= 4.
    mode : {"single", "confocal", "exhaustive"}, optional
    backend : {"llvm", "cuda"}, optional
    batch_size : int, optional
        Paths per laser spot in one kernel launch (default: about 2^20 lanes per launch).
    threads : int, optional
        CPU worker threads of the LLVM backend.
    progress : bool
        Show a tqdm progress bar over the batches.
    callback : callable, optional
        Called after every batch with a namespace (batch, n_batches, samples, vertices,
        elapsed_s, total_samples). Raising ``KeyboardInterrupt`` in it stops the render like
        Ctrl-C.
    first_batch : int
        Index of the first batch to trace (default 0). Batch b always uses the random stream
        ``batch_seed(seed, b)``, so a render of ``samples`` paths from ``first_batch = k``
        traces exactly batches k, k+1, ... of an uninterrupted run with the same
        ``batch_size`` (what :mod:`refnlos.checkpointing` uses to resume).
        ``metadata["first_batch"]`` and ``metadata["batches_done"]`` record them.
    extruded : bool
        Transient of the z-invariant 3D scene lit by a line source (REFERENCE §7): every path
        segment of in-plane length r gets the 3D OPL r · sec φ, φ ~ (2/π) cos² φ independently
        per segment, i.e. τ ~ p_r(τ) = 4r³ / (π τ³ √(τ² − r²)) (mean 4r/π;
        :mod:`refnlos.transport.extrusion`). A specular chain (mirror / dielectric vertices
        between two non-delta vertices) shares one φ over its unfolded length (in-plane OPL,
        n·d inside media); each connection segment y → x_s draws its own φ. The device legs
        |x0 − x1| and |x_s − x_s0| keep their in-plane length (the 3D source is a strip at the
        laser spot, the sensor focuses on x_s at z = 0). Weights are unchanged, so the steady
        state equals the flatland one. Exact for Lambertian surfaces and mirrors; for
        dielectrics and rough materials it is the flatland BSDF with a 3D delay (an
        approximation of the true 3D scene). Not available with ``estimator="deterministic"``.
    reproducible : bool
        Accumulate H in float64 inside each kernel launch (default: float32 atomic adds). The
        float32 result is then bitwise identical between runs with the same seed, batch_size
        and backend, whatever the thread count (measured: 0 differing bins, vs. ~25 % of the
        non-zero bins with float32 atomics and 2 threads), at up to ~2x the kernel time on
        cheap scenes. See ``docs/reproducibility.md`` for exactly what changes the result.
    emitter_profile : TimeProfile, optional
        The laser's time profile L_e(Δt0) (:mod:`refnlos.transport.temporal`:
        ``DeltaProfile(delay_m=0)``, ``GaussianProfile(fwhm_m, mean_m=0)``,
        ``ExponentialDelay(lifetime_m)``, ``GateResponse(t_open_m, t_close_m)``,
        ``TabulatedProfile(times_m, weights)``; OPL metres). One delay per light path is
        sampled at emission and added to its time. Default: a delta pulse at t = 0.
    sensor_profile : TimeProfile, optional
        The sensor's temporal importance W_e as an impulse response (jitter, IRF, a box
        ``GateResponse``): one delay per deposit (connect: per connection, vicinity: per
        deposit). Default: an ideal sensor.
    scattering_delays : mapping, optional
        ``{material: TimeProfile}``: a delay is sampled at every scattering event on a segment
        whose material equals (dataclass equality) the key, e.g.
        ``{Diffuse(0.8): ExponentialDelay(lifetime_m=0.05)}`` for a fluorescent-like surface.
        The relay wall's material counts too (its vertices x1, x_s and, in connect mode, the
        x_s of every connection) when it is equal to a key. A key that is no material of the
        scene is an error.

        The profiles are normalised delay densities, so they only move energy in time: with
        emitter and sensor profiles, H = H_δ ⊗ L_e ⊗ W_e (H_δ: the delta-pulse result), and a
        path with j delayed scattering events is convolved j times. They are sampled inside
        the path integral (not convolved afterwards): each draws from a separate random
        stream, so the spatial paths equal those of the render without profiles (same seed).
        Energy moved past the time window is lost as for any late path. Their code is compiled
        only when given; ``metadata`` records their ``repr`` (``emitter_profile``,
        ``sensor_profile``, ``scattering_delays``). Not available with
        ``estimator="deterministic"``.

    wavelength_nm : float, optional (keyword)
        Dielectrics with Sellmeier coefficients (REFERENCE §3) are dispersive: each path gets a
        wavelength λ uniform in [380, 780] nm (a white source) and n(λ) = √(n²(λ)) (Tantalum's
        function returns n²). ``wavelength_nm`` fixes λ. The OPL inside uses this (phase)
        index n(λ)·d, not the group index.
    bvh, cells : optional (keyword; comparisons and tests)
        ``bvh``: None (automatic: brute force up to 24 segments, else a median-split BVH),
        False, ``"median"`` or ``"sah"``. ``cells=False``: the path loop's rays traverse the
        BVH instead of the direction cells (:mod:`refnlos.transport.direction_cells`); both
        give the same closest hits.

    Returns
    -------
    Capture
        H[s, t] (single, confocal) or H[l, s, t] (exhaustive), normalised per traced path. On
        Ctrl-C the partial, correctly normalised result of the finished batches is returned with
        ``metadata["interrupted"] = True``.

    Notes
    -----
    Memory is checked before anything is allocated (:func:`check_render_memory`, against
    ``MemAvailable``). Reproducibility: see ``docs/reproducibility.md``.
    """
    run = _Run(scene, samples, seed, estimator, mode, backend, batch_size, threads,
               first_batch=first_batch, extruded=extruded, reproducible=reproducible,
               emitter_profile=emitter_profile, sensor_profile=sensor_profile,
               scattering_delays=scattering_delays, **internal)
    acc = SimpleNamespace(H_sum=np.zeros((run.kernel.n_rows, len(run.sd.spads),
                                          run.kernel.n_bins)),
                          paths=0, vertices=0, done=0, elapsed=0.0)
    interrupted = False
    t0 = time.perf_counter()
    try:
        for acc in _accumulate(run, progress, callback):
            pass
    except KeyboardInterrupt:
        interrupted = True
    return run.capture(acc.H_sum, acc.paths, acc.vertices, time.perf_counter() - t0,
                       interrupted, batches_done=acc.done)
