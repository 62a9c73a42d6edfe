"""refnlos.runtime: the CUDA backend needs no CPU LLVM, GPU renders and reconstructions check
GPU memory, and every memory check follows one rule.

There is no GPU here: the Dr.Jit module and ``nvidia-smi`` are replaced by fakes, so these tests
check the decisions (what is required, what is compared with what, which error), not a device.
Run time: about 3 s.
"""
from __future__ import annotations

import types as pytypes

import numpy as np
import pytest

from refnlos.capture import Capture
from refnlos.runtime import backend as B
from refnlos.runtime import resources as R


@pytest.fixture
def no_llvm(monkeypatch):
    """A machine without any libLLVM >= 17 (and no DRJIT_LIBLLVM_PATH)."""
    monkeypatch.setattr(B, "find_libllvm", lambda min_major=B.MIN_LLVM_MAJOR: None)
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)


@pytest.fixture
def fake_drjit(monkeypatch):
    """A fresh (not yet imported) Dr.Jit that has only a CUDA backend."""
    class JitBackend:
        CUDA, LLVM = "cuda", "llvm"

    fake = pytypes.SimpleNamespace(JitBackend=JitBackend, has_backend=lambda b: b == "cuda",
                                   flushed=0)

    def flush():
        fake.flushed += 1

    fake.flush_malloc_cache = flush
    monkeypatch.setattr(B, "_dr", None)
    monkeypatch.setattr(B, "_TYPES", {})
    monkeypatch.setitem(__import__("sys").modules, "drjit", fake)
    return fake


def test_cuda_needs_no_cpu_llvm(no_llvm):
    assert B.configure("cuda") is None
    with pytest.raises(B.BackendError, match="libllvm19"):
        B.configure("llvm")


def test_drjit_starts_for_cuda_without_llvm(no_llvm, fake_drjit):
    assert B.drjit("cuda") is fake_drjit


def test_llvm_backend_still_requires_llvm(no_llvm, fake_drjit):
    with pytest.raises(B.BackendError, match="LLVM >= 17"):
        B.drjit("llvm")
    B.drjit("cuda")                               # started for CUDA ...
    with pytest.raises(B.BackendError, match="LLVM >= 17"):
        B.types("llvm")                           # ... the CPU backend is still refused clearly


def test_cuda_without_device_is_a_clear_error(no_llvm, fake_drjit):
    fake_drjit.has_backend = lambda b: False
    with pytest.raises(B.BackendError, match="no CUDA device"):
        B.types("cuda")


SMI = "0, 1024, 81559\n1, 300, 81559\n"


def test_parse_nvidia_smi(monkeypatch):
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert B.parse_nvidia_smi(SMI) == (1024 << 20, 81559 << 20)
    assert B.parse_nvidia_smi(SMI, device=1) == (300 << 20, 81559 << 20)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "1,0")   # Dr.Jit's device 0 is GPU 1
    assert B.parse_nvidia_smi(SMI) == (300 << 20, 81559 << 20)
    assert B.parse_nvidia_smi(SMI, device=7) is None
    assert B.parse_nvidia_smi("[N/A], [N/A], 81559") is None
    assert B.parse_nvidia_smi("") is None


def test_gpu_memory_releases_drjits_cache_first(monkeypatch, fake_drjit, no_llvm):
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    monkeypatch.setattr(B, "_run_nvidia_smi", lambda: SMI)
    assert B.gpu_memory() == (1024 << 20, 81559 << 20)
    B.drjit("cuda")
    B.gpu_memory()
    assert fake_drjit.flushed == 1
    monkeypatch.setattr(B, "_run_nvidia_smi", lambda: None)   # no nvidia-smi: unknown
    assert B.gpu_memory() is None
    assert R.available_device_memory_bytes("cuda") is None


@pytest.fixture
def gpu_free(monkeypatch):
    """Report ``n`` MiB free on GPU 0."""
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)

    def set_free(mib):
        monkeypatch.setattr(B, "_run_nvidia_smi", lambda: f"0, {mib}, 81559\n")

    return set_free


