"""refnlos.imaging.fft: SciPy's pocketfft called without ``import scipy.fft`` gives what
scipy.fft gives, bit for bit (the same compiled transforms), and a fresh process that filters
does not import scipy.fft."""
import subprocess
import sys

import numpy as np
import pytest
import scipy.fft

from refnlos.imaging import fft as F


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("L", [3456, 3000, 64])
def test_real_transforms_equal_scipy_fft(dtype, L):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((5, 300)).astype(dtype)
    X = scipy.fft.rfft(x, L, axis=-1, workers=-1)
    np.testing.assert_array_equal(F.rfft(x, L, axis=-1, workers=-1), X)
    np.testing.assert_array_equal(F.rfft(x.T, L, axis=0), scipy.fft.rfft(x.T, L, axis=0))
    np.testing.assert_array_equal(F.irfft(X, L, axis=-1, workers=-1),
                                  scipy.fft.irfft(X, L, axis=-1, workers=-1))
    # a length that cuts the spectrum, as scipy.fft does
    np.testing.assert_array_equal(F.irfft(X, L // 2, axis=-1), scipy.fft.irfft(X, L // 2, axis=-1))


def test_fast_lengths_equal_scipy_fft():
    for n in (1, 97, 3393, 4097, 7919, 100_003):
        for real in (True, False):
            assert F.next_fast_len(n, real) == scipy.fft.next_fast_len(n, real=real)


def test_uses_the_extension_and_not_scipy_fft():
    code = ("import sys, numpy as np\n"
            "from refnlos.imaging import filters, fft\n"
            "H = np.random.default_rng(0).random((4, 500))\n"
            "filters.phasor_filter(H, 0.01, single=True)\n"
            "print(fft._extension() is not None, 'scipy.fft' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert out == ["True", "False"], out
