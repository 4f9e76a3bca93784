"""ObserveNet's forward exported to ONNX and run by ONNX Runtime: ``predict``'s fast CPU path.

At batch 1 on one CPU thread eager PyTorch spends half of ObserveNet's forward outside the
arithmetic: 6-D permutes for the space-to-depth steps, the native convolution it picks for the
small maps, and one dispatch per operator. ONNX Runtime's own convolution kernels and its
fused graph run the same network in about half the time (the README's model benchmark).

The exported graph is ``ObserveNet.forward`` with the same weights, rearranged where ONNX has a
cheaper operator for the same linear map:
  - space-to-depth of the 1-channel grids, route and prior: ONNX ``SpaceToDepth`` (its channel
    order equals ``pixel_unshuffle``'s for one input channel);
  - ``_branch_up`` (a matmul and two strided copies in eager): the ``ConvTranspose2d`` it is;
  - ``branch2`` over [up, prior sub-pixels]: the sum of its two grouped convolutions, no concat;
  - ``branch_out`` then depth-to-space: one s x s, stride-s transposed convolution per branch,
    whose per-sub-pixel bias joins the skip offset in a constant (1, K, H, W) map.
Outputs agree with the eager forward to float32 rounding (tests compare every variant).

The graph has batch 1 and the shapes of the network's config; it holds a copy of the weights, so
``ObserveNetModule`` rebuilds it when its parameters change (after an optimizer step).
"""

from __future__ import annotations

import io
import logging
import warnings

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .network import SPACE_TO_DEPTH, ObserveNet

INPUTS = ("past_grids", "route", "past_states", "motion_prior")


class ExportForm(nn.Module):
    """``ObserveNet.forward`` in the operators above; same signature with ``motion_prior`` required
    when the net has one: (B, T, H, W), (B, H, W), (B, T, 4)[, (B, K, H, W)] ->
    (grid_logits (B, K, H, W), states (B, K, 4)), or states alone with ``next_state_only``.
    Weights derived from the net's are copied at construction."""

    def __init__(self, net: ObserveNet):
        super().__init__()
        self.net = net
        cfg = net.config
        if cfg.next_state_only:
            return
        k, cb, s, cells = cfg.horizon_frames, cfg.branch_channels, SPACE_TO_DEPTH, cfg.grid_cells
        with torch.no_grad():
            w2 = net.branch2.weight  # (K*cb, cb [+ s*s], 3, 3): per branch its up maps, then its prior
            self.register_buffer("w2_up", w2[:, :cb].clone())
            self.register_buffer("w2_prior", w2[:, cb:].clone() if cfg.motion_prior else None)
            # branch_out's output channel (k, i, j) is sub-pixel (i, j) of branch k: as a transposed
            # convolution's (in = k*cb + c, out/groups = 1, i, j) kernel
            w_out = net.branch_out.weight.reshape(k, s, s, cb).permute(0, 3, 1, 2)
            self.register_buffer("w_out", w_out.reshape(k * cb, 1, s, s).clone())
            sub_pixel_bias = net.branch_out.bias.reshape(k, s, s).repeat(1, cells // s, cells // s)
            self.register_buffer("offset_map", (sub_pixel_bias + net.skip_offset().view(k, 1, 1)).unsqueeze(0))
            self.register_buffer("skip_scale", (2 * net.skip_gain).view(1, k, 1, 1).clone())
            self.register_buffer("prior_scale", (2 * net.prior_gain).view(1, k, 1, 1).clone()
                                 if cfg.motion_prior else None)

    def forward(self, past_grids, route, past_states, motion_prior=None):
        net, cfg = self.net, self.net.config
        b, t, h, w = past_grids.shape
        s = SPACE_TO_DEPTH

        def blocks(x):  # (N, H, W) -> (N, s*s, H/s, W/s); 1 channel, so SpaceToDepth's order is ours
            return F.pixel_unshuffle(x.unsqueeze(1), s)

        feats = net.encode_blocks(blocks(past_grids.reshape(b * t, h, w)), blocks(route), past_states)
        joint = net.joint_features(feats.unflatten(0, (b, t)))
        states = net.predict_states(joint, past_states)
        if cfg.next_state_only:
            return states
        k = cfg.horizon_frames
        y = F.relu(net.branch1(joint))
        y = F.relu(net.branch_up(y))
        y = F.conv2d(y, self.w2_up, net.branch2.bias, padding=1, groups=k)
        if cfg.motion_prior:
            prior_blocks = blocks(motion_prior.reshape(b * k, h, w)).reshape(b, k * s * s, h // s, w // s)
            y = y + F.conv2d(prior_blocks, self.w2_prior, padding=1, groups=k)
        logits = F.conv_transpose2d(F.relu(y), self.w_out, stride=s, groups=k)
        logits = logits + self.offset_map + self.skip_scale * past_grids[:, -1:]
        if cfg.motion_prior:
            logits = logits + self.prior_scale * motion_prior
        return logits, states


def _space_to_depth_one_channel(x, downscale_factor: int):
    from onnxscript import opset18 as op
    return op.SpaceToDepth(x, blocksize=downscale_factor)


def export_onnx(net: ObserveNet) -> bytes:
    """The serialized ONNX model of ``ExportForm(net)`` at batch 1 (about 10 s: torch.export)."""
    import onnxscript  # noqa: F401  (the exporter's dependency: a clear ImportError here)
    cfg = net.config
    cells, k = cfg.grid_cells, cfg.horizon_frames
    args = [torch.zeros(1, cfg.tau_i, cells, cells), torch.zeros(1, cells, cells), torch.zeros(1, cfg.tau_i, 4)]
    if cfg.motion_prior and not cfg.next_state_only:
        args.append(torch.zeros(1, k, cells, cells))
    outputs = ["states"] if cfg.next_state_only else ["grid_logits", "states"]
    form = ExportForm(net)
    was_training = net.training
    form.eval()  # the net with it: a module in training (the closed-loop callback) gets its mode back
    buffer = io.BytesIO()
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # its notes on optional packages (torchvision) it skips
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # and on torch.export internals
            program = torch.onnx.export(
                form, tuple(args), dynamo=True, verbose=False, input_names=list(INPUTS[:len(args)]),
                output_names=outputs,
                custom_translation_table={torch.ops.aten.pixel_unshuffle.default: _space_to_depth_one_channel})
    finally:
        exporter_log.setLevel(level)
        net.train(was_training)
    program.save(buffer)
    return buffer.getvalue()


class OnnxForward:
    """``ObserveNet.forward`` at batch 1 by ONNX Runtime on ``threads`` CPU threads:
    __call__(past_grids (1, T, H, W), route (1, H, W), past_states (1, T, 4)[, motion_prior
    (1, K, H, W)]) float32 numpy -> (grid_logits (1, K, H, W) or None, states (1, K, 4))."""

    def __init__(self, net: ObserveNet, threads: int = 1):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - onnxruntime is a dependency
            raise ImportError("predict backend='onnxruntime' needs the onnxruntime package "
                              "(pip install onnxruntime onnxscript)") from e
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"OnnxForward threads must be an integer >= 1, got {threads!r}")
        self.config = net.config
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only
        self.session = ort.InferenceSession(export_onnx(net), options, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]

    def __call__(self, past_grids: np.ndarray, route: np.ndarray, past_states: np.ndarray,
                 motion_prior: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
        given = (past_grids, route, past_states, motion_prior)[:len(self.input_names)]
        out = self.session.run(None, {name: np.ascontiguousarray(a, np.float32)
                                      for name, a in zip(self.input_names, given)})
        return (None, out[0]) if self.config.next_state_only else (out[0], out[1])
