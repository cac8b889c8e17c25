"""The LSTM stick/slip classifier of seed §4.3.7 (Tables 4-2, 4-3), in torch, and its slip method.

Network (seed Fig. 4-5): sequence input -> 2 LSTM layers of 40 units -> fully connected ->
softmax over {sticking, sliding}, one output per sample. Trained with cross entropy (seed
Eq. 4-3), Adam, mini-batches of 20 sequences, the gradient's L2 norm clipped at c = 7 (seed
Eq. 4-5), weights drawn from N(0, 0.01^2) and biases zero (seed Table 4-2: "initial bias: none").

Inputs (seed Table 4-2 gives an input dimension of 2; the seed does not say which two)
-------------------------------------------------------------------------------------
1. ``|a_bar| / g``: the magnitude of the denoised, bias-free horizontal acceleration
   (:func:`pipeline.slip.denoised_magnitude`), the quantity whose plateau at ``mu_k g`` *is*
   sliding (seed Eq. 3-15..3-17);
2. ``d|a_bar|/dt / (10 g/s)``: its time derivative, near zero on the plateau (the seed's
   Th_zero test of Eq. 3-22), scaled to order one.
These are what the KCOF method of seed §3.6.3 thresholds by hand; the network learns the
decision from examples instead, without a per-phone KCOF. The model runs at MODEL_FS_HZ =
100 Hz, the slowest rate of the seed's phones (Table 4-1): a 200 Hz record is decimated
(anti-aliased) for the network and the per-sample probabilities are interpolated back.

Direction
---------
The seed's LSTM was causal (unidirectional). The chain runs after the shaking has ended, so
the network may read the future too: with ``bidirectional=True`` each direction has 40 units
per layer. The shipped model's card says which it is.

Long records
------------
Inference cuts a record into windows of WINDOW_S with CONTEXT_S of overlap on each side, runs
them as one batch, and keeps every window's central part; a phone's 90 s record is then a
batch of 6 short sequences instead of one 9,000-step sequence, which is what makes a
building's phones fast to classify (a timing: docs/design-notes.md).
"""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage, signal
from torch import nn

from pipeline.checks import sampling_rate_hz
from pipeline.kcof import dilate_mask
from pipeline.slip import SlipInput, SlipResult, register_slip_method
from pipeline.units import STANDARD_GRAVITY_M_S2

__all__ = [
    "CONTEXT_S",
    "MODEL_FS_HZ",
    "SHIPPED_MODEL",
    "WINDOW_S",
    "LstmConfig",
    "SlipLSTM",
    "load_model",
    "model_inputs",
    "predict_proba",
    "save_model",
]

MODEL_FS_HZ = 100.0
"""Rate the network runs at, Hz."""

WINDOW_S = 16.0
"""Central part of each inference window, s."""

CONTEXT_S = 1.0
"""Overlap read on each side of a window and thrown away, s (with WINDOW_S, chosen for speed
at an unchanged mask: docs/design-notes.md)."""

DERIVATIVE_SCALE_G_S = 10.0
"""Input 2 is d|a_bar|/dt divided by this many g per second."""

QUIET_BELOW_M_S2 = 0.8
"""Windows whose |a_bar| stays below this are sticking without running the network: sliding
needs |a_bar| = mu_k g, and no phone surface has a KCOF below 0.1 (seed §3.6.3's Th_a = 0.1 g
is chosen as that floor); 0.8 m/s^2 leaves a margin for the denoiser's smoothing."""

DEFAULT_THRESHOLD = 0.5
"""Sliding where the network's probability exceeds this (the shipped card may recommend
another, chosen on training data only)."""

SHIPPED_MODEL = Path(__file__).with_name("models") / "lstm.pt"
"""The model in the package (trained by ``quaketag train-slip``; card beside it)."""


@dataclass(frozen=True)
class LstmConfig:
    """Architecture (seed Table 4-3 defaults)."""

    input_size: int = 2
    hidden_size: int = 40
    num_layers: int = 2
    bidirectional: bool = True


