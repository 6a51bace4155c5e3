"""Packet-loss predictors: the estimate x^_j(k) of a neighbour's standardized increment.

On every link (receiver i, sender j) the receiver keeps a small recurrent state. Each simulation
step it first asks :meth:`Predictor.predict` for the estimate of the *current* step's value given
everything seen up to the previous step; that estimate fills a lost packet (DESIGN 3, "Packet
loss") and is the expected value of the detectors (residual = received - predicted). It then
calls :meth:`Predictor.update` with the value it actually used (the received one where fresh,
else the prediction) and the ``fresh`` flags, which advances the recurrence by one step.

Two predictors:

* ``hold``: the last value used (zero-order hold).
* ``lstm``: the paper's LSTM predictor (Algorithm 1), run statefully, one cell step per
  simulation step, vectorised in numpy over all links at once. Its inputs are the value used,
  its first difference and the staleness (steps since the last fresh packet, the paper's
  t_local); it predicts the increment over the last value, x^(k) = v(k-1) + delta, so that it
  extrapolates the load ramps. It is trained by ``python train/predictor.py`` (torch); the
  weights and normalisation constants live in ``rhpc_env/control/lstm_predictor.npz``.

Shapes: ``shape`` is any leading shape of independent links, e.g. ``(B, N, N)`` dense link
arrays [batch, receiver, sender]; values carry a trailing axis of 2 (P, Q). States are immutable
(:meth:`update` returns a new one), so they can be copied, stored and spliced with
:meth:`PredictorState.where` (e.g. to reset some batch members).

Robustness: values are sanitised before use (NaN -> the current prediction, +-inf and huge
values clipped to +-``VALUE_LIMIT``) and the LSTM's normalised inputs are clipped to
``+-input_clip``, so an injection of 1e12 or inf gives finite outputs and never NaN.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_WEIGHTS = Path(__file__).with_name("lstm_predictor.npz")
"""Where :func:`make_predictor` looks for the shipped LSTM weights."""

VALUE_LIMIT = 1e30
"""Values are clipped to +-VALUE_LIMIT before they enter a state (keeps the arithmetic finite)."""

AGE_CAP = 1_000_000
"""Staleness counters saturate here (no integer overflow on endless outages)."""

N_FEATURES = 5
"""LSTM inputs per step: value (P, Q), first difference (P, Q), staleness."""

FORMAT_VERSION = 1


class PredictorError(RuntimeError):
    """The LSTM predictor's weights are missing or malformed."""


@dataclass(frozen=True, eq=False)
class PredictorState:
    """The per-link state of a predictor; every array has the leading ``shape`` of the links.

    ``last``: shape + (2,), the value used at the previous step. ``pred``: shape + (2,), the
    estimate of the current step (read-only; returned by ``predict``). ``age``: shape, int64 steps
    since the last fresh packet (0 when the last value was fresh). ``h``, ``c``: shape + (H,),
    the LSTM's hidden and cell state (None for ``hold``; views of hidden-major arrays, so
    possibly not C-contiguous). Treat states as immutable: ``update`` never writes into one.
    """

    last: np.ndarray
    pred: np.ndarray
    age: np.ndarray
    h: np.ndarray | None = None
    c: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return self.age.shape

    def where(self, mask: np.ndarray, other: PredictorState) -> PredictorState:
        """A state taking ``other`` where ``mask`` (a leading sub-shape, e.g. (B,)) is True."""
        mask = np.asarray(mask, dtype=bool)
        changes = {}
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a is None:
                continue
            m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
            out = np.where(m, b, a)
            out.flags.writeable = f.name != "pred"
            changes[f.name] = out
        return dataclasses.replace(self, **changes)


