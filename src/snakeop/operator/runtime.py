"""The real-time inference path: one field window or column in, one correction out.

`OperatorRuntime` wraps a checkpoint for the 80 Hz loop with three interchangeable
backends, all float32 and single-threaded, all with preallocated outputs:

- ``"torch"``: the torch model under ``torch.inference_mode``;
- ``"fast"``: the same operator as precomposed numpy matrix products (`FastOperator`:
  the spectral transforms and per-mode weights are fixed real matrices; the temporal
  convolutions run on a per-layer ring buffer, so a streaming tick does one tap of
  work per layer);
- ``"onnx"``: onnxruntime on exported graphs (the window graph for `infer`, the
  streaming graph with explicit state for `step`).

`infer(window)` evaluates a whole (C, S, T) window; `step(column)` consumes only the
newest column (C, S) and carries state, and equals `infer` on the last T columns.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import torch

from snakeop.operator.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from snakeop.operator.kernels import clearance_head, temporal_step
from snakeop.operator.model import KAPPA_CENTRE, KAPPA_SCALE, GaitOperator, spectral_basis
from snakeop.operator.recurrent import grid_to_joints

__all__ = ["OperatorRuntime", "FastOperator", "BACKENDS"]

BACKENDS = ("torch", "fast", "onnx")


def _silu(x: np.ndarray) -> np.ndarray:
    # x / (1 + e^{-x}): one exp and one divide (faster than x * expit(x)); for x < -88
    # e^{-x} overflows to inf in float32 and the result is the correct -0 (callers run
    # under np.errstate(over="ignore")).
    e = np.exp(-x)
    e += np.float32(1.0)
    return np.divide(x, e, out=e)


def _act_np(name: str):
    if name == "silu":
        return _silu
    c = np.float32(np.sqrt(2.0 / np.pi))
    return lambda x: 0.5 * x * (1.0 + np.tanh(c * (x + np.float32(0.044715) * x * x * x)))


class FastOperator:
    """Numpy float32 implementation of a `GaitOperator` (no autograd, no dispatch).

    Weights are copied once and precomposed where the network is linear between
    activations: the lifting P is folded into the first operator layer, the spectral
    transforms are fixed matrices with interleaved (Re, Im) columns, and the temporal
    convolutions keep one ring buffer per layer for streaming.

    Args:
        model: the torch operator whose weights are copied (once).
        n_s: the body-grid size it will be fed (the config's by default).
    """

    def __init__(self, model: GaitOperator, *, n_s: int | None = None) -> None:
        cfg = model.config
        self.config = cfg
        self.n_s = cfg.n_s if n_s is None else n_s
        self.width = cfg.width
        f32 = np.float32
        self.act = _act_np(cfg.activation)
        k = cfg.temporal_kernel
        self.kernel = k
        self.dilations = cfg.temporal_dilations
        self.rf = cfg.receptive_field
        self.conv_w, self.conv_b = [], []
        for conv in model.temporal.convs:
            w = conv.weight.detach().numpy().astype(f32)  # (C_out, C_in, k)
            # taps ordered oldest -> newest, each tap's C_in inputs contiguous
            self.conv_w.append(np.ascontiguousarray(w.transpose(2, 1, 0).reshape(k * w.shape[1], w.shape[0])))
            self.conv_b.append(conv.bias.detach().numpy().astype(f32))
        lin = lambda m: (np.ascontiguousarray(m.weight.detach().numpy().T.astype(f32)), m.bias.detach().numpy().astype(f32))
        self.lift_w, self.lift_b = lin(model.lift)
        self.layers = []
        for spec_layer, pw in zip(model.spectral, model.pointwise):
            fm, g = spectral_basis(self.n_s, cfg.n_modes)
            wcat = torch.cat([spec_layer.weight_re, spec_layer.weight_im], dim=2).detach().numpy().astype(f32)
            m = cfg.n_modes
            # interleave G's columns as (k, re), (k, im), ... so that the per-mode product
            # (M, 1, 2W) reshaped to (2M, W) multiplies it without a copy
            g_int = np.stack([g[:, :m], g[:, m:]], axis=2).reshape(self.n_s, 2 * m)
            self.layers.append((fm.astype(f32), np.ascontiguousarray(g_int.astype(f32)),
                                np.ascontiguousarray(wcat), *lin(pw)))
        # Precompose the lifting P (linear) into the first operator layer: with
        # h0 = feat Wl + bl, the layer's spectral and pointwise paths become maps of the
        # (narrower) temporal features plus a constant (S, W) term.
        self.first = None
        if self.layers:
            fm, g_int, wcat, pw_w, pw_b = self.layers[0]
            f64 = np.float64
            wl, bl = self.lift_w.astype(f64), self.lift_b.astype(f64)
            a1 = np.einsum("fi,mio->mfo", wl, wcat.astype(f64))             # (M, F, 2W)
            f1 = fm.astype(f64).sum(axis=1)                                   # F @ 1, (M,)
            const_y = f1[:, None] * (bl @ wcat.astype(f64))                   # (M, 2W)
            c1 = g_int.astype(f64) @ const_y.reshape(-1, self.width) + (bl @ pw_w.astype(f64) + pw_b)[None, :]
            self.first = (fm, g_int, np.ascontiguousarray(a1.astype(f32)),
                          np.ascontiguousarray((wl @ pw_w.astype(f64)).astype(f32)), c1.astype(f32))
        self.q1_w, self.q1_b = lin(model.proj1)
        self.clearance_head = bool(cfg.clearance_head)
        #: the clearance head's last estimate κ̂ (None before the first tick, or without the head)
        self.last_clearance: float | None = None
        if self.clearance_head:
            self.k1_w, self.k1_b = lin(model.kappa1)
            k2_w, k2_b = lin(model.kappa2)  # one output: a weight vector and a scalar bias
            self.k2_vec, self.k2_scalar = np.ascontiguousarray(k2_w[:, 0]), float(k2_b[0])
            self.q1_kappa = np.ascontiguousarray(self.q1_w[-1])  # Q's weights on the κ̂ channel
            self.q1_w = np.ascontiguousarray(self.q1_w[:-1])
            self._k_hidden = np.zeros(self.k1_b.shape, np.float64)
            self._k_compiled = cfg.activation == "silu"  # the compiled head is SiLU's
        self.q2_w, self.q2_b = lin(model.proj2)
        self.bounds = np.asarray(cfg.bounds, f32)
        self.regimes = cfg.regimes
        self._init_rings()
        self.reset()

    # ---- temporal encoder -----------------------------------------------------------
    def _init_rings(self) -> None:
        s = self.n_s
        self.ring_len = [(self.kernel - 1) * d + 1 for d in self.dilations]
        chans = [self.config.n_channels] + [self.config.temporal_width] * len(self.dilations)
        # every layer's ring is a view into one flat buffer, which the compiled step walks
        sizes = [s * n * c for n, c in zip(self.ring_len, chans)]
        self._ring_flat = np.zeros(sum(sizes), np.float32)
        offs = np.cumsum([0] + sizes)
        self.rings = [self._ring_flat[o:o + z].reshape(s, n, c)
                      for o, z, n, c in zip(offs, sizes, self.ring_len, chans)]
        self._ring_off = offs[:-1].astype(np.int64)
        self._ring_len = np.asarray(self.ring_len, np.int64)
        self._c_in = np.asarray(chans[:-1], np.int64)
        self._w_flat = np.concatenate([w.ravel() for w in self.conv_w]).astype(np.float32)
        self._w_off = np.cumsum([0] + [w.size for w in self.conv_w])[:-1].astype(np.int64)
        self._b_flat = np.concatenate(self.conv_b).astype(np.float32)
        self._b_off = np.cumsum([0] + [b.size for b in self.conv_b])[:-1].astype(np.int64)
        self._dil = np.asarray(self.dilations, np.int64)
        c_max = max(chans)
        self._h_a = np.zeros((s, c_max), np.float32)
        self._h_b = np.zeros((s, self.kernel * c_max), np.float32)  # the gathered taps
        self._feat = np.zeros((s, chans[-1]), np.float32)
        # the compiled stack needs one output width for every layer, and SiLU
        self._compiled = self.config.activation == "silu" and len(set(chans[1:])) == 1
        self.ptr = 0
        # fixed point of an all-zero input history (the same as GaitOperator.init_state)
        self.rest = []
        h = np.zeros(chans[0], np.float32)
        for w, b in zip(self.conv_w, self.conv_b):
            self.rest.append(h.copy())
            with np.errstate(over="ignore"):
                h = self.act(np.tile(h, self.kernel) @ w + b).astype(np.float32)
        # gather indices per layer and per ring position are precomputed
        self._taps = []
        for n, d in zip(self.ring_len, self.dilations):
            table = np.array([[(p - (self.kernel - 1 - m) * d) % n for m in range(self.kernel)] for p in range(n)])
            self._taps.append(table)

    def reset(self) -> None:
        """Forget the streaming history (back to an all-zero / all-missing input history)."""
        for r, rest in zip(self.rings, self.rest):
            r[...] = rest
        self.ptr = 0
        self.last_clearance = None

    def step(self, column: np.ndarray) -> np.ndarray:
        """Streaming tick: newest field column (C, S) → correction field (K, S) float32."""
        if self._compiled:
            col = np.asarray(column, np.float32)
            if col.shape != (self.config.n_channels, self.n_s):
                raise ValueError(f"column must have shape ({self.config.n_channels}, {self.n_s}), got {col.shape}")
            temporal_step(col, self._ring_flat, self._ring_off, self._ring_len, self._c_in, self._w_flat,
                          self._w_off, self._b_flat, self._b_off, self._dil, self.kernel, self.ptr,
                          self._feat.shape[1], self._h_a, self._h_b, self._feat)
            self.ptr += 1
            with np.errstate(over="ignore"):
                return self._head(self._feat)
        h = np.asarray(column, np.float32).T  # (S, C)
        t = self.ptr
        act = self.act
        with np.errstate(over="ignore"):
            for ring, n, taps, w, b in zip(self.rings, self.ring_len, self._taps, self.conv_w, self.conv_b):
                p = t % n
                ring[:, p, :] = h
                z = ring[:, taps[p], :].reshape(self.n_s, -1) @ w  # (S, k*C) taps, oldest first
                z += b
                h = act(z)
            self.ptr = t + 1
            return self._head(h)

    def temporal_window(self, window: np.ndarray) -> np.ndarray:
        """Temporal features of the newest tick from a (C, S, T) window → (S, F)."""
        x = np.asarray(window, np.float32)[:, :, -self.rf:].transpose(1, 2, 0)  # (S, R, C)
        k = self.kernel
        for w, b, d in zip(self.conv_w, self.conv_b, self.dilations):
            pad = (k - 1) * d
            s, r, c = x.shape
            xp = np.zeros((s, r + pad, c), np.float32)
            xp[:, pad:] = x
            cols = np.concatenate([xp[:, m * d:m * d + r] for m in range(k)], axis=2)  # (S, R, k*C)
            with np.errstate(over="ignore"):
                x = self.act(cols @ w + b)
        return x[:, -1, :]

    def infer(self, window: np.ndarray) -> np.ndarray:
        """Full window (C, S, T) → correction field (K, S) float32 (stateless)."""
        return self.head(self.temporal_window(window))

    # ---- spatial part ---------------------------------------------------------------------
    def head(self, feat: np.ndarray) -> np.ndarray:
        """Per-point features (S, F) → bounded corrections (K, S)."""
        with np.errstate(over="ignore"):
            return self._head(feat)

    def _head(self, feat: np.ndarray) -> np.ndarray:
        """`head` without the errstate guard (the caller holds it)."""
        act = self.act
        w_ = self.width
        if self.first is None:
            h = feat @ self.lift_w
            h += self.lift_b
        else:
            fm, g_int, a1, b1, c1 = self.first
            y = np.matmul((fm @ feat)[:, None, :], a1)
            z = g_int @ y.reshape(-1, w_)
            z += feat @ b1
            z += c1
            h = act(z)
        for fm, g_int, wcat, pw_w, pw_b in self.layers[1:]:
            c = fm @ h                                      # (M, W) even-extension coefficients
            y = np.matmul(c[:, None, :], wcat)              # (M, 1, 2W): [Re | Im] per mode
            z = g_int @ y.reshape(-1, w_)                    # (S, W) back on the grid
            z += h @ pw_w
            z += pw_b
            h = act(z)
        z = h @ self.q1_w
        z += self.q1_b
        if self.clearance_head:  # GaitOperator._kappa, then Q's κ̂ channel
            if self._k_compiled:
                self.last_clearance = clearance_head(h, self.k1_w, self.k1_b, self.k2_vec, self.k2_scalar,
                                                     self.q1_kappa, KAPPA_CENTRE, KAPPA_SCALE, self._k_hidden, z)
            else:
                pooled = np.concatenate([h.mean(axis=0), h.max(axis=0)])
                zk = float(act(pooled @ self.k1_w + self.k1_b) @ self.k2_vec) + self.k2_scalar
                kappa = 1.0 + (zk if zk > 20.0 else math.log1p(math.exp(zk)))  # torch softplus
                self.last_clearance = kappa
                z += np.float32((kappa - KAPPA_CENTRE) / KAPPA_SCALE) * self.q1_kappa
        z = act(z) @ self.q2_w
        z += self.q2_b
        if self.regimes > 1:  # commit to the candidate of the largest regime logit
            k = len(self.bounds)
            r = int(np.argmax(z[:, self.regimes * k:].mean(axis=0)))
            z = np.ascontiguousarray(z[:, r * k:(r + 1) * k])
        np.tanh(z, out=z)
        z *= self.bounds
        return z.T


class OperatorRuntime:
    """Real-time inference for a checkpoint.

    Args:
        checkpoint: a `Checkpoint`, or the path of a checkpoint directory.
        backend: "torch", "fast" (operator only) or "onnx".
        onnx_path: an exported window graph (onnx backend); exported to a temp file if None.
        onnx_step_path: an exported streaming graph (``export_onnx(..., streaming=True)``)
            for `step` with the onnx backend (operator); exported to a temp file if None.
        n_threads: torch / onnxruntime intra-op threads (1 for the control loop).
    """

    def __init__(self, checkpoint: Checkpoint | str | Path, *, backend: str = "torch",
                 onnx_path: str | Path | None = None, onnx_step_path: str | Path | None = None,
                 n_threads: int = 1) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r} must be one of {BACKENDS}")
        ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        self.ckpt = ckpt
        self.backend = backend
        self.kind = ckpt.kind
        if self.kind not in ("operator", "recurrent"):
            raise CheckpointError(f"{ckpt.meta.get('kind')!r} checkpoint: the runtime runs correction models "
                                  f"(operator, recurrent); a clearance estimator runs as ClearanceEstimator")
        cfg = ckpt.config
        self.config = cfg
        torch.set_num_threads(n_threads)
        self.model = ckpt.model.eval().float()
        self.n_out = cfg.n_s if self.kind == "operator" else cfg.n_joints
        self.n_outputs = cfg.n_outputs
        self._out = np.zeros((cfg.n_outputs, self.n_out), np.float32)
        self._joints = grid_to_joints(cfg.n_s, len(ckpt.joint_names)).astype(np.float32)
        if self.kind == "operator":
            self._joint_out = np.zeros((cfg.n_outputs, len(ckpt.joint_names)), np.float32)
        if backend == "fast":
            if self.kind != "operator":
                raise ValueError("backend='fast' supports the operator only (kind='operator')")
            self.fast = FastOperator(self.model)
        elif backend == "onnx":
            from snakeop.operator.export import (  # lazy: onnx is an optional dependency
                INPUT_NAME, OUTPUT_NAME, export_onnx, onnx_session)

            if onnx_path is None or (onnx_step_path is None and self.kind == "operator"):
                self._tmp = tempfile.TemporaryDirectory()
            if onnx_path is None:
                onnx_path = export_onnx(ckpt, Path(self._tmp.name) / "model.onnx", dynamic_batch=False)
            if onnx_step_path is None and self.kind == "operator":
                onnx_step_path = export_onnx(ckpt, Path(self._tmp.name) / "step.onnx", streaming=True)
            self.session = onnx_session(onnx_path, n_threads=n_threads)
            self._in_name, self._out_name = INPUT_NAME, OUTPUT_NAME
            self.step_session = None
            if onnx_step_path is not None:
                self.step_session = onnx_session(onnx_step_path, n_threads=n_threads)
                self._step_names = [i.name for i in self.step_session.get_inputs()]
                self._col = np.zeros((1, cfg.n_channels, cfg.n_s), np.float32)
        # streaming window for backends that evaluate whole windows (onnx, recurrent torch)
        c, s, t = cfg.n_channels, cfg.n_s, cfg.window
        self._ring = np.zeros((c, s, 2 * t), np.float32)
        self._x = np.zeros((1, c, s, t), np.float32)
        self._xt = torch.from_numpy(self._x)
        self.reset()

    def reset(self) -> None:
        """Start a new traversal (streaming history all-missing)."""
        self._ring[...] = 0.0
        self._rpos = 0
        if self.backend == "fast":
            self.fast.reset()
        if self.kind == "operator" and self.backend == "torch":
            self._state = self.model.init_state(1)
        if self.backend == "onnx" and self.step_session is not None:
            self._ort_state = [s.numpy().copy() for s in self.model.init_state(1)]

    def infer(self, window: np.ndarray) -> np.ndarray:
        """One full field window (C, S, T) → corrections (K, S) (operator) or (K, n_joints), K = 3 or 4.

        Returns a preallocated array overwritten by the next call.
        """
        if self.backend == "fast":
            np.copyto(self._out, self.fast.infer(window))
            return self._out
        np.copyto(self._x[0], window)
        if self.backend == "torch":
            with torch.inference_mode():
                np.copyto(self._out, self.model(self._xt)[0].numpy())
        else:
            np.copyto(self._out, self.session.run([self._out_name], {self._in_name: self._x})[0][0])
        return self._out

    def step(self, column: np.ndarray) -> np.ndarray:
        """One tick with only the newest field column (C, S); equals `infer` on the last T columns."""
        if self.backend == "fast":
            np.copyto(self._out, self.fast.step(column))
            return self._out
        if self.backend == "torch" and self.kind == "operator":
            with torch.inference_mode():
                u, self._state = self.model.step(torch.from_numpy(np.asarray(column, np.float32))[None], self._state)
                np.copyto(self._out, u[0].numpy())
            return self._out
        if self.backend == "onnx" and self.step_session is not None:
            np.copyto(self._col[0], column)
            out = self.step_session.run(None, dict(zip(self._step_names, [self._col, *self._ort_state])))
            self._ort_state = out[1:]
            np.copyto(self._out, out[0][0])
            return self._out
        t = self.config.window
        p = self._rpos
        self._ring[:, :, p] = column
        self._ring[:, :, p + t] = column
        self._rpos = (p + 1) % t
        return self.infer(self._ring[:, :, self._rpos:self._rpos + t])

    def at_joints(self, u: np.ndarray) -> np.ndarray:
        """Sample a correction field (K, S) at the joints → (K, n_joints) (identity for the recurrent kind)."""
        if self.kind != "operator":
            return u
        np.matmul(u, self._joints.T, out=self._joint_out)
        return self._joint_out
