"""Determinism, batch-size independence, progressive rendering and Ctrl-C."""
import numpy as np
import pytest

from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray
from refnlos.transport import render, render_progressive
from refnlos.transport.scene_data import TransportError

SC = Scene(name="line", objects=(Segment((0.0, 0.2), (0.0, -0.2)),), spads=SpadArray(count=8),
           capture=CaptureSettings(bounce_min=3, bounce_max=5, n_bins=3333))


def test_same_seed_same_H():
    a = render(SC, samples=100_000, seed=9, batch_size=25_000)
    b = render(SC, samples=100_000, seed=9, batch_size=25_000)
    # Identical up to the order of float32 atomic additions inside a batch.
    np.testing.assert_allclose(a.H, b.H, rtol=1e-5, atol=1e-9)
    c = render(SC, samples=100_000, seed=10, batch_size=25_000)
    assert not np.allclose(a.H, c.H, rtol=1e-3)
    md = a.metadata
    for key in ("estimator", "seed", "samples", "bounce_min", "bounce_max", "backend",
                "batch_size", "elapsed_s", "scene_name", "paths_per_second", "vertices",
                "version"):
        assert key in md
    assert md["samples"] == a.samples == 100_000 and md["vertices"] > 100_000


def test_batch_size_independence():
    a = render(SC, samples=400_000, seed=1, batch_size=400_000).steady_state()
    b = render(SC, samples=400_000, seed=2, batch_size=50_000).steady_state()
    # Connect estimator, 4e5 paths: per-SPAD std error ~0.3% (measured); allow 5 sigma.
    np.testing.assert_allclose(a, b, rtol=0.02)


def test_progressive_normalisation():
    caps = list(render_progressive(SC, samples=60_000, batch_size=20_000, seed=3))
    assert [c.samples for c in caps] == [20_000, 40_000, 60_000]
    full = render(SC, samples=60_000, batch_size=20_000, seed=3)
    np.testing.assert_allclose(caps[-1].H, full.H, rtol=1e-5, atol=1e-9)
    # The running estimate after one batch already has the right scale.
    np.testing.assert_allclose(caps[0].steady_state(), full.steady_state(), rtol=0.1)


def test_ctrl_c_returns_partial_normalised_capture():
    calls = []

    def cb(info):
        calls.append(info.samples)
        if len(calls) == 2:
            raise KeyboardInterrupt

    part = render(SC, samples=100_000, batch_size=10_000, seed=4, callback=cb)
    assert part.metadata["interrupted"] is True
    assert part.samples == 20_000 == part.metadata["samples"]
    full = render(SC, samples=20_000, batch_size=10_000, seed=4)
    np.testing.assert_allclose(part.H, full.H, rtol=1e-5, atol=1e-9)


def test_bad_input_is_named():
    with pytest.raises(TransportError, match="samples"):
        render(SC, samples=0)
    with pytest.raises(TransportError, match="estimator"):
        render(SC, estimator="magic")
    with pytest.raises(TransportError, match="wall.material"):
        from refnlos.scene.model import Mirror, RelayWall
        render(SC.replace(wall=RelayWall(material=Mirror())), samples=10)
    with pytest.raises(TransportError, match="scene.wall"):
        render(SC.replace(wall=None), samples=10)


def test_general_kernel_equals_specialised():
    """specialise=False compiles every material branch; on a diffuse scene it must trace the
    same paths (same random numbers) and give the same H."""
    a = render(SC, samples=50_000, seed=6, batch_size=50_000)
    b = render(SC, samples=50_000, seed=6, batch_size=50_000, specialise=False)
    np.testing.assert_allclose(a.H, b.H, rtol=1e-4, atol=1e-9)


def test_progress_bar_runs(capsys):
    cap = render(SC, samples=20_000, batch_size=10_000, seed=1, progress=True)
    assert cap.samples == 20_000
    err = capsys.readouterr().err
    assert "2/2 batches" in err and err.endswith("\n")   # the bar counted both batches


def test_text_bar_redraws_at_most_every_tenth_of_a_second_and_always_at_the_end():
    import io

    from refnlos.transport.render import _TextBar

    out = io.StringIO()
    bar = _TextBar(1000, "render x", stream=out)
    for _ in range(1000):          # ~1 ms for all: far below one redraw interval
        bar.update()
    bar.close()
    text = out.getvalue()
    assert text.count("\r") <= 3 and "1000/1000 batches" in text and text.endswith("\n")


def test_progress_bar_in_a_terminal_imports_no_tqdm():
    """Outside a notebook the bar is refnlos's own line: a fresh process imports neither tqdm
    (~48 ms) nor tqdm.auto and the asyncio it pulls in (~40 ms of every `refnlos run`)."""
    import subprocess
    import sys

    code = ("import sys\n"
            "from refnlos.scene.model import Scene, Segment, SpadArray\n"
            "from refnlos.transport import render\n"
            "sc = Scene(name='line', objects=(Segment((0.0, 0.2), (0.0, -0.2)),), "
            "spads=SpadArray(count=4))\n"
            "c = render(sc, samples=2_000, batch_size=1_000, seed=1, progress=True)\n"
            "print(c.samples, 'tqdm.std' in sys.modules, 'tqdm.auto' in sys.modules, "
            "'asyncio' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["2000", "False", "False", "False"], p.stdout
    assert "2/2 batches" in p.stderr


def test_threads_apply_to_that_render_only(monkeypatch):
    """render(threads=1) launches its kernels on one worker thread and leaves Dr.Jit's pool as
    it found it (before, the next render without ``threads`` stayed on one thread: fig6 ran
    2× slower after a threads=1 render in the same process)."""
    import drjit as dr

    from refnlos.transport import tracer

    seen = []
    run = tracer.Kernel.run

    def spy(self, *a, **k):
        seen.append(int(dr.thread_count()))
        return run(self, *a, **k)

    monkeypatch.setattr(tracer.Kernel, "run", spy)
    default = int(dr.thread_count())
    one = 1 if default != 1 else 2
    render(SC, samples=2_000, seed=1, threads=one, batch_size=1_000)
    assert seen == [one, one]
    assert int(dr.thread_count()) == default
    render(SC, samples=1_000, seed=1)
    assert seen[-1] == default
