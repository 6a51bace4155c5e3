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
  simulation step over all links at once (compiled kernels, in chunks of links; see
  "Reproducibility" below); the simulator runs it on the
  communication graph's links only (``links``), off them the estimate is never used. Its
  inputs are the value used, its first difference and the staleness (steps since the last
  fresh packet, the paper's t_local); it predicts the increment over the last value,
  x^(k) = v(k-1) + delta, so that it extrapolates the load ramps. It is trained by
  ``python train/predictor.py`` (torch); the weights and normalisation constants live in
  ``rhpc_env/control/lstm_predictor.npz``.

Shapes: ``shape`` is any leading shape of independent links, e.g. ``(B, N, N)`` dense link
arrays [batch, receiver, sender]; values carry a trailing axis of 2 (P, Q). States are immutable
(:meth:`update` returns a new one), so they can be copied, stored and spliced with
:meth:`PredictorState.where` (e.g. to reset some batch members).

Reproducibility: the cell's arithmetic is the same on every machine and for every batch. Its
products are chains of fused multiply-adds in a fixed order (:func:`_matmul_into`, not BLAS,
whose kernels (Haswell, SkylakeX, Zen, ...) and batch-size paths round differently) and its
tanh is :func:`_tanh`, built from IEEE basic operations only (not numpy's SIMD tanh, which
rounds differently on AVX2 and older CPUs, nor the C library's). The compiled loops are not
``fastmath``, so the compiler neither reorders nor fuses their floating-point operations: a
link's prediction is bit for bit the same alone, in any batch and under any BLAS kernel or
numpy SIMD target (``tests/test_predictor.py``, and ``.ci/run``'s forced ``OPENBLAS_CORETYPE``).

Robustness: values are sanitised before use (NaN -> the current prediction, +-inf and huge
values clipped to +-``VALUE_LIMIT``) and the LSTM's normalised inputs are clipped to
``+-input_clip``, so an injection of 1e12 or inf gives finite outputs and never NaN.
"""

from __future__ import annotations

import dataclasses
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from llvmlite import ir
from numba.extending import intrinsic

from rhpc_env.arrays import readonly

DEFAULT_WEIGHTS = Path(__file__).with_name("lstm_predictor.npz")
"""Where :func:`make_predictor` looks for the shipped LSTM weights."""

VALUE_LIMIT = 1e30
"""Values are clipped to +-VALUE_LIMIT before they enter a state (keeps the arithmetic finite)."""

AGE_CAP = 1_000_000
"""Staleness counters saturate here (no integer overflow on endless outages)."""

N_FEATURES = 5
"""LSTM inputs per step: value (P, Q), first difference (P, Q), staleness."""

CHUNK = 1024
"""Links per pass of the cell (at most): a chunk's gate rows (4H x CHUNK) stay in cache between
the products, the tanh and the cell update. The result does not depend on it: every link's
arithmetic is its own."""


def _chunks(m: int) -> list[int]:
    """The widths of the chunks of m links: as few as CHUNK allows, as even as possible, and
    none within 16 links of a multiple of 256 (a chunk's rows would then lie a multiple of
    1 KiB apart and share cache sets: 1,024 links per chunk ran the kernels ~5x slower)."""
    count = max(1, -(-m // CHUNK))
    while True:
        base, extra = divmod(m, count)
        if base < 16 or 16 <= base % 256 <= 240:
            return [base + 1] * extra + [base] * (count - extra)
        count += 1


FORMAT_VERSION = 1


class PredictorError(RuntimeError):
    """The LSTM predictor's weights are missing or malformed."""


@dataclass(frozen=True, eq=False)
class PredictorState:
    """The per-link state of a predictor; every array has the leading ``shape`` of the links.

    ``last``: shape + (2,), the value used at the previous step. ``pred``: shape + (2,), the
    estimate of the current step (read-only; returned by ``predict``). ``age``: shape, int64 steps
    since the last fresh packet (0 when the last value was fresh). ``h``, ``c``: shape + (H,),
    the LSTM's hidden and cell state (None for ``hold``). Treat states as immutable: ``update``
    never writes into one.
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


@numba.njit(cache=True)
def _link_step(value, fallback, age, fresh, k, v, new_age):  # pragma: no cover (compiled)
    """The per-link bookkeeping of an update, link k of flat arrays (value, fallback, v (L, 2);
    age, fresh, new_age (L,)): the value used, clipped to +-VALUE_LIMIT with NaN -> the fallback
    (not clipped), and the staleness min(age + 1, AGE_CAP), 0 where fresh."""
    for m in range(2):
        x = value[k, m]
        v[k, m] = fallback[k, m] if x != x else min(max(x, -VALUE_LIMIT), VALUE_LIMIT)
    new_age[k] = 0 if fresh[k] else min(age[k] + 1, AGE_CAP)


@numba.njit(cache=True)
def _step_links(value, fallback, age, fresh):  # pragma: no cover (compiled)
    """:func:`_link_step` on every link of value, fallback (shape + (2,)) and age, fresh
    (shape): the values used and the new staleness, of those shapes."""
    v = np.empty(value.shape)
    new_age = np.empty(age.shape, dtype=np.int64)
    value2, fallback2, v2 = value.reshape(-1, 2), fallback.reshape(-1, 2), v.reshape(-1, 2)
    age1, fresh1, new_age1 = age.reshape(-1), fresh.reshape(-1), new_age.reshape(-1)
    for k in range(age1.shape[0]):
        _link_step(value2, fallback2, age1, fresh1, k, v2, new_age1)
    return v, new_age


@numba.njit(cache=True)
def _lstm_start(value, fallback, age, fresh, h_old):  # pragma: no cover (compiled)
    """The bookkeeping of an LSTM update in one call: :func:`_step_links` (the values used v
    and the staleness), the estimate v everywhere (the recurrent links overwrite theirs) and
    zero h, c like h_old."""
    v, new_age = _step_links(value, fallback, age, fresh)
    return v, new_age, v.copy(), np.zeros_like(h_old), np.zeros_like(h_old)


@intrinsic
def _fma(typingctx, a, b, c):  # pragma: no cover (compiled)
    """a * b + c rounded once (LLVM's fma), all of one float type."""
    sig = a(a, a, a)

    def codegen(context, builder, signature, args):
        ty = context.get_value_type(signature.return_type)
        fn = builder.module.declare_intrinsic("llvm.fma", [ty], ir.FunctionType(ty, [ty] * 3))
        return builder.call(fn, args)

    return sig, codegen


@numba.njit(cache=True)
def _matmul_into(w, u, out):  # pragma: no cover (compiled)
    """out = w @ u (w (M, K), u (K, n), out (M, n)) in the cell's dtype, each entry a chain of
    fused multiply-adds over k in order from 0, whatever n (the loop over a row's n entries
    vectorises; each entry's chain stays in order)."""
    for i in range(out.shape[0]):
        for k in range(out.shape[1]):
            out[i, k] = 0.0
        for f in range(u.shape[0]):
            wf = w[i, f]
            for k in range(out.shape[1]):
                out[i, k] = _fma(wf, u[f, k], out[i, k])


LN2_HI = 6.93147180369123816490e-01
"""ln 2's leading bits (its last 32 bits zero, so n * LN2_HI is exact for |n| < 2**20)."""
LN2_LO = 1.90821492927058770002e-10
"""ln 2 - LN2_HI."""
_INV_FACTORIAL = (
    1.0,
    0.5,
    0.16666666666666666,
    0.041666666666666664,
    0.008333333333333333,
    0.001388888888888889,
    0.0001984126984126984,
    2.48015873015873e-05,
    2.7557319223985893e-06,
    2.755731922398589e-07,
    2.505210838544172e-08,
    2.08767569878681e-09,
    1.6059043836821613e-10,
)
"""1 / k! for k = 1 .. 13: the Taylor coefficients of expm1; the first omitted term on
|r| <= ln(2) / 2 is below 4e-18 of the sum."""


@numba.njit(cache=True, inline="always", error_model="numpy")
def _pow2(n):  # pragma: no cover (compiled)
    """2**n for a whole n in [0, 63], exactly, by the bits of n (selects, no table, so that the
    loops around it vectorise)."""
    scale = 1.0
    for bit in (32.0, 16.0, 8.0, 4.0, 2.0, 1.0):
        take = n >= bit
        n = n - bit if take else n
        scale = scale * (2.0 ** bit) if take else scale
    return scale


@numba.njit(cache=True, inline="always", error_model="numpy")
def _tanh(x):  # pragma: no cover (compiled)
    """tanh(x) in float64 to about 1e-15 relative, from IEEE basic operations only, so that it
    gives the same bits on every CPU, and without branches, so that its loops vectorise:
    tanh|x| = e / (e + 2) with e = expm1(2|x|) = 2**n expm1(r) + (2**n - 1), 2|x| = n ln 2 + r
    (Cody-Waite, |r| <= ln(2) / 2) and expm1(r) by its Taylor series (Horner); 2|x| is capped
    at 44 (tanh = 1 in float64 from |x| = 19.1 on); NaN stays NaN. ``error_model="numpy"``
    drops numba's division check (which stops vectorisation), not any rounding."""
    y = 2.0 * abs(x)
    y = y if y < 44.0 else 44.0  # NaN -> 44 too (replaced below)
    n = np.floor(y * 1.4426950408889634 + 0.5)
    r = (y - n * LN2_HI) - n * LN2_LO
    c = _INV_FACTORIAL
    p = c[12]
    for k in range(11, -1, -1):
        p = p * r + c[k]
    scale = _pow2(n)
    e = scale * (p * r) + (scale - 1.0)
    t = e / (e + 2.0)
    t = -t if x < 0 else t
    return x if x != x else t


@numba.njit(cache=True, error_model="numpy")
def _tanh_into(z, out):  # pragma: no cover (compiled)
    """out = tanh(z) elementwise (2-D arrays of one shape, not the same array: the compiler's
    check that they do not overlap would fail and the loop run unvectorised, ~5x slower; see
    :func:`_tanh_in_place`), computed in float64 by :func:`_tanh` and rounded once to out's
    dtype."""
    for i in range(z.shape[0]):
        for k in range(z.shape[1]):
            out[i, k] = _tanh(np.float64(z[i, k]))


@numba.njit(cache=True, error_model="numpy")
def _tanh_in_place(z):  # pragma: no cover (compiled)
    """z = tanh(z) elementwise (2-D), as :func:`_tanh_into`."""
    for i in range(z.shape[0]):
        for k in range(z.shape[1]):
            z[i, k] = _tanh(np.float64(z[i, k]))


@numba.njit(cache=True)
def _lstm_inputs(v, last, age, gain, offset, age_max, clip, h_old, cells, c0,
                 u):  # pragma: no cover (compiled)
    """The cell inputs u (5 + 1 + H, n) of the links cells[c0 .. c0 + n] (n = u.shape[1];
    flat link indices into v, last (L, 2), age (L,), h_old (L, H)) =
    [clip([v, v - last, min(age, age_max)] * gain + offset, +-clip) (computed in float64), 1,
    h_old] in the cell's dtype (hidden-major: each input a contiguous row)."""
    n, hid = u.shape[1], h_old.shape[-1]
    for k in range(n):
        f = cells[c0 + k]
        for m in range(2):
            x = v[f, m] * gain[m] + offset[m]
            u[m, k] = min(max(x, -clip), clip)
            d = v[f, m] - last[f, m]
            u[2 + m, k] = min(max(d * gain[2 + m] + offset[2 + m], -clip), clip)
        x = min(float(age[f]), age_max) * gain[4] + offset[4]
        u[4, k] = min(max(x, -clip), clip)
        u[N_FEATURES, k] = 1.0  # the bias rides on a row of ones
        for j in range(hid):
            u[N_FEATURES + 1 + j, k] = h_old[f, j]


@numba.njit(cache=True)
def _lstm_cell(t, c_old, cells, c0, c):  # pragma: no cover (compiled)
    """c = sig(f) c_old + sig(i) g with sig = (1 + tanh) / 2, in the cell's dtype, for the n
    links cells[c0 .. c0 + n] of a chunk: from its gate rows t = tanh(z) (4H, n) ordered
    (i, f, o, g) and c_old (L, H), c (H, n) = ((tf c + c) + (ti g + g)) / 2."""
    hid, n = c.shape
    for j in range(hid):
        for k in range(n):
            ti, tf, g = t[j, k], t[hid + j, k], t[3 * hid + j, k]
            co = c_old[cells[c0 + k], j]
            c[j, k] = ((tf * co + co) + (ti * g + g)) * 0.5


@numba.njit(cache=True)
def _lstm_output(t, c, tanh_c, cells, c0, w_head, b_head, out_scale, v, h_new, c_new, h, head,
                 pred):  # pragma: no cover (compiled)
    """The chunk's new state at links cells[c0 ..]: h = sig(o) tanh(c) = (to tanh(c) + tanh(c))
    / 2 in the cell's dtype (into the scratch h (H, n) and h_new) and c (into c_new; both
    (L, H)); then the prediction x^ = v + (w_head h + b_head) * out_scale (float64, into pred,
    (L, 2)), with w_head h in the cell's dtype (into the scratch head (2, n))."""
    hid, n = c.shape
    for j in range(hid):
        for k in range(n):
            tc = tanh_c[j, k]
            h[j, k] = (t[2 * hid + j, k] * tc + tc) * 0.5
    for k in range(n):
        f = cells[c0 + k]
        for j in range(hid):
            h_new[f, j] = h[j, k]
            c_new[f, j] = c[j, k]
    _matmul_into(w_head, h, head)
    for k in range(n):
        f = cells[c0 + k]
        for m in range(2):
            pred[f, m] = v[f, m] + (np.float64(head[m, k]) + b_head[m]) * out_scale[m]


def _used_values(
    state: PredictorState, value: np.ndarray, fresh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The arguments of :func:`_step_links` (C-contiguous, shapes checked)."""
    value = np.ascontiguousarray(value, dtype=np.float64)
    fresh = np.ascontiguousarray(fresh, dtype=bool)
    _check_shapes(state.shape, value, fresh)
    return (value, np.ascontiguousarray(state.pred, dtype=np.float64),
            np.ascontiguousarray(state.age, dtype=np.int64), fresh)


def _initial_values(shape: tuple[int, ...], x0: np.ndarray) -> np.ndarray:
    """x0 broadcast to shape + (2,), sanitised (NaN -> 0), read-only."""
    x = np.ascontiguousarray(np.broadcast_to(np.asarray(x0, dtype=np.float64), shape + (2,)))
    v, _ = _step_links(x, _readonly(np.zeros(shape + (2,))), np.zeros(shape, dtype=np.int64),
                       np.ones(shape, dtype=bool))
    return _readonly(v)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _check_shapes(shape: tuple[int, ...], value: np.ndarray, fresh: np.ndarray) -> None:
    if value.shape != shape + (2,) or fresh.shape != shape:
        raise ValueError(
            f"expected value of shape {shape + (2,)} and fresh of shape {shape}, "
            f"got {value.shape} and {fresh.shape}"
        )


class HoldPredictor(Predictor):
    """Zero-order hold: the estimate is the last value used."""

    name = "hold"

    def init_state(self, shape: tuple[int, ...], x0: np.ndarray) -> PredictorState:
        shape = tuple(int(s) for s in shape)
        x = _initial_values(shape, x0)
        return PredictorState(last=x, pred=x, age=np.zeros(shape, dtype=np.int64))

    def update(
        self, state: PredictorState, value: np.ndarray, fresh: np.ndarray
    ) -> PredictorState:
        v, age = _step_links(*_used_values(state, value, fresh))
        v = _readonly(v)
        return PredictorState(last=v, pred=v, age=age)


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
    """The LSTM predictor, stateful, one cell step per :meth:`update`, over all links at once.

    ``dtype`` is the precision of the cell arithmetic (float32 by default, for speed; float64
    matches torch in double to ~1e-15). Values, differences and predictions stay float64.
    ``links``: a bool mask of the trailing dims of the state shapes (e.g. the communication
    graph's adjacency (N, N) for states (B, N, N)), the links on which the recurrence runs;
    elsewhere the predictor holds (the estimate is the last value used, h = c = 0). None: every
    link. A link's arithmetic does not depend on the others, so the mask changes nothing on the
    links it keeps.
    """

    name = "lstm"

    def __init__(self, weights: LSTMWeights, dtype: type = np.float32,
                 links: np.ndarray | None = None) -> None:
        self.weights = w = weights
        self.dtype = np.dtype(dtype)
        self.links = None if links is None else readonly(np.array(links, dtype=bool))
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
        self._gain = np.concatenate([1 / w.v_std, 1 / w.d_std, [1 / w.age_max]])
        self._offset = np.concatenate([-w.v_mean / w.v_std, [0.0, 0.0, 0.0]])
        self._local = threading.local()  # per-thread scratch: envs may step in several threads
        self._cells: dict[tuple[int, ...], np.ndarray] = {}

    def init_state(self, shape: tuple[int, ...], x0: np.ndarray) -> PredictorState:
        shape = tuple(int(s) for s in shape)
        x = _initial_values(shape, x0)
        zeros = np.zeros(shape + (self._hid,), dtype=self.dtype)
        start = PredictorState(last=x, pred=x, age=np.zeros(shape, dtype=np.int64),
                               h=zeros, c=zeros)
        return self.update(start, x, np.ones(shape, dtype=bool))

    def update(
        self, state: PredictorState, value: np.ndarray, fresh: np.ndarray
    ) -> PredictorState:
        # The links go through the cell a chunk at a time, hidden-major within a chunk (each
        # gate a contiguous row) and its gate rows staying in cache.
        w = self.weights
        h_old, c_old = (np.ascontiguousarray(a).reshape(-1, self._hid) for a in (state.h, state.c))
        # off the recurrent links the estimate is the value used (hold) and h = c = 0
        v, new_age, new_pred, h_new, c_new = _lstm_start(
            *_used_values(state, value, fresh), h_old)
        last = np.ascontiguousarray(state.last, dtype=np.float64).reshape(-1, 2)
        cells = self._recurrent_links(new_age.shape)
        v2, age1, pred2 = v.reshape(-1, 2), new_age.reshape(-1), new_pred.reshape(-1, 2)
        for c0, (u, t, c, tanh_c, h, head) in self._chunk_buffers(len(cells)):
            _lstm_inputs(v2, last, age1, self._gain, self._offset, w.age_max, w.input_clip,
                         h_old, cells, c0, u)
            _matmul_into(self._w, u, t)
            _tanh_in_place(t)
            _lstm_cell(t, c_old, cells, c0, c)
            _tanh_into(c, tanh_c)
            _lstm_output(t, c, tanh_c, cells, c0, self._wo, self._bo, self._out_scale, v2,
                         h_new, c_new, h, head, pred2)
        shape = new_age.shape + (self._hid,)
        return PredictorState(last=_readonly(v), pred=_readonly(new_pred), age=new_age,
                              h=h_new.reshape(shape), c=c_new.reshape(shape))

    def _recurrent_links(self, shape: tuple[int, ...]) -> np.ndarray:
        """Flat indices of the links of ``shape`` on which the recurrence runs (cached)."""
        def build() -> np.ndarray:
            if self.links is None:
                return readonly(np.arange(int(np.prod(shape)), dtype=np.int64))
            if self.links.shape != shape[len(shape) - self.links.ndim:]:
                raise ValueError(f"links mask of shape {self.links.shape} does not fit "
                                 f"states of shape {shape}")
            return readonly(np.flatnonzero(np.broadcast_to(self.links, shape)).astype(np.int64))

        return _memo(self._cells, shape, build)

    def _chunk_buffers(self, m: int) -> list[tuple[int, tuple[np.ndarray, ...]]]:
        """For m links, each chunk's first link and its scratch arrays, reused across steps
        (fresh ones each step cost page faults): the cell inputs, the gate rows, c, tanh(c), h
        and the head's output, C-contiguous blocks of the chunk's width. The buffers are the
        calling thread's own, so that envs sharing this predictor may step in parallel threads."""
        def build() -> list[tuple[int, tuple[np.ndarray, ...]]]:
            widths = _chunks(m)
            rows = (N_FEATURES + 1 + self._hid, 4 * self._hid, self._hid, self._hid, self._hid, 2)
            full = [np.empty(r * widths[0], dtype=self.dtype) for r in rows]
            chunks, c0 = [], 0
            for n in widths:
                blocks = tuple(a[: r * n].reshape(r, n) for a, r in zip(full, rows, strict=True))
                chunks.append((c0, blocks))
                c0 += n
            return chunks

        return _memo(self._local.__dict__.setdefault("scratch", {}), m, build)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_local": None, "_cells": {}}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _local=threading.local())


def _memo(cache: dict, key, build):
    """``cache[key]``, built by ``build()`` on a miss; the cache holds at most 8 entries (a
    process steps a few batch shapes; an env that keeps changing shape does not grow it)."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= 8:
            cache.clear()
        cache[key] = value = build()
    return value


def make_predictor(
    kind: str, weights_path: str | Path | None = None, dtype: type = np.float32,
    links: np.ndarray | None = None,
) -> Predictor:
    """The predictor ``kind`` ('hold' or 'lstm', as ``ControlConfig.predictor``).

    'lstm' reads ``weights_path`` (default: the shipped ``lstm_predictor.npz``); a missing file
    raises :class:`PredictorError` telling how to train it. ``links``: the LSTM's recurrent
    links (see :class:`LSTMPredictor`).
    """
    if kind == "hold":
        return HoldPredictor()
    if kind == "lstm":
        path = DEFAULT_WEIGHTS if weights_path is None else weights_path
        return LSTMPredictor(LSTMWeights.load(path), dtype=dtype, links=links)
    raise ValueError(f"unknown predictor {kind!r}; allowed values are ['hold', 'lstm']")
