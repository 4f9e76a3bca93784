"""ObserveNet, the pure ``nn.Module`` (no Lightning): past grids, past ego states and the
reference route in -> ``K`` future grids and ``K`` future ego states out, one branch per frame.

Layout (the paper's Fig. 5, after World Discovery Models): a convolutional encoder per past
frame, a recurrent core over the ``tau_i`` frames, and ``K = horizon_s / frame_dt_s`` output
branches. Everything runs at 1/8 of the grid's resolution except the first encoder layer
(1/4): grids enter through a space-to-depth (``pixel_unshuffle``) of 4 and leave through its
inverse, which keeps the 0.8 m cells exact at a fraction of full-resolution convolutions, so a
90K-sample epoch is practical on a CPU.

Two cores are offered, to be compared at equal cost (``core``):
  "convgru": a convolutional GRU on the (C, H/8, W/8) feature maps: keeps the spatial layout;
  "gru": a GRU over the flattened encoding of each frame: spatial layout only through a linear map.

Each grid branch ``k`` starts from the core's last hidden map and the newest frame's encoding
and has its own weights (grouped convolutions, ``groups=K``, are exactly ``K`` separate
branches computed in one call); its output logit map is added to ``skip_gain_k * (2 I^t - 1)``
so that an untrained network already predicts "nothing moves" (copy-last) and learns the
change. With ``motion_prior`` (the default) branch ``k`` also takes the constant-velocity
extrapolation ``C^{t+k}`` of the input (OpenCV dense flow between the two newest frames,
``observenet.perception.motion``), as 16 sub-pixel channels at 1/4 resolution and as a second
skip ``prior_gain_k * (2 C^{t+k} - 1)``: the network starts from the two classic predictors and
learns where each is wrong. Without it (``motion_prior=False``) the recurrent core must infer
motion from the frames alone, which it had not learned after 8,000 training windows (see the
README's training section). State branch ``k`` is a linear head on pooled features and the past states.

Frames and units: every input and output is in the ego frame at the anchor time ``t`` (the
newest past frame); states are ``[x_m, y_m, v_mps, phi_rad]``, scaled inside the network by
``STATE_SCALE`` so that all four are of order one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional

import torch
from torch import nn
from torch.nn import functional as F

from ..errors import is_int, need
from ..perception.motion import FLOWS, constant_velocity_batch
from ..data.dataset import horizon_frames
from ..data.windows import WINDOW
from .hparams import DEFAULTS

SPACE_TO_DEPTH = 4
CORES = ("convgru", "gru")  # the recurrent core: a ConvGRU over maps, or a GRU over a flat vector
# x, y (m), v (m/s), phi (rad) -> order one: positions within the 5 s horizon reach ~100 m
STATE_SCALE = (20.0, 20.0, 10.0, 1.0)
GRU_SQUEEZE = 8  # channels of the "gru" core's flattened input


@dataclass(frozen=True)
class ObserveNetConfig:
    """Sizes of ObserveNet. ``grid_cells`` must be a multiple of 8."""

    grid_cells: int = 128  # H = W of the input and output grids
    tau_i: int = WINDOW.tau_i  # past frames in
    horizon_frames: int = horizon_frames(WINDOW.horizon_s, WINDOW.frame_dt_s)  # K future frames out
    core: str = DEFAULTS.core  # "convgru" | "gru"
    enc_channels: tuple[int, int] = tuple(DEFAULTS.enc_channels)  # at H/4 and H/8
    hidden_channels: int = DEFAULTS.hidden_channels  # recurrent state: (hidden, H/8, W/8) maps, or hidden*8 features for "gru"
    branch_channels: int = DEFAULTS.branch_channels  # per output branch
    next_state_only: bool = False  # the paper's third ablation: only the t+1 branch, states only
    motion_prior: bool = DEFAULTS.motion_prior  # branch k also sees the constant-velocity extrapolation of the input
    prior_flow: str = DEFAULTS.prior_flow  # the prior's dense flow (``motion.FLOWS``); not a weight: no shape change
    prior_gap_s: Optional[float] = DEFAULTS.prior_gap_s  # its flow from the frame this long before the newest; not a weight

    def __post_init__(self) -> None:
        """Raises ConfigError ``<field>=<value>: <allowed>`` for the first field out of range."""
        for name in ("grid_cells", "tau_i", "horizon_frames", "hidden_channels", "branch_channels"):
            value = getattr(self, name)
            need(is_int(value) and value >= 1, name, value, "must be an integer >= 1")
        need(self.prior_flow in FLOWS, "prior_flow", self.prior_flow, f"choose from {', '.join(FLOWS)}")
        need(self.prior_gap_s is None or (isinstance(self.prior_gap_s, (int, float)) and self.prior_gap_s > 0),
             "prior_gap_s", self.prior_gap_s, "a positive number of seconds, or null")
        need(self.grid_cells % (2 * SPACE_TO_DEPTH) == 0, "grid_cells", self.grid_cells,
             f"must be a multiple of {2 * SPACE_TO_DEPTH} (the grid's side in cells)")
        need(self.core in CORES, "core", self.core, f"choose from {', '.join(CORES)}")
        need(len(self.enc_channels) == 2 and all(is_int(c) and c >= 1 for c in self.enc_channels),
             "enc_channels", self.enc_channels, "two channel counts >= 1")
        need(not self.next_state_only or self.horizon_frames == 1, "horizon_frames", self.horizon_frames,
             "must be 1 with next_state_only=True (only the t+1 branch)")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["enc_channels"] = list(self.enc_channels)
        return d


def space_to_depth(x: torch.Tensor, s: int) -> torch.Tensor:
    """(N, C, H, W) -> (N, C*s*s, H/s, W/s), exactly ``F.pixel_unshuffle`` (channel c*s*s + i*s + j
    holds cell (i, j) of each s x s block) at about a third of its CPU time for our shapes."""
    n, c, h, w = x.shape
    return x.reshape(n, c, h // s, s, w // s, s).permute(0, 1, 3, 5, 2, 4).reshape(n, c * s * s, h // s, w // s)


def depth_to_space(x: torch.Tensor, s: int) -> torch.Tensor:
    """(N, C*s*s, h, w) -> (N, C, h*s, w*s), exactly ``F.pixel_shuffle``."""
    n, cs, h, w = x.shape
    c = cs // (s * s)
    return x.reshape(n, c, s, s, h, w).permute(0, 1, 4, 2, 5, 3).reshape(n, c, h * s, w * s)


class ConvGRUCell(nn.Module):
    """GRU with 3x3 convolutions: x (B, Cx, h, w), h (B, Ch, h, w) -> h' (B, Ch, h, w)."""

    def __init__(self, in_channels: int, hidden_channels: int):
        super().__init__()
        self.gates = nn.Conv2d(in_channels + hidden_channels, 2 * hidden_channels, 3, padding=1)
        self.candidate = nn.Conv2d(in_channels + hidden_channels, hidden_channels, 3, padding=1)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        n = torch.tanh(self.candidate(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * n

    def scan(self, xs: torch.Tensor) -> torch.Tensor:
        """xs (B, T, Cx, h, w) -> the hidden map after ``forward`` over the T frames from h = 0.
        A channels-last ``xs`` (the encoder's) keeps that layout for the inputs' convolution.

        The same arithmetic as T calls of ``forward``, reordered: a convolution of ``[x, h]`` is
        the sum of one of ``x`` and one of ``h``, so the inputs' share of both convolutions runs
        once for all B*T frames (a batch that takes oneDNN's fast path, where a batch-1 step
        falls to PyTorch's native convolution) and only the hidden state's share runs per step;
        at the first step h = 0 has none.
        """
        b, t, cx = xs.shape[:3]
        ch = self.candidate.out_channels
        w_x = torch.cat([self.gates.weight[:, :cx], self.candidate.weight[:, :cx]], 0)
        bias = torch.cat([self.gates.bias, self.candidate.bias])
        from_x = F.conv2d(xs.flatten(0, 1), w_x, bias, padding=1)
        from_x = from_x.contiguous().unflatten(0, (b, t))  # (B, T, 3 Ch, h, w); per-step slices contiguous
        w_gates_h = self.gates.weight[:, cx:].contiguous()
        w_cand_h = self.candidate.weight[:, cx:].contiguous()
        h = torch.sigmoid(from_x[:, 0, :ch]) * torch.tanh(from_x[:, 0, 2 * ch:])  # z * n from h = 0
        for i in range(1, t):
            gates_x, cand_x = from_x[:, i, :2 * ch], from_x[:, i, 2 * ch:]
            z, r = torch.sigmoid(gates_x + F.conv2d(h, w_gates_h, padding=1)).chunk(2, 1)
            n = torch.tanh(cand_x + F.conv2d(r * h, w_cand_h, padding=1))
            h = h + z * (n - h)
        return h


class ObserveNet(nn.Module):
    """forward(past_grids (B, tau_i, H, W), route (B, H, W), past_states (B, tau_i, 4))
    -> (grid_logits (B, K, H, W) or None with ``next_state_only``, states (B, K, 4)).

    Grids are occupancy in [0, 1] (``sigmoid(grid_logits)`` is the predicted probability);
    states are ``[x_m, y_m, v_mps, phi_rad]`` in the ego frame at the newest past frame.
    """

    def __init__(self, config: ObserveNetConfig = ObserveNetConfig()):
        super().__init__()
        self.config = cfg = config
        c1, c2 = cfg.enc_channels
        s = SPACE_TO_DEPTH
        self.low = cfg.grid_cells // (2 * s)  # side of the core's maps
        self.register_buffer("state_scale", torch.tensor(STATE_SCALE), persistent=False)
        # encoder, shared by the past frames: [grid, route] -> (c2, H/8, W/8)
        self.enc1 = nn.Conv2d(2 * s * s, c1, 3, padding=1)
        self.enc2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.enc_state = nn.Linear(4, c2)  # the frame's ego state as a per-channel bias
        ch = cfg.hidden_channels
        if cfg.core == "convgru":
            self.core = ConvGRUCell(c2, ch)
        else:
            # squeeze to GRU_SQUEEZE channels before flattening so that its cost matches the ConvGRU's
            flat = GRU_SQUEEZE * self.low * self.low
            self.core_squeeze = nn.Conv2d(c2, GRU_SQUEEZE, 1)
            self.core_in = nn.Linear(flat, ch * 8)
            self.core = nn.GRUCell(ch * 8, ch * 8)
            self.core_out = nn.Linear(ch * 8, flat)
            self.core_expand = nn.Conv2d(GRU_SQUEEZE, ch, 1)
        k, cb = cfg.horizon_frames, cfg.branch_channels
        if not cfg.next_state_only:
            # K grid branches, each (ch + c2) -> cb at H/8 -> cb at H/4 -> s*s sub-pixels -> (H, W)
            self.branch1 = nn.Conv2d(ch + c2, k * cb, 3, padding=1)
            self.branch_up = nn.ConvTranspose2d(k * cb, k * cb, 2, stride=2, groups=k)
            prior_ch = s * s if cfg.motion_prior else 0
            self.branch2 = nn.Conv2d(k * (cb + prior_ch), k * cb, 3, padding=1, groups=k)
            self.branch_out = nn.Conv2d(k * cb, k * s * s, 1, groups=k)
            # start from "nothing moves" (copy-last) or, with the motion prior, from the average of
            # copy-last and constant velocity: where they disagree the logit starts at 0 (p = 0.5)
            gain = 2.0 if cfg.motion_prior else 4.0
            self.skip_gain = nn.Parameter(torch.full((k,), gain))
            self.prior_gain = nn.Parameter(torch.full((k,), gain)) if cfg.motion_prior else None
            self.skip_bias = nn.Parameter(torch.zeros(k))
        # K state branches on pooled features and the past states
        pooled = ch + c2 + 4 * cfg.tau_i
        self.state_trunk = nn.Sequential(nn.Linear(pooled, 128), nn.ReLU())
        self.state_out = nn.Linear(128, k * 4)

    def encode(self, past_grids: torch.Tensor, route: torch.Tensor, past_states: torch.Tensor) -> torch.Tensor:
        """(B, T, H, W), (B, H, W), (B, T, 4) -> per-frame features (B*T, c2, H/8, W/8), channels-last.

        ``enc1`` sees each frame's [grid, route] pair, but the route is the same in all T frames:
        a convolution of the pair is the sum of one of the grid and one of the route, so the
        route's share runs once per window instead of T times (the same arithmetic, reordered).
        From ``enc1`` on the maps are channels-last, where oneDNN runs ``enc2`` and the core's
        input convolution at about half their time in the default layout.
        """
        b, t, h, w = past_grids.shape
        s = SPACE_TO_DEPTH
        return self.encode_blocks(space_to_depth(past_grids.reshape(b * t, 1, h, w), s),
                                  space_to_depth(route.unsqueeze(1), s), past_states)

    def encode_blocks(self, grid_blocks: torch.Tensor, route_blocks: torch.Tensor,
                      past_states: torch.Tensor) -> torch.Tensor:
        """``encode`` after the space-to-depth of its grids and route:
        (B*T, s*s, H/4, W/4), (B, s*s, H/4, W/4), (B, T, 4) -> (B*T, c2, H/8, W/8)."""
        b, t = past_states.shape[:2]
        n = SPACE_TO_DEPTH ** 2
        weight = self.enc1.weight  # (c1, 2 s*s, 3, 3): the grid's s*s input channels, then the route's
        x = F.conv2d(grid_blocks, weight[:, :n], padding=1)
        from_route = F.conv2d(route_blocks, weight[:, n:], self.enc1.bias, padding=1)
        x = F.relu(x.unflatten(0, (b, t)) + from_route.unsqueeze(1), inplace=True).flatten(0, 1)
        x = self.enc2(x.contiguous(memory_format=torch.channels_last))
        x = x + self.enc_state(past_states.reshape(b * t, 4) / self.state_scale)[:, :, None, None]
        return F.relu(x, inplace=True)

    def forward(self, past_grids: torch.Tensor, route: torch.Tensor, past_states: torch.Tensor,
                motion_prior: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor]:
        """motion_prior: (B, K, H, W) ``constant_velocity(..., flow=prior_flow)`` of ``past_grids``
        (computed here, on the CPU, when not given; the DataLoader's workers give it in training)."""
        cfg = self.config
        b, t, h, w = past_grids.shape
        if t != cfg.tau_i or h != cfg.grid_cells or w != cfg.grid_cells:
            raise ValueError(f"past_grids has shape {tuple(past_grids.shape)}; this ObserveNet expects "
                             f"(B, {cfg.tau_i}, {cfg.grid_cells}, {cfg.grid_cells})")
        feats = self.encode(past_grids, route, past_states).unflatten(0, (b, t))  # (B, T, c2, H/8, W/8)
        joint = self.joint_features(feats)
        states = self.predict_states(joint, past_states)
        if cfg.next_state_only:
            return None, states
        k = cfg.horizon_frames
        # in place where autograd allows it (on a convolution's or a copy's output): for these
        # element-wise steps a fresh tensor's memory costs more than the arithmetic
        y = F.relu(self.branch1(joint), inplace=True)
        if cfg.motion_prior and motion_prior is None:
            if cfg.prior_gap_s is not None:
                raise ValueError(f"this ObserveNet's motion prior takes its flow from the lidar frame prior_gap_s="
                                 f"{cfg.prior_gap_s} s before the newest, which past_grids lacks: pass motion_prior "
                                 f"(ObserveNetModule.predict and WindowDataset compute it)")
            motion_prior = constant_velocity_batch(past_grids, k, cfg.prior_flow).to(past_grids.device)
        y = self._branch_up(y, motion_prior if cfg.motion_prior else None)
        y = F.relu(self.branch2(y), inplace=True)
        y = self._branch_out(y)  # (B, K, s*s, H/4, W/4)
        logits = depth_to_space(y.flatten(0, 1), SPACE_TO_DEPTH).reshape(b, k, h, w)
        # + skip_gain (2 I^t - 1) + skip_bias [+ prior_gain (2 C - 1)], with the constants gathered
        newest = past_grids[:, -1:]  # (B, 1, H, W)
        logits = logits.add_(self.skip_offset().view(1, k, 1, 1)).addcmul_((2 * self.skip_gain).view(1, k, 1, 1), newest)
        if cfg.motion_prior:
            logits = logits.addcmul_((2 * self.prior_gain).view(1, k, 1, 1), motion_prior)
        return logits, states

    def skip_offset(self) -> torch.Tensor:
        """(K,) the skips' constant: ``skip_bias - skip_gain [- prior_gain]``, what
        ``skip_gain (2 I - 1) + skip_bias [+ prior_gain (2 C - 1)]`` adds beside its two products."""
        offset = self.skip_bias - self.skip_gain
        return offset - self.prior_gain if self.config.motion_prior else offset

    def joint_features(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, T, c2, H/8, W/8) per-frame features -> (B, ch + c2, H/8, W/8): the recurrent core's
        last hidden map beside the newest frame's features, what every branch starts from."""
        b, t = feats.shape[:2]
        ch = self.config.hidden_channels
        if self.config.core == "convgru":
            core_map = self.core.scan(feats)
        else:
            hid = feats.new_zeros(b, ch * 8)
            squeezed = self.core_squeeze(feats.flatten(0, 1))  # (B*T, GRU_SQUEEZE, H/8, W/8)
            x = self.core_in(squeezed.reshape(b, t, -1))  # (B, T, ch*8)
            for i in range(t):
                hid = self.core(x[:, i], hid)
            core_map = F.relu(self.core_expand(self.core_out(hid).reshape(b, GRU_SQUEEZE, self.low, self.low)))
        return torch.cat([core_map, feats[:, -1]], 1)

    def predict_states(self, joint: torch.Tensor, past_states: torch.Tensor) -> torch.Tensor:
        """(B, ch + c2, H/8, W/8), (B, T, 4) -> (B, K, 4) future ``[x_m, y_m, v_mps, phi_rad]``."""
        b, t = past_states.shape[:2]
        # the state head stays float32 under a bfloat16 autocast: an 8-bit mantissa would round
        # a predicted position 60 m ahead to 0.25 m
        with torch.autocast(joint.device.type, enabled=False):
            pooled = torch.cat([joint.float().mean((2, 3)),
                                past_states.float().reshape(b, -1) / self.state_scale.repeat(t)], 1)
            states = self.state_out(self.state_trunk(pooled)).reshape(b, self.config.horizon_frames, 4)
            # predicted positions relative to the anchor (the origin), v and phi as they are
            return states * self.state_scale

    def _branch_up(self, y: torch.Tensor, motion_prior: torch.Tensor | None = None) -> torch.Tensor:
        """relu(branch_up(y)), each branch's maps followed by its share of
        ``space_to_depth(motion_prior)`` when that is given: the grouped ``branch2``'s input.
        (B, K*cb, h, w), (B, K, 8h, 8w) or None -> (B, K*(cb [+ s*s]), 2h, 2w), branch-major channels.

        ``branch_up`` (a 2x2, stride-2 transposed convolution with groups=K) runs as one batched
        matrix product: its kernel never overlaps itself, so each input cell maps to its own 2x2
        output block. Both parts are copied straight into their channels of one tensor, where a
        ``torch.cat`` would copy them once more.
        """
        conv = self.branch_up
        b, _, hh, ww = y.shape
        k = self.config.horizon_frames
        cb = conv.out_channels // k
        s = SPACE_TO_DEPTH
        weight = conv.weight.reshape(k, -1, cb * 4).transpose(1, 2)  # (K, cb_out*2*2, cb_in)
        up = torch.matmul(weight, y.reshape(b, k, -1, hh * ww))  # (B, K, cb_out*2*2, h*w)
        up = up.view(b, k, cb, 4, hh * ww).add_(conv.bias.view(1, k, cb, 1, 1)).relu_()
        out = y.new_empty(b, k, cb + (0 if motion_prior is None else s * s), 2 * hh, 2 * ww)
        # the 2x2 blocks into place: channel (c, i, j) at (row, col) -> channel c at (2 row + i, 2 col + j)
        out[:, :, :cb].unflatten(3, (hh, 2)).unflatten(5, (ww, 2)).copy_(
            up.view(b, k, cb, 2, 2, hh, ww).permute(0, 1, 2, 5, 3, 6, 4))
        if motion_prior is not None:  # space_to_depth of s, into the last s*s channels
            out[:, :, cb:].unflatten(2, (s, s)).copy_(
                motion_prior.reshape(b, k, 2 * hh, s, 2 * ww, s).permute(0, 1, 3, 5, 2, 4))
        return out.flatten(1, 2)

    def _branch_out(self, y: torch.Tensor) -> torch.Tensor:
        """``branch_out`` (a 1x1 convolution with groups=K) as one batched matrix product:
        (B, K*cb, h, w) -> (B, K, s*s, h, w). PyTorch runs a batch-1 grouped 1x1 convolution on one
        thread as K separate native convolutions, each with a copy of its input slice."""
        conv = self.branch_out
        b, _, hh, ww = y.shape
        k = self.config.horizon_frames
        weight = conv.weight.reshape(k, conv.out_channels // k, -1)  # (K, s*s, cb)
        out = torch.matmul(weight, y.reshape(b, k, -1, hh * ww)).add_(conv.bias.view(k, -1, 1))
        return out.reshape(b, k, -1, hh, ww)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
