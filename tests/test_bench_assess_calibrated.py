"""bench.assess --calibrated: each simulated phone's six-position calibration sidecar."""

import json

import numpy as np
import pytest

from bench import assess


def _device(device_id, model, scale, bias):
    return {
        "device_id": device_id,
        "model": model,
        "sensor": {"sensor_errors": {"scale": scale, "bias_m_s2": bias}},
    }


@pytest.mark.parametrize("model", ["galaxy-s7", "nexus-5x"])
def test_the_sidecar_recovers_the_phones_own_errors(model):
    scale, bias = [0.018, -0.011, 0.015], [-0.12, 0.09, 0.16]
    from clients.sim.sensor import phone_model
    from pipeline.units import STANDARD_GRAVITY_M_S2

    doc = assess.six_position_sidecar(_device("p", model, scale, bias), seed=3)
    # within 4 sd of the six-position fit's closed form (white noise sigma, n samples per
    # position: sd(S_ii) = sigma / (g sqrt(2 n)), sd(B_i) = sigma / sqrt(6 n)), which for
    # these phones is 0.01-0.07 %: far under the 0.8-2.2 % scale errors it removes
    m = phone_model(model)
    n = doc["n_samples"]["x_up"]
    np.testing.assert_allclose(
        np.diag(doc["scale"]),
        scale,
        atol=4 * m.noise_rms_m_s2 / (STANDARD_GRAVITY_M_S2 * np.sqrt(2 * n)),
    )
    np.testing.assert_allclose(doc["bias_m_s2"], bias, atol=4 * m.noise_rms_m_s2 / np.sqrt(6 * n))
    assert doc["format"] == "quaketag-calibration"


def test_the_calibrated_copy_links_the_recordings_and_adds_one_sidecar_per_phone(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(assess, "CALIBRATED_CACHE_DIR", tmp_path / "calibrated")
    source = tmp_path / "b4-green-0-abc"
    (source / "truth").mkdir(parents=True)
    devices = [
        _device("b4-f0-p00", "galaxy-s7", [0.01, 0.01, 0.01], [0.1, 0.1, 0.1]),
        _device("b4-f1-p01", "lg-g5", [-0.02, 0.01, 0.01], [0.1, -0.1, 0.1]),
    ]
    (source / "truth" / "truth.json").write_text(json.dumps({"devices": devices, "seed": 4}))
    (source / "bench_scenario.json").write_text("{}")
    for d in devices:
        (source / f"{d['device_id']}.csv").write_text("time_s,ax_mps2,ay_mps2,az_mps2\n")

    out = assess.calibrated_copy(source)
    assert out == tmp_path / "calibrated" / source.name
    assert (out / "b4-f0-p00.csv").is_symlink()
    assert (out / "b4-f0-p00.csv").resolve() == (source / "b4-f0-p00.csv").resolve()
    sidecars = sorted(p.name for p in out.glob("*.calibration.json"))
    assert sidecars == ["b4-f0-p00.calibration.json", "b4-f1-p01.calibration.json"]
    doc = json.loads((out / "b4-f1-p01.calibration.json").read_text())
    assert np.diag(doc["scale"])[0] == pytest.approx(-0.02, abs=1e-3)
    assert not (out / "bench_scenario.json").is_symlink()  # written there, complete last
    assert assess.calibrated_copy(source) == out  # cached
