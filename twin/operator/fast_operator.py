"""A streaming path for the operator: the same weights in numpy, without framework overhead.

``FastOperator.from_model(read_model(path))`` (numpy only: no torch) or
``FastOperator.from_operator(op)`` (a torch ``BSplineOperator``) prepares the weights once
(transposed, contiguous, in ``float32`` by default) and runs the network as a handful of BLAS
calls and in-place ufuncs: at batch 1 this is several times faster than eager torch. A forward
is registered per architecture in ``FORWARDS``, keyed like
``twin.operator.architectures.ARCHITECTURES``, and reads the weights by their ``state_dict``
names; a network it cannot run raises ``NoFastPathError`` (``TorchPointOperator`` runs it).

Exact rewrites that save work (no change to the function, only to rounding):

- ``silu(x) = x sigmoid(x) = y (1 + tanh y)`` with ``y = x / 2``; the halving is folded into the
  layer that feeds the SiLU (a power of two, so exact), which leaves three ufuncs per SiLU and
  no overflow for large ``|x|``; likewise ``sigmoid(a) = (1 + tanh(a / 2)) / 2`` in the GRU;
- the input scale ``1 / in_std`` is folded into the first layer, the output scale into the last;
- the GRU's input is the same state at every step, so its input projection is computed once;
- control points are ``[x0, x0 + D]`` with offsets ``D``, and the design matrix's rows sum to
  one (clamped knots, partition of unity), so the sampled trajectory is ``x0 + B[:, 1:] D``:
  it starts exactly at x0, and the offsets stay in the compute precision while ``x0`` is added
  in the caller's (float64 in, float64 out).

One state (batch 1, the streaming case) of a ResMLP runs through a compiled forward where the
extension is built (``twin/operator/_resmlp.c``, ``COMPILED``): the same matrices, packed, in
one call instead of a few dozen numpy ones, and ``trajectory`` samples its spline there too,
through the design matrix's band (a cubic B-spline's sample depends on 4 control points, so 4
terms per value instead of l - 1); ``compiled=False`` keeps the numpy forward
(``bench/bench_inference.py`` times both).

A model with an expert (``BSplineOperator.with_expert``) exports both networks: each state is
answered by the expert when it lies inside the expert's box, by the operator's own network
otherwise (``inside_expert``), on the same basis.

For big batches torch's batched kernels can be faster: ``predict_batch`` picks the route by
batch size (``TORCH_MIN_BATCH``, chosen by ``bench/bench_inference.py``).

This module does not import torch; ``from_operator`` (through the architectures it looks up),
``predict_torch``, the torch route of ``predict_batch``, ``TorchPointOperator`` and
``torch_agreement`` do, when called.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from twin.errors import ConfigError, DataError
from twin.operator.bspline import BSplineBasis
from twin.operator.model_file import EXPERT_BOX, expert_weights

try:  # the compiled batch-1 ResMLP forward (twin/operator/_resmlp.c), built at install
    from twin.operator import _resmlp
except ImportError:  # no C compiler at install: the numpy forward runs at every batch
    _resmlp = None

if TYPE_CHECKING:
    from twin.operator.model_file import ModelFile
    from twin.operator.spline_operator import BSplineOperator

STATE = 12

#: Weights by ``state_dict`` name (numpy arrays).
Weights = Mapping[str, np.ndarray]

#: A numpy forward: x0 (N, 12) in the compute dtype -> scaled offsets D (N, l - 1, 12), so that
#: the control points are ``[x0, x0 + D]``.
Forward = Callable[[np.ndarray], np.ndarray]


class Net(NamedTuple):
    """A network's weights (its own ``state_dict`` names, without the operator's ``net.``),
    the control points l of the operator and the points it emits (l - 1 when pinned)."""

    weights: Weights
    n_ctrl: int
    n_out: int


class Scales(NamedTuple):
    """The operator's normalisation (12,) each, float64: input mean and std, output scale."""

    in_mean: np.ndarray
    in_std: np.ndarray
    out_scale: np.ndarray


#: An exporter: (network, normalisation, compute dtype) -> Forward.
Exporter = Callable[[Net, Scales, np.dtype], Forward]

#: Batches at least this large go through torch (inference_mode) in ``predict_batch``.
TORCH_MIN_BATCH = 256


class NoFastPathError(ConfigError):
    """The network has no numpy forward (an architecture or layout ``FORWARDS`` lacks)."""


