"""MODWT / MODWPT invariants, pywt's SWT as a reference, and the multiscale-product edges."""

import numpy as np
import pytest
import pywt
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline import wavelets

WAVELETS = ["db1", "db4", "sym8"]


def _random(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(n)


# --------------------------------------------------------------------------
# Perfect reconstruction and energy
# --------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(min_value=2, max_value=300),
    level=st.integers(min_value=1, max_value=5),
    wavelet=st.sampled_from(WAVELETS),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_modwt_reconstructs_and_conserves_energy(n, level, wavelet, seed):
    x = _random(n, seed)
    c = wavelets.modwt(x, wavelet, level)
    assert c.shape == (level + 1, n)
    np.testing.assert_allclose(wavelets.imodwt(c, wavelet), x, atol=1e-10)
    assert np.sum(c**2) == pytest.approx(np.sum(x**2), rel=1e-10)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(min_value=2, max_value=300),
    level=st.integers(min_value=1, max_value=5),
    wavelet=st.sampled_from(WAVELETS),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_modwpt_reconstructs_and_conserves_energy(n, level, wavelet, seed):
    x = _random(n, seed)
    w = wavelets.modwpt(x, wavelet, level)
    assert w.shape == (2**level, n)
    np.testing.assert_allclose(wavelets.imodwpt(w, wavelet), x, atol=1e-10)
    assert np.sum(w**2) == pytest.approx(np.sum(x**2), rel=1e-10)


@pytest.mark.parametrize("n", [1001, 30_001])
def test_long_odd_records_reconstruct(n):
    x = _random(n, 3)
    np.testing.assert_allclose(wavelets.imodwpt(wavelets.modwpt(x, "db4", 4), "db4"), x, atol=1e-9)
    np.testing.assert_allclose(wavelets.imodwt(wavelets.modwt(x, "db4", 5), "db4"), x, atol=1e-9)


def test_inputs_are_not_mutated():
    x = _random(257)
    before = x.copy()
    c = wavelets.modwpt(x, "db4", 3)
    c_before = c.copy()
    wavelets.modwpt(x, "db4", 3)
    wavelets.imodwpt(c, "db4")
    wavelets.modwt(x, "db4", 3)
    np.testing.assert_array_equal(x, before)
    np.testing.assert_array_equal(c, c_before)


# --------------------------------------------------------------------------
# Structure: ordering, relation to the MODWT, shift invariance, pywt reference
# --------------------------------------------------------------------------


@pytest.mark.parametrize("level", [2, 3, 4])
def test_sinusoid_lands_in_the_node_of_its_frequency_band(level):
    """Nodes come in frequency order: a tone at a band centre puts most energy in that node."""
    n = 2 ** (level + 2) * 32
    t = np.arange(n)
    for node in range(2**level):
        f = (node + 0.5) / 2 ** (level + 1)  # cycles per sample, centre of band ``node``
        x = np.cos(2 * np.pi * f * t + 0.3)
        energy = np.sum(wavelets.modwpt(x, "sym8", level) ** 2, axis=1)
        assert int(np.argmax(energy)) == node
        assert energy[node] > 0.6 * energy.sum()  # mid-band nodes leak most (sym8: 0.65)


def test_packet_nodes_extend_the_modwt():
    """Node 0 of level J is V_J and node 1 is W_J of the MODWT (same filters on one path)."""
    x = _random(500, 7)
    for level in (1, 3, 5):
        w = wavelets.modwpt(x, "db4", level)
        c = wavelets.modwt(x, "db4", level)
        np.testing.assert_allclose(w[0], c[-1], atol=1e-12)
        np.testing.assert_allclose(w[1], c[level - 1], atol=1e-12)


def test_single_node_matches_the_full_tree():
    x = _random(333, 11)
    w = wavelets.modwpt(x, "db2", 3)
    for node in range(8):
        np.testing.assert_allclose(wavelets.modwpt_node(x, "db2", 3, node), w[node], atol=1e-12)


def test_transforms_are_shift_invariant():
    x = _random(200, 5)
    for transform in (wavelets.modwt, wavelets.modwpt):
        np.testing.assert_allclose(
            transform(np.roll(x, 37), "db4", 3),
            np.roll(transform(x, "db4", 3), 37, axis=1),
            atol=1e-12,
        )


@pytest.mark.parametrize("wavelet", ["db1", "db2", "db4", "sym5"])
def test_modwt_matches_pywt_swt(wavelet):
    """pywt's SWT is the time-reversed (correlation) form of the MODWT, shifted by
    (L/2 - 1)(2^j - 1) samples; without ``norm=True`` it is 2^(j/2) times larger."""
    level, n = 4, 256
    x = _random(n, 1)
    length = pywt.Wavelet(wavelet).dec_len
    mirrored = wavelets.modwt(x[::-1], wavelet, level)[:, ::-1]
    normed = pywt.swt(x, wavelet, level, norm=True, trim_approx=True)  # [A_J, D_J, ..., D_1]
    plain = pywt.swt(x, wavelet, level, trim_approx=True)
    for j in range(1, level + 1):
        expected = np.roll(mirrored[j - 1], (length // 2 - 1) * (2**j - 1))
        np.testing.assert_allclose(normed[-j], expected, atol=1e-12)
        np.testing.assert_allclose(plain[-j], 2 ** (j / 2) * expected, atol=1e-11)
    shift = (length // 2 - 1) * (2**level - 1)
    np.testing.assert_allclose(normed[0], np.roll(mirrored[-1], shift), atol=1e-12)


def test_bands_in_hz():
    bands = wavelets.modwpt_bands_hz(4, 200.0)
    assert bands.shape == (16, 2)
    np.testing.assert_allclose(bands[0], [0.0, 6.25])
    np.testing.assert_allclose(bands[-1], [93.75, 100.0])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: wavelets.modwt(np.ones(10), "bior2.2", 2), "not orthogonal"),
        (lambda: wavelets.modwt(np.ones(10), "nonsense", 2), "Unknown wavelet"),
        (lambda: wavelets.modwpt(np.ones(10), "db4", 0), "level"),
        (lambda: wavelets.modwpt(np.array([1.0, np.nan, 2.0]), "db4", 1), "finite"),
        (lambda: wavelets.imodwpt(np.ones((3, 10)), "db4"), "2\\*\\*level"),
        (lambda: wavelets.modwpt_node(np.ones(10), "db4", 2, 4), "node"),
        (lambda: wavelets.wavelet_edges(np.ones(10), 0.0), "fs"),
        (lambda: wavelets.wavelet_edges(np.ones(10), 100.0, threshold=1.5), "threshold"),
    ],
)
def test_bad_arguments_raise_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --------------------------------------------------------------------------
# Edge detector (seed Eq. 3-21)
# --------------------------------------------------------------------------

FS = 200.0


def _piecewise_constant(n: int, jumps: list[int], levels: list[float]) -> np.ndarray:
    x = np.full(n, levels[0])
    for k, value in zip(jumps, levels[1:], strict=True):
        x[k:] = value
    return x


@pytest.mark.parametrize("j1", [1, 2, 3, 4])
def test_edges_of_a_piecewise_constant_signal_are_located(j1):
    jumps = [150, 420, 433, 700, 1010]
    levels = [0.0, 1.6, -1.6, -0.2, 1.5, 0.1]  # stick/slip-like plateaus, jumps 1.4-3.2 m/s^2
    x = _piecewise_constant(1200, jumps, levels)
    edges = np.flatnonzero(wavelets.wavelet_edges(x, FS, j1=j1, threshold=0.01))
    assert edges.size == len(jumps)
    assert np.all(np.abs(edges - np.array(jumps)) <= 1)


def test_edges_survive_light_noise_at_the_seed_threshold():
    jumps = [300, 700, 1100]
    x = _piecewise_constant(1500, jumps, [0.0, 1.6, 0.0, -1.6])
    noisy = x + 0.01 * np.random.default_rng(2).standard_normal(x.size)
    edges = np.flatnonzero(wavelets.wavelet_edges(noisy, FS, j1=3, threshold=0.3))
    assert edges.size == len(jumps)
    assert np.all(np.abs(edges - np.array(jumps)) <= 1)


def test_no_edges_in_smooth_motion():
    t = np.arange(4000) / FS
    floor = 1.5 * np.sin(2 * np.pi * 1.2 * t) + 0.5 * np.sin(2 * np.pi * 3.0 * t + 1.0)
    for j1 in (1, 2, 3, 4):
        assert not wavelets.wavelet_edges(floor, FS, j1=j1).any()


@pytest.mark.parametrize("j1", [1, 2, 3])
def test_product_of_a_ramp_matches_the_closed_form(j1):
    """Haar: a ramp of slope d per sample gives every component d/2; a unit step gives
    2^-j at level j, so against the floor of a ``min_step`` step the normalised product on a
    ramp is (d/2)^j1 / (2^(-j1 (j1+1)/2) * min_step^j1)."""
    d, min_step = 0.02, 2.0
    triangle = d * np.abs((np.arange(2000) % 400) - 200.0)  # ramps of +-d, corners every 200
    p = wavelets.multiscale_product(triangle, j1=j1, min_step_m_s2=min_step)
    expected = (d / 2) ** j1 / (2.0 ** (-j1 * (j1 + 1) / 2) * min_step**j1)
    np.testing.assert_allclose(p[250:350], expected, rtol=1e-9)


def test_product_is_normalised_and_peaks_at_a_step():
    x = _piecewise_constant(600, [250], [0.0, 2.0])
    p = wavelets.multiscale_product(x, j1=3)
    assert np.nanmax(p) == pytest.approx(1.0)
    assert int(np.argmax(p)) == 250
    assert p.min() >= 0.0


def test_edge_components_are_the_top_packet_nodes():
    x = _random(256, 4)
    comps = wavelets.edge_components(x, wavelet="db1", j1=3)
    reflected = np.concatenate([x, x[::-1]])
    for j in range(1, 4):  # Haar needs no realignment (lag 0)
        np.testing.assert_allclose(
            comps[j - 1], wavelets.modwpt(reflected, "db1", j)[-1, :256], atol=1e-12
        )


def test_nan_samples_are_never_edges_and_stay_nan():
    x = _piecewise_constant(800, [200, 500], [0.0, 1.5, -1.5])
    x[490:510] = np.nan
    before = x.copy()
    edges = wavelets.wavelet_edges(x, FS, j1=2, threshold=0.3)
    np.testing.assert_array_equal(x, before)
    assert not edges[490:510].any()
    assert edges[199:202].any()
    assert np.isnan(wavelets.multiscale_product(x, j1=2)[495])