class SlipLSTM(nn.Module):
    """Per-sample two-class logits from an (batch, time, input_size) sequence."""

    def __init__(self, config: LstmConfig | None = None) -> None:
        super().__init__()
        config = config or LstmConfig()
        self.config = config
        self.lstm = nn.LSTM(
            input_size=config.input_size,
            hidden_size=config.hidden_size,
            num_layers=config.num_layers,
            batch_first=True,
            bidirectional=config.bidirectional,
        )
        width = config.hidden_size * (2 if config.bidirectional else 1)
        self.fc = nn.Linear(width, 2)

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Seed Table 4-2: weights N(0, 0.01^2), biases 0."""
        with torch.no_grad():
            for name, p in self.named_parameters():
                if "bias" in name:
                    p.zero_()
                else:
                    p.copy_(torch.randn(p.shape, generator=generator) * 0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        return self.fc(out)


def model_inputs(magnitude_m_s2: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """The network's (m, 2) inputs at MODEL_FS_HZ and their validity, from ``|a_bar|`` at fs.

    NaN (missing samples) become 0 in the inputs and False in the validity.
    """
    fs = sampling_rate_hz(fs)
    mag = np.asarray(magnitude_m_s2, dtype=float)
    if mag.ndim != 1 or mag.size < 2:
        raise ValueError(f"magnitude must be a 1-D record of >= 2 samples, got {mag.shape}")
    valid = np.isfinite(mag)
    filled = np.where(valid, mag, 0.0)
    up, down = _ratio(fs)
    if (up, down) != (1, 1):
        filled = signal.resample_poly(filled, up, down, padtype="line")
        # a model sample is valid when the input around it is: erode by a few input periods
        # (the anti-alias filter blends the zeros of a gap into its neighbours)
        margin = max(1, round(2 * fs / MODEL_FS_HZ))
        eroded = ndimage.binary_erosion(valid, iterations=margin, border_value=True)
        source = np.rint(np.arange(filled.size) * fs / MODEL_FS_HZ).astype(int)
        valid = eroded[np.clip(source, 0, valid.size - 1)]
    g = STANDARD_GRAVITY_M_S2
    x1 = filled / g
    x2 = np.gradient(filled, 1.0 / MODEL_FS_HZ) / (DERIVATIVE_SCALE_G_S * g)
    x = np.column_stack([x1, x2]).astype(np.float32)
    x[~valid] = 0.0
    return x, valid


def _ratio(fs: float) -> tuple[int, int]:
    """MODEL_FS_HZ / fs as a small up/down ratio for :func:`scipy.signal.resample_poly`."""
    f = Fraction(MODEL_FS_HZ / fs).limit_denominator(1000)
    return f.numerator, f.denominator


def windows(n: int, fs: float = MODEL_FS_HZ) -> list[tuple[int, int, int, int]]:
    """Inference windows over n samples: (read_start, read_stop, keep_start, keep_stop)."""
    core = round(WINDOW_S * fs)
    ctx = round(CONTEXT_S * fs)
    out = []
    for keep_start in range(0, n, core):
        keep_stop = min(n, keep_start + core)
        out.append((max(0, keep_start - ctx), min(n, keep_stop + ctx), keep_start, keep_stop))
    return out


@torch.no_grad()
def predict_proba_batch(
    model: SlipLSTM, records: list[np.ndarray], fss: list[float]
) -> list[np.ndarray]:
    """Sliding probability per input sample for several ``|a_bar|`` records at once.

    A window whose magnitude never reaches QUIET_BELOW_M_S2 is not run: it cannot hold
    sliding (its probability is 0), which skips the pre- and post-event stillness.
    """
    model.eval()
    pieces, owners = [], []
    prepared = []
    quiet = QUIET_BELOW_M_S2 / STANDARD_GRAVITY_M_S2
    for k, (mag, fs) in enumerate(zip(records, fss, strict=True)):
        x, valid = model_inputs(mag, fs)
        prepared.append((x, valid, mag.size, fs))
        for w in windows(x.shape[0]):
            if np.max(x[w[0] : w[1], 0], initial=0.0) < quiet:
                continue
            pieces.append(x[w[0] : w[1]])
            owners.append((k, w))
    probs = [np.zeros(p[0].shape[0], dtype=np.float32) for p in prepared]
    if pieces:
        width = max(p.shape[0] for p in pieces)
        batch = np.zeros((len(pieces), width, pieces[0].shape[1]), dtype=np.float32)
        for i, p in enumerate(pieces):
            batch[i, : p.shape[0]] = p
        # Zero padding at the end only affects the backward direction near the padded tail,
        # which every window reads as context, never keeps, except the record's last window,
        # whose padding sits past the record's end.
        logits = model(torch.from_numpy(batch))
        p_slide = torch.softmax(logits, dim=-1)[..., 1].numpy()
        for i, (k, (r0, _r1, k0, k1)) in enumerate(owners):
            probs[k][k0:k1] = p_slide[i, k0 - r0 : k1 - r0]
    out = []
    for (_x, valid, n, fs), p in zip(prepared, probs, strict=True):
        p = np.where(valid, p, 0.0)
        t_model = np.arange(p.size) / MODEL_FS_HZ
        t_in = np.arange(n) / fs
        out.append(np.interp(t_in, t_model, p).astype(np.float32))
    return out


def predict_proba(model: SlipLSTM, magnitude_m_s2: np.ndarray, fs: float) -> np.ndarray:
    """Sliding probability per sample of one ``|a_bar|`` record at ``fs``."""
    return predict_proba_batch(model, [np.asarray(magnitude_m_s2, dtype=float)], [fs])[0]


def save_model(model: SlipLSTM, path: str | Path, card: dict) -> None:
    """Write the state dict with its architecture, and ``<path>.card.json`` (the model card)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"config": asdict(model.config), "state_dict": model.state_dict()}, tmp)
    tmp.replace(path)
    card_path = path.with_suffix(".card.json")
    card_path.write_text(json.dumps(card, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    path.with_suffix(".card.md").write_text(card_markdown(card), encoding="utf-8")


def card_markdown(card: dict) -> str:
    """The model card for people: what the model is, what it saw, how well it does."""

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.1f} %"

    data, arch, train = card["data"], card["architecture"], card["training"]
    lines = [
        f"# Model card: {card['model']}",
        "",
        f"- Trained: {card['trained_at']} with torch {card['torch']} on CPU "
        f"({train['threads']} thread), `quaketag train-slip --data {data['folder']} "
        f"--epochs {train['epochs']} --seed {train['seed']}`.",
        f"- Architecture: {arch['num_layers']} LSTM layers of {arch['hidden_size']} units"
        f"{' per direction (bidirectional)' if arch['bidirectional'] else ''}, a fully "
        "connected layer and softmax over {sticking, sliding}, one output per sample.",
        f"- Inputs at {card['model_fs_hz']:.0f} Hz: " + "; ".join(card["inputs"]) + ".",
        f"- Training: Adam (lr {train['learning_rate']}), mini-batch {train['batch_size']}, "
        f"gradient L2 norm clipped at {train['clip_norm']}, weights N(0, 0.01^2), biases 0, "
        f"class weight {train['slide_weight']} on sliding, {train['windows_per_phone']} "
        f"windows of 8 s per phone per epoch.",
        f"- Decision: sliding where p > {card['threshold']} ({card['threshold_rule']}).",
        f"- Data: {data['fit_phones']} simulated phones from {len(data['train_records'])} "
        "ground motions (P-695 far-field records and stochastic ones; `bench/slip_data.py`), "
        f"threshold chosen on {', '.join(data['validation_records'])}.",
    ]
    if "test" in card:
        t = card["test"]
        lines += [
            "",
            f"## Held-out test: {t['phones']} phones, records " + ", ".join(t["records"]),
            "",
            "| part | accuracy | slip recall | precision |",
            "| --- | --- | --- | --- |",
            f"| during shaking | {pct(t['active_accuracy'])} | {pct(t['active_recall'])} "
            f"| {pct(t['active_precision'])} |",
            f"| whole records | {pct(t['accuracy'])} | {pct(t['recall'])} "
            f"| {pct(t['precision'])} |",
        ]
    lines += [
        "",
        "Limits: trained on simulated phones (SSDFM friction, the sensor model of "
        "`clients/sim/sensor.py`), not on measured ones; a phone on a table that itself "
        "slides is labelled by its motion against the table (CONTRACT §6).",
        "",
    ]
    return "\n".join(lines)


_CACHE: dict[str, SlipLSTM] = {}


def load_model(path: str | Path | None = None) -> SlipLSTM:
    """Load a saved model (default: the shipped one); cached per path."""
    path = Path(path) if path is not None else SHIPPED_MODEL
    key = str(path.resolve())
    if key not in _CACHE:
        if not path.is_file():
            raise ValueError(f"no slip model at {path}: train one with `quaketag train-slip`")
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
            model = SlipLSTM(LstmConfig(**saved["config"]))
            model.load_state_dict(saved["state_dict"])
        except (KeyError, TypeError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{path} is not a quaketag slip model: {exc}") from exc
        model.eval()
        _CACHE[key] = model
    return _CACHE[key]


def shipped_threshold(path: str | Path | None = None) -> float:
    """The decision threshold recorded in a model's card (DEFAULT_THRESHOLD if none)."""
    path = Path(path) if path is not None else SHIPPED_MODEL
    card = path.with_suffix(".card.json")
    if card.is_file():
        return float(json.loads(card.read_text(encoding="utf-8")).get("threshold", 0.5))
    return DEFAULT_THRESHOLD


def _lstm_batch(
    inputs: list[SlipInput],
    *,
    model_path: str | Path | None = None,
    threshold: float | None = None,
    dilation_s: float = 0.0,
) -> list[SlipResult]:
    """Seed §4.3.7: the LSTM's per-sample decision ``p(sliding) > threshold``, all phones'
    windows in one batch."""
    threshold = shipped_threshold(model_path) if threshold is None else float(threshold)
    if not (0.0 < threshold < 1.0) or math.isnan(threshold):
        raise ValueError(f"the lstm threshold must be in (0, 1), got {threshold}")
    model = load_model(model_path)
    probs = predict_proba_batch(model, [d.magnitude_m_s2 for d in inputs], [d.fs for d in inputs])
    out = []
    for data, p in zip(inputs, probs, strict=True):
        mask = p > threshold
        if dilation_s:
            mask = dilate_mask(mask, data.fs, dilation_s)
        notes = {
            "model": str(model_path or SHIPPED_MODEL.name),
            "threshold": threshold,
            "dilation_s": dilation_s,
            "mean_probability": round(float(p.mean()), 5),
        }
        out.append(SlipResult(mask & data.valid, None, "lstm", notes))
    return out


@register_slip_method("lstm", batch=_lstm_batch)
def _lstm_method(data: SlipInput, **params: object) -> SlipResult:
    """One phone through :func:`_lstm_batch`."""
    return _lstm_batch([data], **params)[0]
