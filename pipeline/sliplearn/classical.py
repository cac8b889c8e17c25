"""Window classifiers of seed §4.3.6-4.3.7: LDA, KDA, SVM and MLP, and the 'svm'/'mlp' slip methods.

Model (:func:`make_model`)
--------------------------
The 16 window features (:mod:`pipeline.sliplearn.features`) are standardised (zero mean, unit
variance over the training windows), optionally reduced by a discriminant analysis, and
classified:

- ``"original"``: the 16 standardised features go to the classifier;
- ``"lda"``: linear discriminant analysis (``sklearn LinearDiscriminantAnalysis``, SVD solver)
  projects them on the one Fisher direction two classes have (seed §4.3.6, Belhumeur 1997);
- ``"kda"``: kernel discriminant analysis (Baudat and Anouar 2000; Mika et al. 1999) as LDA in
  an explicit approximation of the RBF kernel's feature space: ``sklearn Nystroem`` with
  ``KDA_COMPONENTS`` = 300 landmarks (gamma = 1 / 16 on the standardised features), then
  LDA with Ledoit-Wolf shrinkage (``solver="eigen", shrinkage="auto"``). The shrinkage is the
  regularisation of the within-class scatter that the kernel Fisher discriminant needs (Mika
  et al. add mu I); with m landmarks this is the kernel Fisher discriminant restricted to the
  span of the landmarks' kernel functions, which is what makes it affordable on 10^5 windows.
  Its output is one nonlinear discriminant feature.
  The one LDA/KDA feature is standardised again before the classifier.

Classifiers: ``"svm"``: ``sklearn SVC`` with a Gaussian RBF kernel (seed §4.3.7; C = 1, gamma
= 1 / n_inputs on standardised inputs, i.e. sklearn's 'scale' for unit variance, fixed so that a
shipped model needs no data statistics); ``"mlp"``: ``sklearn MLPClassifier`` with one hidden
layer of 10 ReLU units and a logistic output (seed: "one hidden layer with ten neurons"; the
seed's two softmax outputs are one logistic output for two classes), Adam, L2 penalty 1e-4,
up to 300 epochs.

Class balance
-------------
Sliding is rare in building records (a few per cent of the samples inside the shaking, against
about half on the seed's shake table), and a classifier fitted to that prior calls too much
sticking, while one fitted to balanced classes calls far too much sliding (a sweep is in
bench/results/slip_classifiers.md). Training windows
therefore carry weights (:func:`class_weights`) under which a sliding window counts
``SLIDE_WEIGHT`` = 3 times what it counts in the training set as it is: recall comes first
(sliding taken for sticking is the critical error, seed §4.4.2) at little cost in accuracy
(figures: docs/design-notes.md, "pipeline/sliplearn/classical.py").

Training sets are capped: beyond ``MAX_TRAIN_WINDOWS`` (LDA, KDA, MLP: 15,000) or
``MAX_SVM_TRAIN_WINDOWS`` (SVM: 4,000; its fit grows as n^2 and its support vectors are what is
shipped) windows, up to half the cap are sliding windows and the rest sticking windows, drawn
at random without replacement (seeded, :func:`subsample`); the weights are computed for the full
set's balance, so the cap changes how many examples the fit sees, not the prior it learns. LDA
and KDA fit their projection on the same windows, unweighted (sklearn's LDA takes no sample
weights).

Shipped models (``pipeline/sliplearn/models/svm.npz``, ``mlp.npz``)
-------------------------------------------------------------------
Plain arrays, no pickle (:func:`export_model`, :func:`load_shipped`): the scaler's means and
scales; for the SVM the support vectors, the dual coefficients (y_i alpha_i), the intercept and
gamma, whose decision is ``sum_i dual_i exp(-gamma |x - sv_i|^2) + b`` (sliding where > 0); for
the MLP the two weight matrices and bias vectors, decision ``relu(x W1 + b1) W2 + b2`` (sliding
where > 0, i.e. probability > 0.5). :class:`ShippedModel` predicts with numpy alone and also
records the segmentation it was trained with. :func:`train_shipped` writes both files from a
data folder, deterministic for a seed. The shipped files use the original features (the
numpy predictor implements standardisation + classifier only).

Their scores on held-out records: bench/results/slip_classifiers.md.

Slip methods ``"svm"`` and ``"mlp"`` (:data:`pipeline.slip.SLIP_METHODS`) are registered when
this module is imported: the phone is cut into the model's windows, every window is classified,
and every sample takes its window's class (missing samples are never sliding). Their
``mu_k_estimate`` is the median ``|a_bar|`` of the samples called sliding over g (the friction
plateau's level, seed Eq. 3-17), None when no sample is.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.kernel_approximation import Nystroem
from sklearn.neural_network import MLPClassifier
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from pipeline.slip import SlipInput, SlipResult, register_slip_method
from pipeline.sliplearn import features as feat
from pipeline.units import STANDARD_GRAVITY_M_S2

__all__ = [
    "CLASSIFIERS",
    "KDA_COMPONENTS",
    "MAX_SVM_TRAIN_WINDOWS",
    "MAX_TRAIN_WINDOWS",
    "MODELS_DIR",
    "REDUCTIONS",
    "SHIPPED_WINDOW",
    "SLIDE_WEIGHT",
    "ShippedModel",
    "class_weights",
    "export_model",
    "fit_model",
    "load_shipped",
    "make_model",
    "predict_masks",
    "split_folders",
    "subsample",
    "train_from_data_dir",
    "train_shipped",
    "training_windows",
]

CLASSIFIERS = ("svm", "mlp")
REDUCTIONS = ("original", "lda", "kda")

KDA_COMPONENTS = 300
"""Nystroem landmarks of the kernel discriminant analysis."""

SVM_C = 1.0
MLP_HIDDEN_UNITS = 10
MLP_MAX_EPOCHS = 300
MLP_ALPHA = 1e-4

SLIDE_WEIGHT = 3.0
"""Weight of a sliding training window relative to the training set's prior (notes)."""