def _layer(weights: Weights, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """The linear layer ``prefix`` as (W (out, in), b (out,)) in float64."""
    w = np.asarray(weights[prefix + ".weight"], dtype=np.float64)
    b = np.asarray(weights[prefix + ".bias"], dtype=np.float64)
    if w.ndim != 2 or b.shape != w.shape[:1]:
        raise ValueError(f"layer {prefix} has shapes {w.shape} and {b.shape}")
    return w, b


def _sequence(weights: Weights, prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The linear layers of the ``nn.Sequential`` ``prefix``, in order (activations between)."""
    head = prefix + "."
    idx = sorted(
        int(k[len(head) : -len(".weight")])
        for k in weights
        if k.startswith(head) and k.endswith(".weight") and k[len(head) : -7].isdigit()
    )
    if not idx:
        raise KeyError(f"{prefix}.0.weight")
    return [_layer(weights, f"{prefix}.{i}") for i in idx]


def _affine(
    layer: tuple[np.ndarray, np.ndarray],
    dtype: np.dtype,
    *,
    factor: float = 1.0,
    in_std: np.ndarray | None = None,
    out_mul: np.ndarray | None = None,
    rows: slice = slice(None),
) -> tuple[np.ndarray, np.ndarray]:
    """A linear layer (W, b) as (W^T (in, out), b (out,)) in ``dtype``, scales folded in
    (float64): ``y = factor * out_mul * (W (x / in_std) + b)``; ``rows`` selects outputs."""
    w, b = layer[0][rows], layer[1][rows]
    if in_std is not None:
        w = w / in_std
    if out_mul is not None:
        w, b = w * out_mul[:, None], b * out_mul
    return np.ascontiguousarray((factor * w).T, dtype=dtype), np.ascontiguousarray(
        factor * b, dtype=dtype
    )


def _silu_half(y: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``silu(2 y)`` into ``out``: ``y + y tanh y`` (y is the halved pre-activation); array
    with array, no scalar, which numpy runs with the least overhead per call."""
    np.tanh(y, out=out)
    np.multiply(out, y, out=out)
    np.add(out, y, out=out)
    return out


#: The value of the halved residual stream's extra, constant column (see ``_export_resmlp``)
#: and what ``_silu_half`` makes of it.
_ONE = 1.0
_SILU_ONE = 1.0 + float(np.tanh(_ONE))


def _augment(w_t: np.ndarray, b: np.ndarray, keep: float) -> np.ndarray:
    """A layer W^T (in, out), b (out,) acting on the stream with its constant column: the
    matrix (in + 1, out + 1) whose last row carries the bias (divided by what the SiLU made of
    the constant) and whose last column writes ``keep`` into the constant column of the
    output (1 / _SILU_ONE restores the constant, 0 adds nothing to it)."""
    n_in, n_out = w_t.shape
    aug = np.zeros((n_in + 1, n_out + 1))
    aug[:n_in, :n_out] = w_t
    aug[n_in, :n_out] = b / _SILU_ONE
    aug[n_in, n_out] = keep
    return aug


class _ResMLPMatrices(NamedTuple):
    """The ResMLP's layers as the fast paths run them (see ``_export_resmlp``), in the compute
    dtype: lift (12, W + 1), its bias (W + 1,), per block (fc1, fc2) (W + 1, W + 1) each, and
    the read-out (W + 1, points x 12); W + 1 counts the stream's constant column."""

    lift_w: np.ndarray
    lift_b: np.ndarray
    blocks: list[tuple[np.ndarray, np.ndarray]]
    out_w: np.ndarray


def _resmlp_matrices(net: Net, scales: Scales, dtype: np.dtype) -> _ResMLPMatrices:
    """ResMLP: the residual stream is carried halved, so every SiLU is three ufuncs; it also
    carries one extra column holding the constant ``_ONE``, so that every bias rides in its
    layer's matrix (one BLAS call per layer, no separate addition). The input mean is folded
    into the lifting layer's bias."""
    w, p = net.weights, net.n_out
    f64 = np.dtype(np.float64)
    lift_w, lift_b = _affine(_layer(w, "lift"), f64, factor=0.5, in_std=scales.in_std)
    lift_b = lift_b - scales.in_mean @ lift_w  # (x0 - mean) W = x0 W - mean W
    lift_w = np.ascontiguousarray(np.pad(lift_w, ((0, 0), (0, 1))), dtype=dtype)
    lift_b = np.append(lift_b, _ONE).astype(dtype)
    n_blocks = len({k.split(".")[1] for k in w if k.startswith("blocks.")})

    def block_layer(name: str, keep: float) -> np.ndarray:
        aug = _augment(*_affine(_layer(w, name), f64, factor=0.5), keep)
        return np.ascontiguousarray(aug, dtype=dtype)

    blocks = [
        (block_layer(f"blocks.{i}.fc1", 1.0 / _SILU_ONE), block_layer(f"blocks.{i}.fc2", 0.0))
        for i in range(n_blocks)
    ]
    out_w, out_b = _affine(_layer(w, "out"), f64, out_mul=np.tile(scales.out_scale, p))
    w_out = np.ascontiguousarray(_augment(out_w, out_b, 0.0)[:, :-1], dtype=dtype)
    return _ResMLPMatrices(lift_w, lift_b, blocks, w_out)


def _export_resmlp(net: Net, scales: Scales, dtype: np.dtype) -> Forward:
    """ResMLP in numpy: one BLAS call per layer (``_resmlp_matrices``), SiLUs in place."""
    lift_w, lift_b, blocks, w_out = _resmlp_matrices(net, scales, dtype)
    p = net.n_out

    def forward(x0: np.ndarray) -> np.ndarray:
        h = np.matmul(x0, lift_w)  # the stream, halved, and its constant column
        h += lift_b
        a = np.empty_like(h)
        u = np.empty_like(h)
        for w1, w2 in blocks:  # np.dot: the same BLAS call as matmul, less overhead
            np.dot(_silu_half(h, a), w1, out=u)  # biases in the matrices' last rows
            np.dot(_silu_half(u, a), w2, out=u)
            np.add(h, u, out=h)
        d = np.dot(_silu_half(h, a), w_out)
        return d.reshape(x0.shape[0], p, STATE)

    return forward


def _padded_rows(m: np.ndarray, align: int) -> np.ndarray:
    """m (rows, cols) with zero columns appended up to a multiple of ``align``."""
    return np.pad(m, ((0, 0), (0, -m.shape[1] % align)))


def _aligned(a: np.ndarray, align: int) -> np.ndarray:
    """A float32 copy of a whose first byte lies on an ``align``-byte boundary: with rows padded
    to 8 floats, no 32-byte vector load of the packed matrices then straddles a cache line (a
    16-byte offset, which the allocator may give, costs the compiled forward about 15 %)."""
    a = np.asarray(a, dtype=np.float32)
    buf = np.empty(a.nbytes + align, np.uint8)
    start = -buf.ctypes.data % align
    out = buf[start : start + a.nbytes].view(np.float32)
    out[:] = a.ravel()
    return out


def _compile_resmlp(net: Net, scales: Scales, dtype: np.dtype) -> Forward | None:
    """ResMLP for one state in C (``twin/operator/_resmlp.c``): the same matrices as the numpy
    forward, packed into one float32 array with rows padded for vector loads; None where the
    extension is not built or the compute dtype is not float32."""
    if _resmlp is None or dtype != np.float32:
        return None
    m = _resmlp_matrices(net, scales, dtype)
    layers = [m.lift_w, m.lift_b[None], *(w for pair in m.blocks for w in pair), m.out_w]
    packed = _aligned(
        np.concatenate([_padded_rows(w, _resmlp.STRIDE_ALIGN).ravel() for w in layers]), 64
    )
    width, n_blocks, n_out = m.lift_w.shape[1], len(m.blocks), m.out_w.shape[1]
    run, shape = _resmlp.resmlp, (1, net.n_out, STATE)

    def forward(x0: np.ndarray) -> np.ndarray:
        d = np.empty(n_out, np.float32)
        run(packed, width, n_blocks, n_out, np.ascontiguousarray(x0, np.float32), d)
        return d.reshape(shape)

    return forward


def _mlp(
    layers: list[tuple[np.ndarray, np.ndarray]],
    dtype: np.dtype,
    in_std: np.ndarray | None,
    out_mul: np.ndarray,
    last_rows: slice = slice(None),
) -> Callable[[np.ndarray], np.ndarray]:
    """Linear-SiLU-...-Linear on (M, in) -> (M, out): hidden layers halved, scales folded."""
    mats = []
    for i, layer in enumerate(layers):
        last = i == len(layers) - 1
        mats.append(
            _affine(
                layer,
                dtype,
                factor=1.0 if last else 0.5,
                in_std=in_std if i == 0 else None,
                out_mul=out_mul if last else None,
                rows=last_rows if last else slice(None),
            )
        )

    def run(x: np.ndarray) -> np.ndarray:
        y = np.matmul(x, mats[0][0])
        y += mats[0][1]
        a = np.empty_like(y)
        for w, b in mats[1:]:
            y = np.matmul(_silu_half(y, a), w)
            y += b
            if y.shape != a.shape:
                a = np.empty_like(y)
        return y

    return run


def _export_fcnn(net: Net, scales: Scales, dtype: np.dtype) -> Forward:
    """FCNN: the stack; only the rows of the emitted points that are kept are computed."""
    p = net.n_out
    layers = _sequence(net.weights, "net")
    emitted = layers[-1][0].shape[0] // STATE  # it always emits its n_ctrl points
    mean = scales.in_mean.astype(dtype)
    rows = slice((emitted - p) * STATE, None)
    run = _mlp(layers, dtype, scales.in_std, np.tile(scales.out_scale, p), rows)

    def forward(x0: np.ndarray) -> np.ndarray:
        return run(x0 - mean).reshape(x0.shape[0], p, STATE)

    return forward


#: The GRU weights the fast path handles: one unidirectional layer with both biases.
_GRU_KEYS = frozenset(f"gru.{k}_l0" for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))


def _export_gru(net: Net, scales: Scales, dtype: np.dtype) -> Forward:
    """GRU decoder, PyTorch's equations (gates r, z, n; biases b_ih, b_hh):

    ``r = s(W_ir x + b_ir + W_hr h + b_hr)``, ``z = s(W_iz x + b_iz + W_hz h + b_hz)``,
    ``n = tanh(W_in x + b_in + r (W_hn h + b_hn))``, ``h' = (1 - z) n + z h``, h_0 = 0;
    the head runs on every kept step at once.
    """
    w = net.weights
    if {k for k in w if k.startswith("gru.")} != _GRU_KEYS:
        raise NoFastPathError("the fast GRU handles one unidirectional layer with biases")
    steps, p = net.n_ctrl, net.n_out
    mean = scales.in_mean.astype(dtype)
    w_ih = np.asarray(w["gru.weight_ih_l0"], np.float64) / scales.in_std  # (3H, 12), r|z|n
    w_hh = np.asarray(w["gru.weight_hh_l0"], np.float64)  # (3H, H)
    b_ih = np.asarray(w["gru.bias_ih_l0"], np.float64)
    b_hh = np.asarray(w["gru.bias_hh_l0"], np.float64)
    hid = w_hh.shape[1]
    if w_hh.shape != (3 * hid, hid) or w_ih.shape[0] != 3 * hid:
        raise ValueError(f"GRU weights of shapes {w_ih.shape} and {w_hh.shape}")
    # r, z: sigmoid(a) = (1 + tanh(a / 2)) / 2, both biases merged; n: its hidden part halved,
    # so that r * (W_hn h + b_hn) = (1 + tanh_r) * [(W_hn h + b_hn) / 2]
    rz, n = slice(0, 2 * hid), slice(2 * hid, 3 * hid)
    gi_w = np.concatenate([0.5 * w_ih[rz], w_ih[n]])
    gi_b = np.concatenate([0.5 * (b_ih[rz] + b_hh[rz]), b_ih[n]])
    gh_w = 0.5 * w_hh
    b_hn = 0.5 * b_hh[n]
    gi_wt, gi_b = np.ascontiguousarray(gi_w.T, dtype), gi_b.astype(dtype)
    gh_wt, b_hn = np.ascontiguousarray(gh_w.T, dtype), b_hn.astype(dtype)
    head = _mlp(_sequence(w, "head"), dtype, None, scales.out_scale)
    first = steps - p  # steps whose point is dropped (their state still feeds the recurrence)

    def forward(x0: np.ndarray) -> np.ndarray:
        m = x0.shape[0]
        gi = np.matmul(x0 - mean, gi_wt)
        gi += gi_b
        gi_rz, gi_n = gi[:, : 2 * hid], gi[:, 2 * hid :]
        hs = np.empty((steps, m, hid), dtype)  # step-major: every step's state is contiguous
        gh = np.empty((m, 3 * hid), dtype)
        gh_rz, gh_n = gh[:, : 2 * hid], gh[:, 2 * hid :]
        tr, tz = gh[:, :hid], gh[:, hid : 2 * hid]
        d = np.empty((m, hid), dtype)
        h = np.zeros((m, hid), dtype)
        for k in range(steps):
            np.matmul(h, gh_wt, out=gh)
            gh_rz += gi_rz
            np.tanh(gh_rz, out=gh_rz)  # tr, tz: tanh of the halved gate pre-activations
            gh_n += b_hn
            tr += 1.0
            gh_n *= tr  # r (W_hn h + b_hn)
            gh_n += gi_n
            cand = np.tanh(gh_n, out=gh_n)
            # h' = (1 - z) n + z h = ((h + n) + tanh_z (h - n)) / 2
            np.subtract(h, cand, out=d)
            d *= tz
            d += h
            d += cand
            h = hs[k]
            np.multiply(d, 0.5, out=h)
        out = head(hs[first:].reshape(p * m, hid)).reshape(p, m, STATE)
        return np.ascontiguousarray(out.transpose(1, 0, 2))

    return forward


#: Numpy forwards by architecture name (the keys of ``twin.operator.architectures.ARCHITECTURES``).
FORWARDS: dict[str, Exporter] = {"fcnn": _export_fcnn, "gru": _export_gru, "resmlp": _export_resmlp}

#: Compiled forwards for one state (batch 1), by architecture name: an exporter returns None
#: where it cannot run (the extension not built, another dtype); ``FastOperator`` then uses
#: the numpy forward for every batch.
COMPILED: dict[str, Callable[[Net, Scales, np.dtype], Forward | None]] = {"resmlp": _compile_resmlp}


def _compute_dtype(dtype: type | str | np.dtype) -> np.dtype:
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise ConfigError(f"the fast path computes in float32 or float64, not {dtype}")
    return dtype


class Prediction(NamedTuple):
    """Control points (N, l, 12) and the sampled trajectories (N, M, 12), state units."""

    control_points: np.ndarray
    trajectories: np.ndarray


class FastOperator:
    """A ``BSplineOperator``'s weights in numpy. Thread-safe (no state changes after export).

    Inputs are initial states x0 (12,) or (N, 12) (our state order, local NED); outputs keep
    the leading shape. The network runs in ``dtype``; outputs are in the result type of x0 and
    ``dtype`` (float64 x0 -> float64 outputs whose first point is x0 exactly). NaN in, NaN out:
    callers validate inputs.
    """

    def __init__(
        self,
        forward: Forward,
        basis: BSplineBasis,
        design: np.ndarray,
        architecture: str,
        dtype: np.dtype,
        source: BSplineOperator | None = None,
        single: Forward | None = None,
    ) -> None:
        self._forward = forward
        self._single = single  # the compiled forward for one state, where there is one
        self._source: BSplineOperator | weakref.ref[BSplineOperator] | None = source
        self.architecture = architecture
        self.dtype = np.dtype(dtype)
        self.basis = basis
        self.n_ctrl = basis.n_ctrl
        design = np.asarray(design)  # (M, l): the torch model's own matrix (its buffer)
        if design.ndim != 2 or design.shape[1] != basis.n_ctrl:
            raise ValueError(f"a design matrix (M, {basis.n_ctrl}) is needed, got {design.shape}")
        self.times_s = np.linspace(*self.basis.domain, design.shape[0])
        self._design_rest = np.ascontiguousarray(design[:, 1:], dtype=self.dtype)
        # for the compiled sampling of one state (with the forward): the design's band
        self._band = _design_band(design[:, 1:]) if single is not None else None
        self._design = design
        #: the expert answering inside its box (``with_expert``), and that box (12,)
        self.expert: FastOperator | None = None
        self.expert_box: np.ndarray | None = None

    def with_expert(self, expert: FastOperator, box: np.ndarray) -> FastOperator:
        """This operator, answering through ``expert`` (the same basis, samples and dtype)
        for the states with ``|x0| <= box`` (12,) in every component; returns self."""
        if expert.expert is not None:
            raise ConfigError("an expert cannot carry an expert of its own")
        if (
            expert.dtype != self.dtype
            or expert.n_ctrl != self.n_ctrl
            or not np.array_equal(expert._design, self._design)
            or (expert._single is None) != (self._single is None)
        ):
            raise ConfigError("the expert's basis, samples or precision differ from the operator's")
        box = np.asarray(box, dtype=np.float64)
        if box.shape != (STATE,) or not np.all(box > 0):
            raise ConfigError(f"an expert's box needs {STATE} positive half-widths")
        self.expert, self.expert_box = expert, box
        return self

    def inside_expert(self, x0: np.ndarray) -> np.ndarray:
        """(N,) bool for states x0 (N, 12): which the expert answers for (all False without
        one)."""
        x = np.asarray(x0)
        if self.expert_box is None:
            return np.zeros(x.shape[0], dtype=bool)
        return (np.abs(x) <= self.expert_box).all(axis=1)

    @property
    def source(self) -> BSplineOperator:
        """The torch operator the weights were exported from (``predict_batch``'s torch route);
        ConfigError for one read from a model file."""
        src = self._source
        if src is None:
            raise ConfigError("this fast path was read from a model file: it has no torch operator")
        if isinstance(src, weakref.ref):
            src = src()
            if src is None:
                raise ConfigError("the torch operator this fast path was exported from is gone")
        return src

    @property
    def compiled(self) -> bool:
        """Whether one state (batch 1) runs through the compiled forward (``COMPILED``)."""
        return self._single is not None

    @property
    def has_source(self) -> bool:
        """Whether a torch operator stands behind these weights (``source``)."""
        src = self._source
        return src is not None and (not isinstance(src, weakref.ref) or src() is not None)

    @classmethod
    def from_weights(
        cls,
        weights: Weights,
        architecture: str,
        basis: BSplineBasis,
        dtype: type | str | np.dtype = np.float32,
        n_out: int | None = None,
        compiled: bool = True,
    ) -> FastOperator:
        """From an operator's ``state_dict`` as numpy arrays (``net.*``, ``in_mean``,
        ``in_std``, ``out_scale``, ``design``); ``n_out``: points the network emits (default
        l - 1, the first pinned); ``compiled``: run one state through ``COMPILED``'s forward
        where there is one. NoFastPathError when ``FORWARDS`` has no forward for it."""
        dtype = _compute_dtype(dtype)
        try:
            exporter = FORWARDS[architecture]
        except KeyError:
            raise NoFastPathError(
                f"no fast forward for network {architecture!r}; "
                f"registered: {', '.join(sorted(FORWARDS))}"
            ) from None
        n_ctrl = basis.n_ctrl
        net = Net(
            {k[4:]: v for k, v in weights.items() if k.startswith("net.")},
            n_ctrl,
            n_ctrl - 1 if n_out is None else n_out,
        )
        scales = Scales(
            *(np.asarray(weights[k], np.float64) for k in ("in_mean", "in_std", "out_scale"))
        )
        forward = exporter(net, scales, dtype)
        compile_one = COMPILED.get(architecture) if compiled else None
        single = compile_one(net, scales, dtype) if compile_one is not None else None
        fast = cls(forward, basis, weights["design"], architecture, dtype, single=single)
        expert = expert_weights(weights)
        if expert is not None:
            fast.with_expert(
                cls.from_weights(expert, architecture, basis, dtype, n_out, compiled),
                weights[EXPERT_BOX],
            )
        return fast

    @classmethod
    def from_model(
        cls, model: ModelFile, dtype: type | str | np.dtype = np.float32, compiled: bool = True
    ) -> FastOperator:
        """From a model file as read (``twin.operator.model_file.read_model``), without torch;
        ``compiled`` as in ``from_weights``.

        DataError (one line) when its weights do not fit its architecture; NoFastPathError when
        the architecture has no numpy forward (run it through torch: ``TorchPointOperator``).
        """
        info = model.info
        try:
            basis = BSplineBasis(np.asarray(info.knots, dtype=float), int(info.degree))
            fast = cls.from_weights(model.weights, info.architecture, basis, dtype, None, compiled)
            zero = np.zeros((1, STATE), fast.dtype)  # every layer's shape, checked once
            probes = [fast._run(zero)] + ([] if fast.expert is None else [fast.expert._run(zero)])
        except NoFastPathError:
            raise
        except (KeyError, ValueError, IndexError, TypeError) as exc:
            what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0]
            raise DataError(
                f"{model.path} is not a usable twin model: weights do not match its "
                f"architecture ({what[:120]})"
            ) from None
        for probe in probes:
            if probe.shape != (1, basis.n_ctrl - 1, STATE) or fast.times_s.size != info.n_samples:
                raise DataError(
                    f"{model.path} is not a usable twin model: weights do not match its "
                    f"architecture (it emits {probe.shape[1:]} points)"
                )
        return fast

    @classmethod
    def from_operator(cls, op: BSplineOperator, dtype: type | str = np.float32) -> FastOperator:
        """Export a torch operator's weights (a snapshot: export again after changing them)."""
        from twin.operator.architectures import ARCHITECTURES
        from twin.operator.model_file import operator_weights

        dtype = _compute_dtype(dtype)
        name = next((n for n, b in ARCHITECTURES.items() if type(op.net) is b), None)
        if name is None:
            raise NoFastPathError(
                f"no fast forward for network {type(op.net).__name__}; "
                f"registered: {', '.join(sorted(FORWARDS))}"
            )
        weights = operator_weights(op)
        fast = cls.from_weights(weights, name, op.basis, dtype, n_out=op.net.n_out_points)
        fast._source = op
        return fast

    def _prepare(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        x = np.asarray(x0)
        single = x.ndim == 1
        if x.shape[-1:] != (STATE,) or x.ndim > 2:
            raise ConfigError(f"initial states must be (12,) or (N, 12), got shape {x.shape}")
        x2 = x[None] if single else x
        out_dtype = np.result_type(x2.dtype, self.dtype)
        xc = x2.astype(self.dtype, copy=False)
        if self.expert is None:
            return x2.astype(out_dtype, copy=False), self._run(xc), single
        inside = self.inside_expert(x2)
        if inside.all():
            d = self.expert._run(xc)
        else:
            d = self._run(xc)
            if inside.any():
                d[inside] = self.expert._run(xc[inside])
        return x2.astype(out_dtype, copy=False), d, single

    def _run(self, xc: np.ndarray) -> np.ndarray:
        """This network's offsets D (N, l - 1, 12) for states xc (N, 12) in the compute dtype
        (compiled for one state where it can be), without the expert."""
        run = self._single if self._single is not None and xc.shape[0] == 1 else self._forward
        return run(xc)

    def offsets(self, x0: np.ndarray) -> np.ndarray:
        """Scaled network outputs D (N, l - 1, 12): control points are ``[x0, x0 + D]``."""
        return self._prepare(np.atleast_2d(x0))[1]

    def control_points(self, x0: np.ndarray) -> np.ndarray:
        """Control points (..., l, 12) for x0 (..., 12); the first is x0 itself."""
        x, d, single = self._prepare(x0)
        ctrl = _control_points(x, d)
        return ctrl[0] if single else ctrl

    def trajectory(self, x0: np.ndarray) -> np.ndarray:
        """The sampled forecast (..., M, 12) on the model's grid ``times_s`` (251 x 0.01 s)."""
        x = np.asarray(x0)
        if self._band is not None and x.shape == (STATE,) and x.dtype == np.float64:
            return self._trajectory_one(x)  # the streaming case, in two compiled calls
        x, d, single = self._prepare(x)
        traj = self._sample_grid(x, d)
        return traj[0] if single else traj

    def _trajectory_one(self, x: np.ndarray) -> np.ndarray:
        """``trajectory`` of one float64 state (12,) -> (M, 12), compiled end to end."""
        box = self.expert_box
        if box is not None and (np.abs(x) <= box).all():
            return self._sample_one(x, self.expert._single(x.astype(np.float32)))
        return self._sample_one(x, self._single(x.astype(np.float32)))

    def _sample_one(self, x: np.ndarray, d: np.ndarray) -> np.ndarray:
        """x0 + B[:, 1:] D (M, 12) for one float64 state x (12,), through the design's band."""
        traj = np.empty((self.times_s.size, STATE))
        _resmlp.sample(*self._band, d, np.ascontiguousarray(x), traj)
        return traj

    def _sample_grid(self, x: np.ndarray, d: np.ndarray) -> np.ndarray:
        """x0 + B[:, 1:] D (N, M, 12) on the model's grid: compiled for one float64 state."""
        if self._band is None or x.shape[0] != 1 or x.dtype != np.float64:
            return _sample(self._design_rest, x, d)
        return self._sample_one(x[0], d)[None]

    def predict(self, x0: np.ndarray) -> Prediction:
        """Control points (..., l, 12) and the trajectory (..., M, 12) from one forward."""
        x, d, single = self._prepare(x0)
        ctrl, traj = _control_points(x, d), self._sample_grid(x, d)
        return Prediction(ctrl[0], traj[0]) if single else Prediction(ctrl, traj)

    def design_rest(self, t_s: np.ndarray) -> np.ndarray:
        """Basis columns 2..l at times t_s (K,) in the compute dtype, for ``evaluate``."""
        return np.ascontiguousarray(self.basis.design_matrix(t_s)[:, 1:], dtype=self.dtype)

    def evaluate(self, x0: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """The forecast (..., K, 12) at arbitrary times t_s (K,) in [0, T] s from x0.

        For repeated calls at the same times, pass ``design_rest(t_s)`` to ``evaluate_with``.
        """
        return self.evaluate_with(x0, self.design_rest(t_s))

    def evaluate_with(self, x0: np.ndarray, design_rest: np.ndarray) -> np.ndarray:
        """The forecast (..., K, 12) through a precomputed ``design_rest(t_s)`` (K, l - 1)."""
        x, d, single = self._prepare(x0)
        traj = _sample(design_rest, x, d)
        return traj[0] if single else traj


def _design_band(design_rest: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A cubic spline's design columns 2..l (M, l - 1) as its band: the 4 entries of each row
    from column start[m] on, float64 (M, 4), and start int32 (M,); None where a row has
    non-zeros further apart (not a cubic basis) or there are fewer than 4 columns."""
    b, width = np.asarray(design_rest, dtype=np.float64), _resmlp.BAND
    if b.ndim != 2 or b.shape[1] < width:
        return None
    nonzero = b != 0.0
    first = np.where(nonzero.any(axis=1), nonzero.argmax(axis=1), 0)
    start = np.minimum(first, b.shape[1] - width).astype(np.int32)
    window = start[:, None] + np.arange(width)
    band = np.take_along_axis(b, window, axis=1)
    inside = np.zeros_like(nonzero)
    np.put_along_axis(inside, window, True, axis=1)
    if (nonzero & ~inside).any():
        return None
    return np.ascontiguousarray(band), np.ascontiguousarray(start)


def _control_points(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """[x0, x0 + D] (N, l, 12) in x's dtype."""
    ctrl = np.empty((x.shape[0], d.shape[1] + 1, STATE), dtype=x.dtype)
    ctrl[:, 0] = x
    np.add(x[:, None, :], d, out=ctrl[:, 1:])
    return ctrl


def _sample(design_rest: np.ndarray, x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """x0 + B[:, 1:] D (N, K, 12): the offsets in the compute dtype, x0 added in x's."""
    return _add_x0(x, np.matmul(design_rest, d))


def _add_x0(x: np.ndarray, off: np.ndarray) -> np.ndarray:
    """x0 (N, 12) + offsets (N, K, 12), in x's dtype (in place when the dtypes agree)."""
    if off.dtype == x.dtype:
        off += x[:, None, :]
        return off
    return np.add(x[:, None, :], off, dtype=x.dtype)


_CACHE: weakref.WeakKeyDictionary[BSplineOperator, tuple[tuple[int, ...], FastOperator]] = (
    weakref.WeakKeyDictionary()
)


def _fingerprint(op: BSplineOperator) -> tuple[int, ...]:
    """Changes whenever a weight or buffer is replaced or modified in place."""
    return tuple(v for t in (*op.parameters(), *op.buffers()) for v in (t.data_ptr(), t._version))


def fast_operator_for(op: BSplineOperator) -> FastOperator:
    """A float32 ``FastOperator`` of ``op``, cached until its weights change."""
    key = _fingerprint(op)
    hit = _CACHE.get(op)
    if hit is not None and hit[0] == key:
        return hit[1]
    fast = FastOperator.from_operator(op)
    fast._source = weakref.ref(op)  # a strong one would keep the cache's key alive forever
    _CACHE[op] = (key, fast)
    return fast


def predict_torch(op: BSplineOperator, x0: np.ndarray) -> Prediction:
    """``predict`` through torch (inference_mode, float32 network): x0 (N, 12) -> Prediction.

    The same arithmetic as ``FastOperator.predict``: offsets in float32, x0 added in x0's
    precision (float64 for float64 inputs), so both routes give the same kind of result.
    """
    import torch

    x = np.asarray(x0)
    if x.ndim != 2 or x.shape[1] != STATE:
        raise ConfigError(f"initial states must be (N, 12), got shape {x.shape}")
    x = x.astype(np.result_type(x.dtype, np.float32), copy=False)
    with torch.inference_mode():
        xt = torch.as_tensor(x, dtype=torch.float32)
        d = op.offsets(xt)  # (N, l - 1, 12)
        off = torch.matmul(op.design[:, 1:], d)
        d_np, off_np = d.numpy(), off.numpy()
    return Prediction(_control_points(x, d_np), _add_x0(x, off_np))


def predict_batch(op: BSplineOperator | FastOperator, x0: np.ndarray) -> Prediction:
    """Control points and trajectories for x0 (N, 12) by the faster route for N.

    Batches of ``TORCH_MIN_BATCH`` or more go through torch inference_mode, smaller ones
    through the numpy path (exported once per operator and cached until its weights change).
    A ``FastOperator`` read from a model file (no torch operator behind it) stays in numpy.
    """
    x = np.asarray(x0)
    if x.ndim != 2 or x.shape[1] != STATE:
        raise ConfigError(f"initial states must be (N, 12), got shape {x.shape}")
    if x.shape[0] >= TORCH_MIN_BATCH and not (isinstance(op, FastOperator) and not op.has_source):
        return predict_torch(op.source if isinstance(op, FastOperator) else op, x)
    fast = op if isinstance(op, FastOperator) else fast_operator_for(op)
    return fast.predict(x)


class TorchPointOperator:
    """A torch operator behind the forecaster's interface (``basis``, ``control_points``), for
    a network with no numpy forward (``NoFastPathError``): slower, and it needs torch."""

    def __init__(self, op: BSplineOperator) -> None:
        self.op = op
        self.basis: BSplineBasis = op.basis
        self.n_ctrl = op.n_ctrl
        self.architecture = type(op.net).__name__
        self.dtype = np.dtype(np.float32)

    def control_points(self, x0: np.ndarray) -> np.ndarray:
        """Control points (..., l, 12) for x0 (..., 12); the first is x0 itself."""
        x = np.asarray(x0)
        ctrl = predict_torch(self.op, np.atleast_2d(x)).control_points
        return ctrl[0] if x.ndim == 1 else ctrl


def torch_agreement(model: ModelFile, n: int = 64, seed: int = 0) -> float:
    """Max abs difference (state units) of the sampled forecasts (n, M, 12) of a model file's
    numpy fast path (float32) and of the same weights in torch, on ``n`` initial states drawn
    uniformly from the paper's box (every other one scaled by 1.5, outside the box, for a model
    with an expert: both networks are checked). Imports torch; NoFastPathError without a numpy
    forward."""
    from twin.operator.model_file import to_torch_operator
    from twin.state import PAPER_BOX

    x0 = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, STATE)) * PAPER_BOX
    if model.info.has_expert:
        x0[1::2] *= 1.5
    fast = FastOperator.from_model(model).trajectory(x0)
    ref = predict_torch(to_torch_operator(model), x0).trajectories
    return float(np.abs(fast - ref).max())
