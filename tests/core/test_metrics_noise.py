import numpy as np
import pytest
from scipy import signal
from scipy.io import wavfile

from anc_core import metrics, noise


def test_nr_and_emse_physics():
    rng = np.random.default_rng(0)
    d = rng.standard_normal((2, 20_000))
    np.testing.assert_allclose(metrics.nr_db(d, d / 10), 20.0, atol=1e-9)
    eta = 0.01 * rng.standard_normal(d.shape)
    t, v = metrics.emse_db(d / 10 + eta, eta, 2000)
    np.testing.assert_allclose(np.mean(v), -20.0, atol=0.3)
    assert t[1] - t[0] == pytest.approx(0.01)


def test_convergence_time_of_an_exponential():
    t = np.arange(8000) * 0.01
    curve = 1e-3 + np.exp(-t / 2.0)  # steady state -30 dB
    tc = metrics.convergence_time(t, curve, tol_db=3.0, smooth=1)
    # within 3 dB of 1e-3 when exp(-t/2) <= 1e-3: t = 2 ln(1000) = 13.8 s
    assert tc == pytest.approx(2 * np.log(1000), abs=0.05)


@pytest.mark.parametrize('kind', ['white', 'car', 'tonal'])
def test_noise_unit_variance_and_seeded(kind):
    a = noise.make(kind, 8000, 2000, np.random.default_rng(1))
    b = noise.make(kind, 8000, 2000, np.random.default_rng(1))
    assert a.shape == (1, 8000)
    np.testing.assert_allclose(a.var(), 1.0, rtol=1e-9)
    np.testing.assert_array_equal(a, b)


def test_car_noise_is_low_frequency_with_engine_orders():
    x = noise.make('car', 2000 * 20, 2000, np.random.default_rng(2))[0]
    f, pxx = signal.welch(x, fs=2000, nperseg=2048)
    low = pxx[f < 250].sum() / pxx.sum()
    assert low > 0.9
    # the 2nd engine order at 2400 rpm +- 15 %: 68 .. 92 Hz holds a clear peak
    band = (f > 60) & (f < 100)
    assert pxx[band].max() > 10 * np.median(pxx[(f > 250) & (f < 400)])


def test_wav_noise_resampled(tmp_path):
    fs_file = 8000
    t = np.arange(fs_file * 2) / fs_file
    wavfile.write(tmp_path / 'tone.wav', fs_file, (0.5 * np.sin(2 * np.pi * 125 * t))
                  .astype(np.float32))
    x = noise.make(f'wav:{tmp_path / "tone.wav"}', 6000, 2000, np.random.default_rng(0))[0]
    f, pxx = signal.welch(x, fs=2000, nperseg=1000)
    assert f[np.argmax(pxx)] == pytest.approx(125, abs=2)


def test_noise_errors(tmp_path):
    with pytest.raises(noise.NoiseError, match='unknown noise'):
        noise.make('pink', 10, 2000, np.random.default_rng(0))
    with pytest.raises(noise.NoiseError, match='not found'):
        noise.make('wav:/no/such.wav', 10, 2000, np.random.default_rng(0))
    bad = tmp_path / 'bad.wav'
    bad.write_bytes(b'RIFF0000WAVEjunk')
    with pytest.raises(noise.NoiseError, match='not a readable WAV'):
        noise.make(f'wav:{bad}', 10, 2000, np.random.default_rng(0))


def _wav_bytes(rate: int, samples: np.ndarray) -> bytes:
    import io
    buf = io.BytesIO()
    wavfile.write(buf, 8000, samples.astype(np.int16))
    b = bytearray(buf.getvalue())
    b[24:28] = int(rate).to_bytes(4, 'little')  # the header's rate, whatever it claims
    b[28:32] = int(rate * 2).to_bytes(4, 'little')
    return bytes(b)


@pytest.mark.parametrize('rate, n, message', [
    (8000, 0, 'no samples'),  # the 44-byte header alone
    (400_000_000, 1000, 'outside 1 .. 384000'),  # checked before any allocation
    (8000, 14, 'at least 32'),
])
def test_bad_wav_headers_and_lengths(tmp_path, rate, n, message):
    f = tmp_path / 'x.wav'
    f.write_bytes(_wav_bytes(rate, np.ones(n) * 1000))
    with pytest.raises(noise.NoiseError, match=message):
        noise.make(f'wav:{f}', 4000, 2000, np.random.default_rng(0))


def test_short_wav_is_looped_with_a_warning(tmp_path):
    f = tmp_path / 'short.wav'
    f.write_bytes(_wav_bytes(2000, 1000 * np.sin(np.arange(400) / 3.0)))
    with pytest.warns(UserWarning, match='looped 10 times'):
        x = noise.make(f'wav:{f}', 4000, 2000, np.random.default_rng(0))
    np.testing.assert_allclose(x[0, :400], x[0, 400:800])