MAX_TRAIN_WINDOWS = 15_000
"""Largest training set of LDA/KDA and the MLP (random draw beyond, :func:`subsample`)."""

MAX_SVM_TRAIN_WINDOWS = 4_000
"""Largest training set of the SVM (its support vectors are shipped: < 1 MB)."""

MODELS_DIR = Path(__file__).resolve().parent / "models"
"""Where the shipped ``svm.npz`` and ``mlp.npz`` live."""

SHIPPED_WINDOW: str | float = feat.ZERO_CROSSING
"""Segmentation of the shipped models (the seed's best, seed §4.4.1)."""

FORMAT_VERSION = 1


# --------------------------------------------------------------------------------------------
# Models


def _check_names(classifier: str, reduction: str) -> None:
    if classifier not in CLASSIFIERS:
        raise ValueError(f"classifier must be one of {CLASSIFIERS}, got {classifier!r}.")
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}.")


def make_model(
    classifier: str, reduction: str = "original", *, seed: int = 0, n_features: int = 16
) -> Pipeline:
    """Unfitted sklearn pipeline: standardise, [LDA | KDA, standardise], classifier (notes)."""
    _check_names(classifier, reduction)
    steps: list[tuple[str, object]] = [("scale", StandardScaler())]
    if reduction == "lda":
        steps.append(("lda", LinearDiscriminantAnalysis(n_components=1)))
    elif reduction == "kda":
        steps.append(
            (
                "kernel",
                Nystroem(
                    kernel="rbf",
                    gamma=1.0 / n_features,
                    n_components=KDA_COMPONENTS,
                    random_state=seed,
                ),
            )
        )
        steps.append(
            (
                "kda",
                LinearDiscriminantAnalysis(n_components=1, solver="eigen", shrinkage="auto"),
            )
        )
    n_inputs = n_features if reduction == "original" else 1
    if reduction != "original":
        steps.append(("rescale", StandardScaler()))
    if classifier == "svm":
        clf = SVC(kernel="rbf", C=SVM_C, gamma=1.0 / n_inputs)
    else:
        clf = MLPClassifier(
            hidden_layer_sizes=(MLP_HIDDEN_UNITS,),
            activation="relu",
            alpha=MLP_ALPHA,
            max_iter=MLP_MAX_EPOCHS,
            random_state=seed,
        )
    steps.append(("clf", clf))
    return Pipeline(steps)


