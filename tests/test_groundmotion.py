"""Ground-motion readers, the stochastic generator and response spectra."""

import csv
import math

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import cumulative_trapezoid

from clients.sim import groundmotion as gm
from pipeline.units import CM_TO_M, G_TO_M_S2

AT2_TEMPLATE = """PEER NGA STRONG MOTION DATABASE RECORD
Test event, 1/1/2000, Station, 0
ACCELERATION TIME SERIES IN UNITS OF G
{line4}
   .1000000E-01  -.2000000E-01   .3000000E-01   .4000000E-01  -.5000000E-01
   .6000000E-01
"""


@pytest.mark.parametrize(
    ("line4", "dt"),
    [
        ("NPTS=  6, DT=   .0100 SEC,", 0.01),  # old NGA spelling
        ("NPTS= 6, DT=  0.01000 SEC", 0.01),  # newer spelling, no trailing comma
        ("NPTS=      6, DT=   .0050 SEC,   0 POLE @    30.00000 HZ,  -5 POLE @      .12000", 0.005),
    ],
)
def test_at2_header_variants(tmp_path, line4, dt):
    path = tmp_path / "rec.AT2"
    path.write_text(AT2_TEMPLATE.format(line4=line4))
    motion = gm.read_at2(path)
    assert motion.dt_s == pytest.approx(dt)
    assert motion.values.size == 6
    np.testing.assert_allclose(motion.values[:3], np.array([0.01, -0.02, 0.03]) * G_TO_M_S2)


def test_at2_count_mismatch_is_an_error(tmp_path):
    path = tmp_path / "rec.AT2"
    path.write_text(AT2_TEMPLATE.format(line4="NPTS=  7, DT=   .0100 SEC,"))
    with pytest.raises(ValueError, match="NPTS=7"):
        gm.read_at2(path)


def test_at2_without_npts_is_an_error(tmp_path):
    path = tmp_path / "rec.AT2"
    path.write_text(AT2_TEMPLATE.format(line4="POINTS 6 STEP .01"))
    with pytest.raises(ValueError, match="NPTS"):
        gm.read_at2(path)


def test_two_column_reader_converts_g(tmp_path):
    path = tmp_path / "rec.txt"
    path.write_text("0 0.1\n0.005 -0.2\n0.01 0.3\n")
    motion = gm.read_ground_motion(path)
    assert motion.dt_s == pytest.approx(0.005)
    np.testing.assert_allclose(motion.values, np.array([0.1, -0.2, 0.3]) * G_TO_M_S2)


def test_two_column_reader_rejects_uneven_time(tmp_path):
    path = tmp_path / "rec.txt"
    path.write_text("0 0.1\n0.01 0.2\n0.03 0.3\n")
    with pytest.raises(ValueError, match="uniformly"):
        gm.read_two_column(path)


