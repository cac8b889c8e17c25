"""LDA/KDA/SVM/MLP window classifiers (seed §4.3.6-4.3.7), their shipped models and the scores."""

import json
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from clients.sim import scenario as sim_scenario
from clients.sim.groundmotion import stochastic_ground_motion
from pipeline import slip
from pipeline.sliplearn import classical, metrics
from pipeline.sliplearn.dataset import iter_labelled_folder
from pipeline.units import STANDARD_GRAVITY_M_S2

# The MLP may stop at its epoch cap on these small synthetic sets; that is not under test.
pytestmark = pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")

DEMO_BUILDING = Path(__file__).resolve().parent.parent / "clients/sim/buildings/demo-4story.json"
TINY_PHONES = [
    sim_scenario.PhoneSpec(floor=4, model="galaxy-s7", surface="bare"),
    sim_scenario.PhoneSpec(floor=4, model="galaxy-s5", surface="shell"),
    sim_scenario.PhoneSpec(floor=3, model="lg-g5", surface="bare"),
    sim_scenario.PhoneSpec(floor=2, model="nexus-6p", surface="bare"),
    sim_scenario.PhoneSpec(floor=4, model="nexus-5x", surface="bare"),
    sim_scenario.PhoneSpec(floor=3, model="galaxy-s7", surface="shell"),
]


@pytest.fixture(scope="module")
def tiny_phones(tmp_path_factory):
    """Six labelled phones of the demo building under a 0.5 g stochastic record (~2 s)."""
    doc = json.loads(DEMO_BUILDING.read_text(encoding="utf-8"))
    motion = stochastic_ground_motion(
        duration_s=20.0, fs=200.0, pga_m_s2=0.5 * STANDARD_GRAVITY_M_S2, seed=11
    )
    scenario = sim_scenario.simulate_scenario(motion, doc, TINY_PHONES, seed=5)
    folder = sim_scenario.write_scenario(scenario, tmp_path_factory.mktemp("tiny") / "s")
    phones = list(iter_labelled_folder(folder))
    assert all(p.sliding.any() for p in phones[:2])  # the set does hold sliding
    return phones