def subsample(y: np.ndarray, max_windows: int | None, *, seed: int = 0) -> np.ndarray:
    """Indices of at most ``max_windows`` rows, sorted: up to half of them sliding (notes).

    All rows when there are no more than ``max_windows``; otherwise min(n_sliding,
    max_windows // 2) sliding rows and the rest sticking rows, each drawn at random without
    replacement (``numpy.random.default_rng(seed)``).
    """
    y = np.asarray(y, dtype=bool)
    n = y.size
    if max_windows is None or n <= max_windows:
        return np.arange(n)
    if max_windows < 2:
        raise ValueError(f"max_windows must be >= 2, got {max_windows}.")
    rng = np.random.default_rng(seed)
    pos = np.flatnonzero(y)
    neg = np.flatnonzero(~y)
    n_pos = min(pos.size, max_windows // 2)
    n_neg = min(neg.size, max_windows - n_pos)
    n_pos = min(pos.size, max_windows - n_neg)
    picked = np.concatenate(
        [rng.choice(pos, n_pos, replace=False), rng.choice(neg, n_neg, replace=False)]
    )
    return np.sort(picked)


def class_weights(y_fit: np.ndarray, sliding_share: float, slide_weight: float) -> np.ndarray:
    """Sample weights (mean 1) that give the fit the class balance of the full training set.

    ``y_fit``: labels of the (sub)sample that is fitted; ``sliding_share``: share of sliding
    windows in the full training set. A sliding window weighs ``slide_weight`` times what it
    would in the full set: total sliding weight / total sticking weight = ``slide_weight *
    sliding_share / (1 - sliding_share)`` whatever the subsample's own balance.
    """
    y_fit = np.asarray(y_fit, dtype=bool)
    n_pos = int(y_fit.sum())
    n_neg = y_fit.size - n_pos
    if n_pos == 0 or n_neg == 0:
        raise ValueError("the fitted windows must hold both sliding and sticking windows.")
    if not 0.0 < sliding_share < 1.0:
        raise ValueError(f"sliding_share must lie in (0, 1), got {sliding_share!r}.")
    if not np.isfinite(slide_weight) or slide_weight <= 0:
        raise ValueError(f"slide_weight must be a positive number, got {slide_weight!r}.")
    odds = slide_weight * sliding_share / (1.0 - sliding_share)
    w = np.where(y_fit, odds * n_neg / n_pos, 1.0)
    return w / w.mean()


def fit_model(
    x: np.ndarray,
    y: np.ndarray,
    classifier: str,
    reduction: str = "original",
    *,
    seed: int = 0,
    max_windows: int | None = None,
    slide_weight: float | str = SLIDE_WEIGHT,
) -> Pipeline:
    """Fit :func:`make_model` on windows ``x`` (n, 16) with labels ``y`` (n,) bool (notes).

    ``max_windows`` caps the training set (default ``MAX_SVM_TRAIN_WINDOWS`` for the SVM,
    ``MAX_TRAIN_WINDOWS`` otherwise; :func:`subsample`); ``slide_weight`` is the weight of a
    sliding window relative to the training set's prior (:func:`class_weights`; 1: the prior
    as it is, ``"balanced"``: both classes weigh the same). Deterministic for ``seed``.
    """
    _check_names(classifier, reduction)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=bool)
    if x.ndim != 2 or y.shape != (x.shape[0],):
        raise ValueError(f"x {x.shape} and y {y.shape} must be (n, d) and (n,).")
    if np.unique(y).size != 2:
        raise ValueError("the training windows must hold both sliding and sticking windows.")
    share = float(y.mean())
    if slide_weight == "balanced":
        slide_weight = (1.0 - share) / share
    elif isinstance(slide_weight, str):
        raise ValueError(f"slide_weight must be a number or 'balanced', got {slide_weight!r}.")
    if max_windows is None:
        max_windows = MAX_SVM_TRAIN_WINDOWS if classifier == "svm" else MAX_TRAIN_WINDOWS
    rows = subsample(y, max_windows, seed=seed)
    weights = class_weights(y[rows], share, float(slide_weight))
    model = make_model(classifier, reduction, seed=seed, n_features=x.shape[1])
    model.fit(x[rows], y[rows], clf__sample_weight=weights)
    return model