class Predictor(ABC):
    """Stateful one-step predictor of a link's 2-dim value stream (see the module docstring)."""

    name: str = ""

    @abstractmethod
    def init_state(self, shape: tuple[int, ...], x0: np.ndarray) -> PredictorState:
        """A fresh state for links of ``shape`` whose value at step 0 is ``x0`` (shape + (2,),
        broadcastable). ``predict`` of the result estimates step 1."""

    def predict(self, state: PredictorState) -> np.ndarray:
        """shape + (2,): the estimate of the current step given values up to the previous step.

        The returned array belongs to the state and is read-only; copy it to modify it.
        """
        return state.pred

    @abstractmethod
    def update(
        self, state: PredictorState, value: np.ndarray, fresh: np.ndarray
    ) -> PredictorState:
        """Advance one step with the ``value`` used this step (shape + (2,)) and ``fresh``
        (shape, bool: True where a packet arrived, False where the prediction was used)."""


def _sanitise(value: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """float64 copy of value with NaN -> fallback and everything clipped to +-VALUE_LIMIT."""
    v = np.clip(np.asarray(value, dtype=np.float64), -VALUE_LIMIT, VALUE_LIMIT)
    nan = np.isnan(v)
    if nan.any():
        v = np.where(nan, fallback, v)
    return v


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _check_shapes(shape: tuple[int, ...], value: np.ndarray, fresh: np.ndarray) -> None:
    if value.shape != shape + (2,) or fresh.shape != shape:
        raise ValueError(
            f"expected value of shape {shape + (2,)} and fresh of shape {shape}, "
            f"got {value.shape} and {fresh.shape}"
        )


def _next_age(age: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    out = np.minimum(age + 1, AGE_CAP)
    out[fresh] = 0
    return out


class HoldPredictor(Predictor):
    """Zero-order hold: the estimate is the last value used."""

    name = "hold"

    def init_state(self, shape: tuple[int, ...], x0: np.ndarray) -> PredictorState:
        shape = tuple(int(s) for s in shape)
        x = _sanitise(np.broadcast_to(x0, shape + (2,)), 0.0)
        return PredictorState(last=_readonly(x), pred=x, age=np.zeros(shape, dtype=np.int64))

    def update(
        self, state: PredictorState, value: np.ndarray, fresh: np.ndarray
    ) -> PredictorState:
        value, fresh = np.asarray(value), np.asarray(fresh, dtype=bool)
        _check_shapes(state.shape, value, fresh)
        v = _readonly(_sanitise(value, state.pred))
        return PredictorState(last=v, pred=v, age=_next_age(state.age, fresh))


@dataclass(frozen=True)
class LSTMWeights:
    """An LSTM cell with a linear head, in torch's layout, plus its input/output normalisation.

    Features u = clip([(v - v_mean) / v_std, d / d_std, min(age, age_max) / age_max], +-input_clip)
    with v the value used (2), d = v - v_prev (2) and age the staleness; the cell is torch's
    ``LSTMCell`` (gate order i, f, g, o); delta = (w_head @ h + b_head) * out_scale and the
    prediction of the next step is v + delta.
    """

    w_ih: np.ndarray  # (4H, 5)
    w_hh: np.ndarray  # (4H, H)
    b_ih: np.ndarray  # (4H,)
    b_hh: np.ndarray  # (4H,)
    w_head: np.ndarray  # (2, H)
    b_head: np.ndarray  # (2,)
    v_mean: np.ndarray  # (2,)
    v_std: np.ndarray  # (2,)
    d_std: np.ndarray  # (2,)
    out_scale: np.ndarray  # (2,)
    age_max: float = 10.0
    input_clip: float = 10.0

    @property
    def hidden(self) -> int:
        return int(self.w_hh.shape[1])

    def __post_init__(self) -> None:
        h = self.w_hh.shape[1] if self.w_hh.ndim == 2 else -1
        expected = {
            "w_ih": (4 * h, N_FEATURES), "w_hh": (4 * h, h), "b_ih": (4 * h,),
            "b_hh": (4 * h,), "w_head": (2, h), "b_head": (2,), "v_mean": (2,), "v_std": (2,),
            "d_std": (2,), "out_scale": (2,),
        }
        for name, shp in expected.items():
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if h < 1 or a.shape != shp or not np.isfinite(a).all():
                raise PredictorError(
                    f"LSTM weights: {name} must be a finite array of shape {shp}, "
                    f"got {a.shape}"
                )
            object.__setattr__(self, name, a)
        for name in ("v_std", "d_std", "out_scale"):
            if (getattr(self, name) <= 0).any():
                raise PredictorError(f"LSTM weights: {name} must be > 0")
        if not (self.age_max > 0 and self.input_clip > 0):
            raise PredictorError("LSTM weights: age_max and input_clip must be > 0")

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out["format_version"] = np.asarray(FORMAT_VERSION)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> LSTMWeights:
        version = int(arrays.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise PredictorError(
                f"LSTM weights have format version {version}, this code reads {FORMAT_VERSION}; "
                "re-run python train/predictor.py"
            )
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in arrays]
        if missing:
            raise PredictorError(f"LSTM weights lack {missing}; re-run python train/predictor.py")
        kwargs = {n: np.asarray(arrays[n]) for n in names}
        kwargs["age_max"] = float(kwargs["age_max"])
        kwargs["input_clip"] = float(kwargs["input_clip"])
        return cls(**kwargs)

    def save(self, path: str | Path) -> None:
        """Write an .npz (not atomic; the training script writes a temp file and renames it)."""
        with open(path, "wb") as fh:
            np.savez(fh, **self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> LSTMWeights:
        path = Path(path)
        if not path.is_file():
            raise PredictorError(
                f"LSTM predictor weights not found at {path}. Train them with "
                "`python train/predictor.py` (writes rhpc_env/control/lstm_predictor.npz), "
                "or use control.predictor: hold."
            )
        with np.load(path, allow_pickle=False) as data:
            return cls.from_arrays({k: data[k] for k in data.files})


class LSTMPredictor(Predictor):
    """The LSTM predictor, stateful, one cell step per :meth:`update`, vectorised in numpy.

    ``dtype`` is the precision of the cell arithmetic (float32 by default, for speed; float64
    matches torch in double to ~1e-15). Values, differences and predictions stay float64.
    """

    name = "lstm"

    def __init__(self, weights: LSTMWeights, dtype: type = np.float32) -> None:
        self.weights = w = weights
        self.dtype = np.dtype(dtype)
        hid = self._hid = w.hidden
        # Gates reordered (i, f, o, g) and the sigmoid rows pre-scaled by 1/2 so that a single
        # tanh serves all four gates: sigmoid(z) = (1 + tanh(z / 2)) / 2. One matmul per step:
        # [u, 1, h] @ [w_ih; b; w_hh] (the bias rides on a column of ones).
        order = np.concatenate([np.arange(0, 2 * hid), np.arange(3 * hid, 4 * hid),
                                np.arange(2 * hid, 3 * hid)])
        scale = np.concatenate([np.full(3 * hid, 0.5), np.ones(hid)])
        stacked = np.concatenate([w.w_ih, (w.b_ih + w.b_hh)[:, None], w.w_hh], axis=1)
        self._w = np.ascontiguousarray(stacked[order] * scale[:, None], dtype=self.dtype)
        self._wo = w.w_head.astype(self.dtype)
        self._bo = w.b_head.copy()
        self._out_scale = w.out_scale
        # Features u = clip(raw * gain + offset) with raw = [v, d, min(age, age_max)].
        self._gain = np.concatenate([1 / w.v_std, 1 / w.d_std, [1 / w.age_max]])[:, None]
        self._offset = np.concatenate([-w.v_mean / w.v_std, [0.0, 0.0, 0.0]])[:, None]
        self._scratch: dict[int, tuple[np.ndarray, ...]] = {}

    def init_state(self, shape: tuple[int, ...], x0: np.ndarray) -> PredictorState:
        shape = tuple(int(s) for s in shape)
        x = _readonly(_sanitise(np.broadcast_to(x0, shape + (2,)), 0.0))
        zeros = np.zeros(shape + (self._hid,), dtype=self.dtype)
        start = PredictorState(last=x, pred=x, age=np.zeros(shape, dtype=np.int64),
                               h=zeros, c=zeros)
        return self.update(start, x, np.ones(shape, dtype=bool))

    def update(
        self, state: PredictorState, value: np.ndarray, fresh: np.ndarray
    ) -> PredictorState:
        value, fresh = np.asarray(value), np.asarray(fresh, dtype=bool)
        shape = state.shape
        _check_shapes(shape, value, fresh)
        v = _readonly(_sanitise(value, state.pred))
        age = _next_age(state.age, fresh)
        # Internally everything is feature-major, (features, links), so that every gate is a
        # contiguous block of rows; the state keeps shape + (H,) views of those arrays.
        m, hid, nf = math.prod(shape), self._hid, N_FEATURES
        raw, x, t, tmp = self._buffers(m)
        raw[:2] = v.reshape(m, 2).T
        np.subtract(raw[:2], state.last.reshape(m, 2).T, out=raw[2:4])
        np.minimum(age.reshape(m), self.weights.age_max, out=raw[4])
        raw *= self._gain
        raw += self._offset
        clip = self.weights.input_clip
        np.clip(raw, -clip, clip, out=raw)
        x[:nf] = raw
        x[nf + 1:] = state.h.reshape(m, hid).T
        np.matmul(self._w, x, out=t)
        np.tanh(t, out=t)
        ti, tf, to, g = (t[j * hid: (j + 1) * hid] for j in range(4))
        # c = sig(f) c + sig(i) g and h = sig(o) tanh(c), with sig = (1 + t) / 2.
        hc = np.empty((2, hid, m), dtype=self.dtype)  # the new state (h, c)
        h, c = hc[0], hc[1]
        c_old = state.c.reshape(m, hid).T
        np.multiply(tf, c_old, out=c)
        c += c_old
        np.multiply(ti, g, out=tmp)
        tmp += g
        c += tmp
        c *= 0.5
        np.tanh(c, out=tmp)
        np.multiply(to, tmp, out=h)
        h += tmp
        h *= 0.5
        delta = np.matmul(self._wo, h, out=raw[:2]).T  # (m, 2), float64
        delta += self._bo
        delta *= self._out_scale
        pred = _readonly(v + delta.reshape(shape + (2,)))
        return PredictorState(last=v, pred=pred, age=age, h=h.T.reshape(shape + (hid,)),
                              c=c.T.reshape(shape + (hid,)))

    def _buffers(self, m: int) -> tuple[np.ndarray, ...]:
        """Scratch arrays reused across steps (fresh ones each step cost page faults)."""
        bufs = self._scratch.get(m)
        if bufs is None:
            nf, hid = N_FEATURES, self._hid
            x = np.empty((nf + 1 + hid, m), dtype=self.dtype)
            x[nf] = 1.0
            bufs = (np.empty((nf, m)), x, np.empty((4 * hid, m), dtype=self.dtype),
                    np.empty((hid, m), dtype=self.dtype))
            if len(self._scratch) >= 8:
                self._scratch.clear()
            self._scratch[m] = bufs
        return bufs

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_scratch": {}}


def make_predictor(
    kind: str, weights_path: str | Path | None = None, dtype: type = np.float32
) -> Predictor:
    """The predictor ``kind`` ('hold' or 'lstm', as ``ControlConfig.predictor``).

    'lstm' reads ``weights_path`` (default: the shipped ``lstm_predictor.npz``); a missing file
    raises :class:`PredictorError` telling how to train it.
    """
    if kind == "hold":
        return HoldPredictor()
    if kind == "lstm":
        path = DEFAULT_WEIGHTS if weights_path is None else weights_path
        return LSTMPredictor(LSTMWeights.load(path), dtype=dtype)
    raise ValueError(f"unknown predictor {kind!r}; allowed values are ['hold', 'lstm']")