def test_p695_records_match_published_pga(ground_motions_dir):
    """Every P-695 file reads, and its PGA is the one MetaData.csv publishes."""
    folder = ground_motions_dir / "p695_far_field"
    with (folder / "MetaData.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 11
    for row in rows:
        for file_key, pga_key in (("AccelXfile", "PGAX"), ("AccelYfile", "PGAY")):
            motion = gm.read_ground_motion(folder / row[file_key])
            assert motion.peak / G_TO_M_S2 == pytest.approx(float(row[pga_key]), rel=2e-3)


def test_at2_and_two_column_copies_agree(ground_motions_dir):
    at2 = gm.read_ground_motion(ground_motions_dir / "at2" / "RSN953_NORTHR_MUL009.AT2")
    txt = gm.read_ground_motion(ground_motions_dir / "p695_far_field" / "RSN953_NORTHR_MUL009.txt")
    assert at2.dt_s == pytest.approx(txt.dt_s)
    np.testing.assert_allclose(at2.values, txt.values, rtol=1e-6, atol=1e-9)


def test_velocity_and_displacement_files_are_in_si(ground_motions_dir):
    """PEER's .VT2 (cm/s) and .DT2 (cm) convert to m/s and m, consistent with the .AT2."""
    base = ground_motions_dir / "with_velocity_displacement" / "RSN1616_DUZCE_362-N"
    acc = gm.read_ground_motion(base.with_suffix(".AT2"))
    vel = gm.read_ground_motion(base.with_suffix(".VT2"))
    disp = gm.read_ground_motion(base.with_suffix(".DT2"))
    assert (vel.quantity, disp.quantity) == ("velocity", "displacement")
    raw_first_line = base.with_suffix(".VT2").read_text().splitlines()[4].split()
    assert vel.values[1] == pytest.approx(float(raw_first_line[1]) * CM_TO_M)
    integrated = cumulative_trapezoid(acc.values, dx=acc.dt_s, initial=0.0)
    assert np.max(np.abs(integrated)) == pytest.approx(vel.peak, rel=0.05)


def test_stochastic_motion_is_deterministic_and_baseline_corrected():
    a = gm.stochastic_ground_motion(seed=11, duration_s=20, pga_m_s2=3.0)
    b = gm.stochastic_ground_motion(seed=11, duration_s=20, pga_m_s2=3.0)
    c = gm.stochastic_ground_motion(seed=12, duration_s=20, pga_m_s2=3.0)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.allclose(a.values, c.values)
    assert a.peak == pytest.approx(3.0)
    vel = cumulative_trapezoid(a.values, dx=a.dt_s, initial=0.0)
    disp = cumulative_trapezoid(vel, dx=a.dt_s, initial=0.0)
    assert abs(vel[-1]) < 1e-9 and abs(disp[-1]) < 1e-9


def test_saragoni_hart_envelope_shape():
    """Starts at 0, peaks at 1 at eps*T, and has decayed to eta at T (Boore 2003)."""
    t = np.linspace(0.0, 20.0, 20001)
    env = gm.saragoni_hart_envelope(t, 20.0, eps=0.2, eta=0.05)
    assert env[0] == 0.0
    assert t[np.argmax(env)] == pytest.approx(4.0, abs=2e-3)
    assert np.max(env) == pytest.approx(1.0, rel=1e-6)
    assert env[-1] == pytest.approx(0.05, rel=1e-6)


def test_clough_penzien_filter_matches_its_transfer_function():
    """Welch PSD of filtered white noise follows |H(j omega)|^2 (normalised)."""
    fs = 100.0
    p = gm.CloughPenzien()
    noise = np.random.default_rng(0).standard_normal(2**18)
    out = gm.clough_penzien_filter(noise, fs, p)
    f, psd = signal.welch(out, fs=fs, nperseg=4096)
    w = 2 * math.pi * f
    kt = (p.omega_g**4 + (2 * p.zeta_g * p.omega_g * w) ** 2) / (
        (p.omega_g**2 - w**2) ** 2 + (2 * p.zeta_g * p.omega_g * w) ** 2
    )
    hp = w**4 / ((p.omega_f**2 - w**2) ** 2 + (2 * p.zeta_f * p.omega_f * w) ** 2)
    theory = kt * hp
    band = (f > 0.5) & (f < 15)
    ratio = psd[band] / theory[band]
    assert np.std(ratio) / np.mean(ratio) < 0.15


def test_spectral_acceleration_closed_forms():
    fs = 200.0
    t = np.arange(0, 60.0, 1 / fs)
    a0 = 1.5
    # resonance: steady-state Sa = a0 / (2 zeta); 60 cycles leaves no transient
    acc = a0 * np.sin(2 * math.pi * t)
    assert gm.spectral_acceleration(acc, fs, 1.0)[()] == pytest.approx(a0 / (2 * 0.05), rel=0.01)
    # a very stiff oscillator moves with the ground: Sa -> PGA
    motion = gm.stochastic_ground_motion(seed=3, fs=fs)
    assert gm.spectral_acceleration(motion.values, fs, 0.005)[()] == pytest.approx(
        motion.peak, rel=0.02
    )


def test_stochastic_motion_has_little_energy_above_the_high_cut():
    motion = gm.stochastic_ground_motion(seed=5, fs=1000.0, duration_s=30.0)
    f, psd = signal.welch(motion.values, fs=motion.fs, nperseg=4096)
    assert psd[f > 40].sum() < 0.01 * psd.sum()