def test_one_rule_for_host_and_gpu(gpu_free):
    """Planned bytes above DEFAULT_FRACTION of the free memory are refused, on either device."""
    need = 100 << 20
    items = [("a", need // 2), ("b", need // 2)]
    f = R.DEFAULT_FRACTION
    for mib, ok in ((int(100 / f) + 1, True), (int(100 / f) - 1, False)):
        gpu_free(mib)
        avail = mib << 20
        for kw in (dict(device="cuda"), dict(available=avail)):   # GPU via the fake; host
            if ok:
                assert R.check_memory(items, **kw) == need
            else:
                with pytest.raises(R.InsufficientMemoryError) as e:
                    R.check_memory(items, **kw)
                assert ("GPU memory" in str(e.value)) == ("device" in kw)


def test_render_checks_gpu_memory_before_any_work(monkeypatch, gpu_free):
    """A CUDA render whose kernel H does not fit the GPU is refused at once (the device is
    faked by the LLVM types; the check runs before any kernel)."""
    import refnlos
    from refnlos.scene import builtin_scene
    import importlib

    render_mod = importlib.import_module("refnlos.transport.render")  # the module, not render()
    from refnlos.transport.render import check_gpu_render_memory
    from refnlos.transport.scene_data import TransportError

    n = 64 * 3333
    assert check_gpu_render_memory("single", 1, 64, 3333, 1 << 20, available=1 << 40) == \
        4 * n + render_mod.LANE_STATE_BYTES * (1 << 20)
    with pytest.raises(TransportError, match="GPU memory"):
        check_gpu_render_memory("single", 1, 64, 3333, 1 << 20, available=1 << 20)

    real = B.types
    monkeypatch.setattr(B, "types", lambda backend=None: real("llvm"))
    gpu_free(64)                      # 64 MiB free: 1<<20 lanes of state alone need 256 MiB
    with pytest.raises(TransportError, match="capture on the GPU.*GPU memory"):
        refnlos.render(builtin_scene("Line"), samples=10, backend="cuda")
    gpu_free(80000)                   # plenty: the check passes (then the LLVM stand-in runs)
    cap = refnlos.render(builtin_scene("Line"), samples=10, backend="cuda", batch_size=10,
                         lanes=1024)
    assert cap.H.shape == (64, 3333)


def _capture(n_spads=8, n_bins=400):
    s = np.stack([np.full(n_spads, 1.2), np.linspace(-0.5, 0.5, n_spads)], 1)
    return Capture(H=np.ones((n_spads, n_bins), np.float32), mode="single", spad_points=s,
                   spad_normals=np.tile([-1.0, 0.0], (n_spads, 1)),
                   laser_points=np.array([[1.2, 0.0]]), laser_normals=np.array([[-1.0, 0.0]]),
                   laser_origin=(0.0, -0.6), sensor_origin=(0.0, -0.6), delta_t_m=0.003)


def test_reconstruct_checks_gpu_memory(gpu_free):
    import refnlos
    from refnlos.imaging import ReconstructionMemoryError, check_memory
    from refnlos.imaging import pipeline as P

    cap = _capture()
    gpu_need = P.GPU_BYTES_PER_VOXEL * 1000 * 1000 + P.GPU_BYTES_PER_H_ENTRY * cap.H.size
    host = check_memory((1000, 1000), 1, cap, available_gpu=int(gpu_need / 0.79))
    assert host == P.BYTES_PER_VOXEL * 1000 * 1000 + P.BYTES_PER_H_ENTRY * cap.H.size
    with pytest.raises(ReconstructionMemoryError, match="on the GPU.*GPU memory"):
        check_memory((1000, 1000), 1, cap, available_gpu=int(gpu_need / 0.81))
    gpu_free(1)                       # 1 MiB free: refused before any kernel (no CUDA here)
    with pytest.raises(ValueError, match="on the GPU"):
        refnlos.reconstruct(cap, resolution=(1000, 1000), backend="cuda", filter="none")


def test_imaging_and_transport_share_the_rule():
    """The imaging check is the shared rule: the same verdict at the same share of memory."""
    from refnlos.imaging import check_memory

    cap = _capture()
    need = check_memory((200, 100), 3, cap, available=1 << 50)
    f = R.DEFAULT_FRACTION
    check_memory((200, 100), 3, cap, available=int(need / f) + 1)
    with pytest.raises(R.InsufficientMemoryError):
        check_memory((200, 100), 3, cap, available=int(need / f) - 1)
    with pytest.raises(R.InsufficientMemoryError):
        R.check_memory([("x", need)], available=int(need / f) - 1)


def test_former_module_paths_are_the_runtime_modules():
    """Code written against refnlos.transport.backend / .resources keeps working, on the same
    module objects (so monkeypatching either path patches both)."""
    import refnlos.transport.backend as old_b
    import refnlos.transport.resources as old_r

    assert old_b is B and old_r is R


def test_recent_memory_reading_is_reused_only_for_small_plans(monkeypatch):
    """check_memory reads the limits again unless a reading of less than RECENT_S ago exists
    and the plan needs at most RECENT_SHARE of it."""
    calls = []

    def reading(device="host"):
        calls.append(device)
        return 16 << 30

    now = [1000.0]
    monkeypatch.setattr(R, "available_device_memory_bytes", reading)
    monkeypatch.setattr(R.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(R, "_recent", {})
    small, large = [("a", 1 << 30)], [("a", (1 << 30) + 1)]   # 16 GiB / 16 = 1 GiB
    R.check_memory(small)
    R.check_memory(small)
    assert len(calls) == 1                          # reused
    R.check_memory(large)
    assert len(calls) == 2                          # above the share: read again
    now[0] += R.RECENT_S
    R.check_memory(small)
    assert len(calls) == 3                          # too old: read again
    R.check_memory(small, device="cuda")
    assert calls[-1] == "cuda"                      # per device
    with pytest.raises(R.InsufficientMemoryError):
        R.check_memory([("a", 15 << 30)])           # a fresh reading refuses what cannot fit


def _count_to(n):
    from refnlos.runtime.backend import drjit

    dr = drjit()
    i = dr.llvm.UInt32(0)
    total = dr.llvm.UInt32(0)
    while i < n:
        total += i
        i += 1
    return total


def test_syntax_cache_reuses_the_rewritten_code(tmp_path, monkeypatch):
    """runtime.backend.syntax stores drjit.syntax's rewritten code object on disk: a second
    decoration reads it (no rewrite) and the function computes what drjit.syntax's does
    (Σ_{i<n} i = n(n−1)/2 as a symbolic Dr.Jit loop); an edited function gets its own file;
    with the cache off it still works."""
    import drjit

    from refnlos.runtime import backend

    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", str(tmp_path))
    calls = []
    real = drjit.syntax
    monkeypatch.setattr(drjit, "syntax", lambda f: calls.append(f) or real(f))
    f1 = backend.syntax(_count_to)
    f2 = backend.syntax(_count_to)
    assert len(calls) == 1                                  # the second one read the file
    files = list((tmp_path / "syntax").glob("_count_to-*.marshal"))
    assert len(files) == 1
    n = backend.drjit().llvm.UInt32([0, 1, 10, 1000])
    expect = [0, 0, 45, 499500]
    assert list(f1(n)) == expect and list(f2(n)) == expect
    import importlib.util

    src = tmp_path / "edited_kernel.py"
    src.write_text("def _count_to(n):\n    return n + 1\n", encoding="utf-8")
    spec = importlib.util.spec_from_file_location("edited_kernel", src)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    backend.syntax(mod._count_to)
    assert len(calls) == 2 and len(list((tmp_path / "syntax").glob("*.marshal"))) == 2
    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", "off")
    assert list(backend.syntax(_count_to)(n)) == expect and len(calls) == 3
