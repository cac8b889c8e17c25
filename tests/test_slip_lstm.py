"""The stick/slip LSTM (seed §4.3.7): inputs, windows, determinism, the shipped model."""

import json

import numpy as np
import pytest
import torch

from clients.sim import scenario
from clients.sim.groundmotion import stochastic_ground_motion
from pipeline import slip
from pipeline.sliplearn import lstm, metrics
from pipeline.sliplearn.dataset import iter_labelled_folder
from pipeline.sliplearn.train import PreparedPhone, TrainConfig, train_lstm
from pipeline.units import STANDARD_GRAVITY_M_S2 as G


def test_inputs_are_magnitude_in_g_and_its_scaled_derivative():
    fs = 100.0
    t = np.arange(400) / fs
    mag = 2.0 + 3.0 * t  # m/s^2, slope 3 m/s^3
    x, valid = lstm.model_inputs(mag, fs)
    assert valid.all()
    np.testing.assert_allclose(x[:, 0], mag / G, rtol=1e-6)
    np.testing.assert_allclose(x[:, 1], 3.0 / (lstm.DERIVATIVE_SCALE_G_S * G), rtol=1e-5)


def test_inputs_of_a_200_hz_record_run_at_100_hz_and_keep_gaps_missing():
    fs = 200.0
    mag = np.full(2000, 1.5)
    mag[600:700] = np.nan  # 0.5 s gap
    x, valid = lstm.model_inputs(mag, fs)
    assert x.shape == (1000, 2)
    assert not valid[310:340].any() and valid[:280].all() and valid[360:].all()
    np.testing.assert_allclose(x[valid][50:100, 0], 1.5 / G, rtol=1e-3)
    assert np.all(x[~valid] == 0.0)


def test_windows_keep_every_sample_exactly_once():
    core = round(lstm.WINDOW_S * lstm.MODEL_FS_HZ)
    for n in (1, core - 1, core, core + 1, 5 * core + 7):
        kept = np.zeros(n, dtype=int)
        for r0, r1, k0, k1 in lstm.windows(n):
            assert 0 <= r0 <= k0 < k1 <= r1 <= n
            kept[k0:k1] += 1
        assert np.all(kept == 1)


def test_quiet_windows_are_sticking_without_running_the_network():
    model = lstm.SlipLSTM(lstm.LstmConfig(hidden_size=4, num_layers=1))
    with torch.no_grad():
        model.fc.bias.copy_(torch.tensor([-5.0, 5.0]))  # says "sliding" wherever it runs
    mag = np.full(6000, 0.05)  # 60 s of noise-level magnitude at 100 Hz
    mag[3000:3100] = 3.0
    p = lstm.predict_proba(model, mag, 100.0)
    assert p.shape == mag.shape
    assert np.all(p[:1000] == 0.0) and np.all(p[5200:] == 0.0)
    assert np.all(p[3000:3100] > 0.99)


def _toy_phones(seed: int) -> list[PreparedPhone]:
    rng = np.random.default_rng(seed)
    phones = []
    for _ in range(4):
        x = rng.standard_normal((1200, 2)).astype(np.float32)
        y = (x[:, 0] > 0.5).astype(np.int64)
        phones.append(PreparedPhone(x=x, y=y, valid=np.ones(1200, bool), active=slice(0, 1200)))
    return phones


def test_training_is_deterministic_for_a_seed():
    cfg = TrainConfig(epochs=1, windows_per_phone=2, seed=3)
    arch = lstm.LstmConfig(hidden_size=6, num_layers=1)
    a, _ = train_lstm(_toy_phones(0), cfg, arch, log=lambda _: None)
    b, _ = train_lstm(_toy_phones(0), cfg, arch, log=lambda _: None)
    other_seed = TrainConfig(epochs=1, windows_per_phone=2, seed=4)
    c, _ = train_lstm(_toy_phones(0), other_seed, arch, log=lambda _: None)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    assert any(
        not torch.equal(pa, pc)
        for pa, pc in zip(a.state_dict().values(), c.state_dict().values(), strict=True)
    )


def test_initial_weights_follow_seed_table_4_2():
    model = lstm.SlipLSTM()
    model.reset_parameters(torch.Generator().manual_seed(0))
    weights = torch.cat([p.flatten() for n, p in model.named_parameters() if "weight" in n])
    biases = torch.cat([p.flatten() for n, p in model.named_parameters() if "bias" in n])
    assert abs(float(weights.detach().std()) - 0.01) < 0.0005
    assert torch.all(biases == 0)


def test_a_file_that_is_not_a_model_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a quaketag slip model"):
        lstm.load_model(bad)
    with pytest.raises(ValueError, match="no slip model"):
        lstm.load_model(tmp_path / "missing.pt")


@pytest.fixture(scope="module")
def sliding_building(tmp_path_factory):
    """The demo building at PGA 0.5 g: most grippy phones stick, bare ones slide."""
    motion = stochastic_ground_motion(duration_s=20.0, pga_m_s2=0.5 * G, seed=11)
    doc = json.loads(
        (scenario.Path(scenario.__file__).parent / "buildings" / "demo-4story.json").read_text()
    )
    phones = scenario.default_phones(4, 2)
    folder = tmp_path_factory.mktemp("lstm") / "b"
    scenario.write_scenario(scenario.simulate_scenario(motion, doc, phones, seed=5), folder)
    return list(iter_labelled_folder(folder))


def test_shipped_model_loads_and_beats_the_threshold_method(sliding_building):
    phones = sliding_building
    assert sum(int(p.sliding.sum()) for p in phones) > 500  # the set does hold sliding
    card = json.loads(lstm.SHIPPED_MODEL.with_suffix(".card.json").read_text())
    assert lstm.SHIPPED_MODEL.stat().st_size < 1_000_000
    assert card["architecture"] == {
        "input_size": 2,
        "hidden_size": 40,
        "num_layers": 2,
        "bidirectional": True,
    }
    learned = [slip.slip_method("lstm")(p.slip_input()).mask for p in phones]
    threshold = [slip.slip_method("kcof")(p.slip_input()).mask for p in phones]
    ours = metrics.score_masks(phones, learned)
    theirs = metrics.score_masks(phones, threshold)
    assert ours["active_recall"] > theirs["active_recall"]
    assert ours["active_accuracy"] > theirs["active_accuracy"]