def training_windows(
    phones: Sequence, window: str | float, **window_params: float
) -> tuple[list[feat.PhoneWindows], np.ndarray, np.ndarray, np.ndarray]:
    """Windows of labelled phones: (per-phone windows, x (N, 16), y (N,), phone index (N,)).

    ``phones`` are :class:`pipeline.sliplearn.dataset.LabelledPhone`; labels by majority
    (:func:`pipeline.sliplearn.features.window_labels`).
    """
    cut = [feat.phone_windows(p.horizontal_m_s2, p.fs, window, **window_params) for p in phones]
    x = np.concatenate([w.features for w in cut])
    y = np.concatenate(
        [feat.window_labels(p.sliding, w.bounds, p.valid) for p, w in zip(phones, cut, strict=True)]
    )
    owner = np.concatenate([np.full(w.bounds.shape[0], i) for i, w in enumerate(cut)])
    return cut, x, y, owner


def predict_masks(
    model: object, windows: Sequence[feat.PhoneWindows], valid: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """Per-sample masks of phones cut into ``windows`` by anything with ``predict(x)``."""
    if not windows:
        return []
    pred = np.asarray(model.predict(np.concatenate([w.features for w in windows])), dtype=bool)
    masks = []
    start = 0
    for w, v in zip(windows, valid, strict=True):
        k = w.bounds.shape[0]
        masks.append(w.to_mask(pred[start : start + k]) & np.asarray(v, dtype=bool))
        start += k
    return masks


# --------------------------------------------------------------------------------------------
# Shipped models: plain arrays and a numpy predictor


def export_model(
    model: Pipeline, *, window: str | float = SHIPPED_WINDOW, extra: dict | None = None
) -> dict[str, np.ndarray]:
    """Plain arrays of a fitted 'original' SVM or MLP pipeline (module notes), for ``np.savez``."""
    names = [name for name, _ in model.steps]
    if names != ["scale", "clf"]:
        raise ValueError(f"only standardise + classifier pipelines can be shipped, got {names}.")
    scaler: StandardScaler = model.named_steps["scale"]
    clf = model.named_steps["clf"]
    classes = np.asarray(clf.classes_)
    if classes.tolist() != [False, True]:
        raise ValueError(f"the model's classes must be [False, True], got {classes.tolist()}.")
    meta = {
        "format_version": FORMAT_VERSION,
        "window": window,
        "hysteresis_m_s2": feat.ZC_HYSTERESIS_M_S2,
        "velocity_highpass_hz": feat.VELOCITY_HIGHPASS_HZ,
        "feature_names": list(feat.FEATURE_NAMES),
        **(extra or {}),
    }
    arrays = {
        "scaler_mean": np.asarray(scaler.mean_, dtype=float),
        "scaler_scale": np.asarray(scaler.scale_, dtype=float),
    }
    if isinstance(clf, SVC):
        if clf.kernel != "rbf" or not isinstance(clf.gamma, float):
            raise ValueError("only RBF SVMs with a numeric gamma can be shipped.")
        meta["kind"] = "svm"
        arrays |= {
            "support_vectors": np.asarray(clf.support_vectors_, dtype=float),
            "dual_coef": np.asarray(clf.dual_coef_, dtype=float).reshape(-1),
            "intercept": np.asarray(clf.intercept_, dtype=float).reshape(1),
            "gamma": np.array([clf.gamma], dtype=float),
        }
    elif isinstance(clf, MLPClassifier):
        if clf.activation != "relu" or len(clf.coefs_) != 2:
            raise ValueError("only one-hidden-layer ReLU MLPs can be shipped.")
        meta["kind"] = "mlp"
        arrays |= {
            "w1": np.asarray(clf.coefs_[0], dtype=float),
            "b1": np.asarray(clf.intercepts_[0], dtype=float),
            "w2": np.asarray(clf.coefs_[1], dtype=float).reshape(-1),
            "b2": np.asarray(clf.intercepts_[1], dtype=float).reshape(1),
        }
    else:
        raise ValueError(f"cannot ship a {type(clf).__name__}.")
    arrays["meta_json"] = np.array(json.dumps(meta, sort_keys=True))
    return arrays


@dataclass(frozen=True)
class ShippedModel:
    """A shipped SVM or MLP: numpy arrays and the segmentation it expects (module notes)."""

    kind: str
    meta: dict
    arrays: dict[str, np.ndarray]

    @property
    def window(self) -> str | float:
        return self.meta["window"]

    def decision(self, x: np.ndarray) -> np.ndarray:
        """Decision value of every row of ``x`` (n, 16) features; sliding where > 0."""
        a = self.arrays
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != a["scaler_mean"].size:
            raise ValueError(f"x must be (n, {a['scaler_mean'].size}) features, got {x.shape}.")
        z = (x - a["scaler_mean"]) / a["scaler_scale"]
        if self.kind == "svm":
            sv = a["support_vectors"]
            out = np.empty(z.shape[0])
            for lo in range(0, z.shape[0], 4096):  # bounded (chunk, n_sv) kernel blocks
                zc = z[lo : lo + 4096]
                sq = (zc**2).sum(1)[:, None] + (sv**2).sum(1)[None, :] - 2.0 * zc @ sv.T
                kernel = np.exp(-a["gamma"][0] * np.maximum(sq, 0.0))
                out[lo : lo + 4096] = kernel @ a["dual_coef"] + a["intercept"][0]
            return out
        hidden = np.maximum(z @ a["w1"] + a["b1"], 0.0)
        return hidden @ a["w2"] + a["b2"][0]

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(n,) bool: sliding windows."""
        return self.decision(x) > 0


def _read_npz(path: Path) -> ShippedModel:
    if not path.is_file():
        raise ValueError(f"no shipped slip model at {path}.")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: np.array(data[k]) for k in data.files}
    meta = json.loads(str(arrays.pop("meta_json")))
    if meta.get("format_version") != FORMAT_VERSION or meta.get("kind") not in CLASSIFIERS:
        raise ValueError(f"{path}: not a version-{FORMAT_VERSION} svm/mlp model ({meta}).")
    return ShippedModel(meta["kind"], meta, arrays)


@functools.lru_cache(maxsize=8)
def _cached(path: str) -> ShippedModel:
    return _read_npz(Path(path))


def load_shipped(name_or_path: str | Path) -> ShippedModel:
    """``"svm"`` / ``"mlp"`` (the shipped files) or the path of an exported ``.npz``."""
    if name_or_path in CLASSIFIERS:
        path = MODELS_DIR / f"{name_or_path}.npz"
    else:
        path = Path(name_or_path)
    return _cached(str(path.resolve()))


def train_shipped(
    phones: Sequence,
    out_dir: str | Path = MODELS_DIR,
    *,
    seed: int = 0,
    window: str | float = SHIPPED_WINDOW,
    extra: dict | None = None,
) -> dict[str, Path]:
    """Fit the 'original' SVM and MLP on labelled ``phones`` and write ``svm.npz``, ``mlp.npz``.

    Deterministic for ``seed``. ``extra`` (JSON-ready) is stored in each file's metadata (e.g.
    the training data's name). Returns the written paths by classifier.
    """
    _, x, y, _ = training_windows(phones, window)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for classifier in CLASSIFIERS:
        model = fit_model(x, y, classifier, "original", seed=seed)
        info = {
            "seed": seed,
            "n_phones": len(phones),
            "n_windows": int(y.size),
            "n_sliding_windows": int(y.sum()),
            **(extra or {}),
        }
        arrays = export_model(model, window=window, extra=info)
        path = out / f"{classifier}.npz"
        np.savez_compressed(path, **arrays)
        written[classifier] = path
    _cached.cache_clear()
    return written


def split_folders(data_dir: str | Path, split: str | None = "train") -> list[Path]:
    """Scenario folders of ``data_dir`` in ``split`` (its ``manifest.json``), sorted by name.

    ``data_dir`` is a ``bench.slip_data`` output: scenario folders and a ``manifest.json``
    whose ``scenarios`` carry ``name`` and ``split``. ``split=None`` (or no manifest): every
    scenario folder.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"{data_dir}: not a folder of simulated scenarios")
    folders = sorted(p for p in data_dir.iterdir() if (p / "truth" / "truth.json").is_file())
    manifest = data_dir / "manifest.json"
    if split is not None and manifest.is_file():
        doc = json.loads(manifest.read_text(encoding="utf-8"))
        keep = {s["name"] for s in doc.get("scenarios", []) if s.get("split") == split}
        folders = [p for p in folders if p.name in keep]
    if not folders:
        raise ValueError(f"{data_dir}: no simulated scenario in split {split!r}")
    return folders