def synthetic(n=800, seed=0):
    """16 features; the class depends nonlinearly on two of them."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 16)) * rng.uniform(0.5, 20.0, size=16) + rng.normal(size=16)
    z = (x - x.mean(0)) / x.std(0)
    y = z[:, 0] ** 2 + z[:, 1] > 1.5
    return x, y


@pytest.mark.parametrize("classifier", classical.CLASSIFIERS)
def test_numpy_prediction_equals_sklearn(classifier, tmp_path):
    x, y = synthetic()
    model = classical.fit_model(x, y, classifier, seed=3)
    path = tmp_path / f"{classifier}.npz"
    np.savez(path, **classical.export_model(model))
    shipped = classical.load_shipped(path)
    assert shipped.kind == classifier
    x_new, _ = synthetic(n=500, seed=9)
    np.testing.assert_array_equal(shipped.predict(x_new), model.predict(x_new))
    if classifier == "svm":
        reference = model.decision_function(x_new)
    else:
        p = model.predict_proba(x_new)[:, 1]
        reference = np.log(p) - np.log1p(-p)
    np.testing.assert_allclose(shipped.decision(x_new), reference, rtol=1e-6, atol=1e-8)


def test_shipped_files_are_plain_arrays_and_small():
    for name in classical.CLASSIFIERS:
        path = classical.MODELS_DIR / f"{name}.npz"
        assert path.stat().st_size < 1_000_000
        with np.load(path, allow_pickle=False) as data:  # no pickled objects inside
            assert {"scaler_mean", "scaler_scale", "meta_json"} <= set(data.files)
        model = classical.load_shipped(name)
        assert model.window == "zero-crossing"
        assert model.meta["feature_names"][0] == "acc_mean"


def test_export_refuses_what_numpy_cannot_run():
    x, y = synthetic(n=300)
    with pytest.raises(ValueError, match="standardise"):
        classical.export_model(classical.fit_model(x, y, "mlp", "lda", seed=0))


@pytest.mark.parametrize("reduction", classical.REDUCTIONS)
def test_training_is_deterministic(reduction):
    x, y = synthetic(n=600)
    x_new, _ = synthetic(n=300, seed=5)
    with threadpool_limits(1):  # small BLAS calls: threads only contend on a busy machine
        for classifier in classical.CLASSIFIERS:
            a = classical.fit_model(x, y, classifier, reduction, seed=7, max_windows=400)
            b = classical.fit_model(x, y, classifier, reduction, seed=7, max_windows=400)
            np.testing.assert_array_equal(a.predict(x_new), b.predict(x_new))


def test_train_shipped_is_deterministic(tiny_phones, tmp_path):
    first = classical.train_shipped(tiny_phones, tmp_path / "a", seed=2)
    second = classical.train_shipped(tiny_phones, tmp_path / "b", seed=2)
    for name in classical.CLASSIFIERS:
        with np.load(first[name]) as a, np.load(second[name]) as b:
            assert a.files == b.files
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])


def test_subsample_keeps_sliding_windows_and_weights_restore_the_prior():
    y = np.zeros(1000, dtype=bool)
    y[:30] = True
    rows = classical.subsample(y, 200, seed=0)
    assert rows.size == 200 and y[rows].sum() == 30  # every sliding window kept
    w = classical.class_weights(y[rows], sliding_share=0.03, slide_weight=3.0)
    ratio = w[y[rows]].sum() / w[~y[rows]].sum()
    assert ratio == pytest.approx(3.0 * 0.03 / 0.97)
    assert w.mean() == pytest.approx(1.0)


@pytest.mark.parametrize("name", classical.CLASSIFIERS)
def test_shipped_models_find_sliding(tiny_phones, name):
    masks = []
    for p in tiny_phones:
        result = slip.SLIP_METHODS[name](p.slip_input())
        assert result.method == name and result.mask.shape == p.sliding.shape
        masks.append(result.mask)
    scores = metrics.score_masks(tiny_phones, masks)
    guess = metrics.score_masks(tiny_phones, [np.zeros_like(m) for m in masks])
    assert guess["recall"] == 0.0
    assert scores["recall"] > 0.5
    assert scores["accuracy"] > guess["accuracy"]


class Phone:
    def __init__(self, sliding, valid, active):
        self.sliding = np.array(sliding, dtype=bool)
        self.valid = np.array(valid, dtype=bool)
        self.active = active
        self.device_id = "p"


def test_scores_by_hand():
    phones = [
        Phone([1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 1, 0], slice(0, 4)),
        Phone([0, 1, 0, 0], [1, 1, 1, 1], slice(1, 3)),
    ]
    masks = [np.array([1, 0, 1, 0, 0, 1], bool), np.array([0, 1, 0, 0], bool)]
    s = metrics.score_masks(phones, masks)
    # Valid samples: phone 1: tp 1, fn 1, fp 1, tn 2 (the last sample is invalid);
    # phone 2: tp 1, tn 3. Active: phone 1 rows 0-3 (tp 1, fn 1, fp 1, tn 1), phone 2 rows
    # 1-2 (tp 1, tn 1).
    assert s["accuracy"] == pytest.approx(7 / 9)
    assert s["recall"] == pytest.approx(2 / 3)
    assert s["precision"] == pytest.approx(2 / 3)
    assert s["active_accuracy"] == pytest.approx(4 / 6)
    assert s["active_recall"] == pytest.approx(2 / 3)
    c = metrics.confusion(phones, masks)
    assert c["sliding"]["sticking"] == pytest.approx(1 / 9)
    assert c["sticking"]["recall"] == pytest.approx(5 / 6)
    none = metrics.score_masks([Phone([0, 0], [1, 1], slice(0, 2))], [np.zeros(2, bool)])
    assert none["recall"] is None and none["accuracy"] == 1.0