def train_from_data_dir(
    data_dir: str | Path,
    out_dir: str | Path = MODELS_DIR,
    *,
    seed: int = 0,
    split: str | None = "train",
) -> dict[str, Path]:
    """:func:`train_shipped` on the phones of ``split`` in ``data_dir`` (:func:`split_folders`)."""
    from pipeline.sliplearn.dataset import iter_labelled_folder

    folders = split_folders(data_dir, split)
    phones = [phone for folder in folders for phone in iter_labelled_folder(folder)]
    extra = {"data": Path(data_dir).name, "split": split, "n_scenarios": len(folders)}
    return train_shipped(phones, out_dir, seed=seed, extra=extra)


# --------------------------------------------------------------------------------------------
# Slip methods


def _learned_method(kind: str, data: SlipInput, model: str | Path | None) -> SlipResult:
    shipped = load_shipped(kind if model is None else model)
    n = data.valid.size
    valid = np.asarray(data.valid, dtype=bool)
    notes: dict = {"model": str(model or f"{kind}.npz"), "window": shipped.window}
    if not valid.any():
        return SlipResult(np.zeros(n, dtype=bool), None, kind, notes | {"n_windows": 0})
    windows = feat.phone_windows(
        data.horizontal_m_s2,
        data.fs,
        shipped.window,
        hysteresis_m_s2=shipped.meta["hysteresis_m_s2"],
        highpass_hz=shipped.meta["velocity_highpass_hz"],
    )
    pred = shipped.predict(windows.features)
    mask = windows.to_mask(pred) & valid
    mu_k = None
    if mask.any():
        mu_k = float(np.nanmedian(data.magnitude_m_s2[mask])) / STANDARD_GRAVITY_M_S2
    notes |= {"n_windows": int(pred.size), "n_sliding_windows": int(pred.sum())}
    return SlipResult(mask, mu_k, kind, notes)


@register_slip_method("svm")
def _svm_method(data: SlipInput, *, model: str | Path | None = None) -> SlipResult:
    return _learned_method("svm", data, model)


@register_slip_method("mlp")
def _mlp_method(data: SlipInput, *, model: str | Path | None = None) -> SlipResult:
    return _learned_method("mlp", data, model)
