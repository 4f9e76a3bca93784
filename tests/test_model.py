"""ObserveNet (pure network), ObserveNetModule (losses, checkpoints, predict) and the
prediction metrics with their baselines."""

import math

import lightning as L
import numpy as np
import pytest
import torch
from torch.nn import functional as F
from torch.utils.data import DataLoader

from observenet.data.dataset import to_frame
from observenet.memory import AugmentedMemory
from observenet.model import CheckpointMismatch, ObserveNet, ObserveNetConfig, ObserveNetModule
from observenet.model.metrics import StepAccumulator, constant_velocity, copy_last
from observenet.perception import GridSpec, rasterise_route

from conftest import assert_same_outputs, turning_memory

SMALL = dict(grid_size_m=25.6, grid_resolution_m=0.8)  # 32 x 32 cells: fast


def batch(b=2, t=5, k=4, cells=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    past = (torch.rand(b, t, cells, cells, generator=g) < 0.05).float()
    return {"past_grids": past, "route": torch.zeros(b, cells, cells),
            "past_states": torch.randn(b, t, 4, generator=g),
            "future_grids": past[:, -1:].expand(b, k, cells, cells).clone(),
            "future_states": torch.randn(b, k, 4, generator=g),
            "future_moving": torch.zeros(b, k, cells, cells)}


@pytest.mark.parametrize("core", ["convgru", "gru"])
@pytest.mark.parametrize("horizon_s", [1.0, 2.0, 5.0, 10.0, 20.0])
def test_output_shapes_follow_the_horizon(core, horizon_s):
    k = int(horizon_s / 0.5)
    net = ObserveNet(ObserveNetConfig(grid_cells=32, tau_i=5, horizon_frames=k, core=core))
    b = batch(k=k)
    logits, states = net(b["past_grids"], b["route"], b["past_states"])
    assert logits.shape == (2, k, 32, 32)
    assert states.shape == (2, k, 4)
    assert torch.isfinite(logits).all() and torch.isfinite(states).all()


def test_next_state_only_has_one_state_branch_and_no_grids():
    net = ObserveNet(ObserveNetConfig(grid_cells=32, horizon_frames=1, next_state_only=True))
    b = batch(k=1)
    logits, states = net(b["past_grids"], b["route"], b["past_states"])
    assert logits is None and states.shape == (2, 1, 4)
    with pytest.raises(ValueError, match=r"horizon_frames=10: must be 1 with next_state_only"):
        ObserveNetConfig(horizon_frames=10, next_state_only=True)


def test_branches_are_independent():
    """Perturbing branch k's weights changes only output k: one separate branch per frame."""
    net = ObserveNet(ObserveNetConfig(grid_cells=32, horizon_frames=4))
    b = batch(k=4)
    with torch.no_grad():
        before, _ = net(b["past_grids"], b["route"], b["past_states"])
        cb = net.config.branch_channels
        net.branch2.weight[2 * cb:3 * cb] += 0.5  # the grouped conv's weights of branch 2
        after, _ = net(b["past_grids"], b["route"], b["past_states"])
    changed = (after - before).abs().flatten(2).amax(2).amax(0)
    assert changed[2] > 1e-3
    assert torch.all(changed[[0, 1, 3]] == 0)


def test_fast_paths_are_the_plain_layers():
    """ConvGRUCell.scan is T calls of its forward from h = 0, and the branch head's batched
    product is the grouped 1x1 convolution it replaces, on a batch of 3 and of 1."""
    from observenet.model.network import ConvGRUCell, space_to_depth

    torch.manual_seed(0)
    cell = ConvGRUCell(6, 4)
    xs = torch.randn(3, 5, 6, 8, 8)
    h = torch.zeros(3, 4, 8, 8)
    for i in range(5):
        h = cell(xs[:, i], h)
    assert torch.allclose(cell.scan(xs), h, atol=1e-6)
    assert torch.allclose(cell.scan(xs[:1]), h[:1], atol=1e-6)

    net = ObserveNet(ObserveNetConfig(grid_cells=32, horizon_frames=3))
    conv = net.branch_out
    for b in (3, 1):
        y = torch.randn(b, conv.in_channels, 8, 8)
        plain = conv(y).reshape(b, 3, -1, 8, 8)
        assert torch.allclose(net._branch_out(y), plain, atol=1e-6)
        y = torch.randn(b, net.branch_up.in_channels, 4, 4)
        up = F.relu(net.branch_up(y))
        assert torch.allclose(net._branch_up(y), up, atol=1e-6)
        # with the motion prior: each branch's up-sampled maps, then its space_to_depth sub-pixels
        prior = torch.rand(b, 3, 32, 32)
        both = torch.cat([up.unflatten(1, (3, -1)), space_to_depth(prior.flatten(0, 1)[:, None], 4).unflatten(0, (b, 3))], 2)
        assert torch.allclose(net._branch_up(y, prior), both.flatten(1, 2), atol=1e-6)
        # and the same gradients, in place or not
        y.requires_grad_(True)
        weights = torch.randn_like(both.flatten(1, 2))
        grads = []
        for out in (lambda: net._branch_up(y, prior), lambda: torch.cat(
                [F.relu(net.branch_up(y)).unflatten(1, (3, -1)),
                 space_to_depth(prior.flatten(0, 1)[:, None], 4).unflatten(0, (b, 3))], 2).flatten(1, 2)):
            net.zero_grad()
            y.grad = None
            (out() * weights).sum().backward()
            grads.append((y.grad.clone(), net.branch_up.weight.grad.clone(), net.branch_up.bias.grad.clone()))
        for fast, plain in zip(*grads):
            assert torch.allclose(fast, plain, atol=1e-5)


def test_encoder_is_the_plain_layers_on_each_frames_grid_and_route():
    """``encode`` runs enc1's route share once per window; the result is enc1 and enc2 on each
    frame's stacked [grid, route] pair, as the layers are written."""
    from observenet.model.network import space_to_depth

    torch.manual_seed(0)
    net = ObserveNet(ObserveNetConfig(grid_cells=32, tau_i=5, horizon_frames=2))
    b = batch(b=3, k=2)
    b["route"] = (torch.rand(3, 32, 32) < 0.1).float()
    grids, route, states = b["past_grids"], b["route"], b["past_states"]
    stacked = torch.stack([grids, route.unsqueeze(1).expand_as(grids)], 2).flatten(0, 1)  # (B*T, 2, H, W)
    x = F.relu(net.enc1(space_to_depth(stacked, 4)))
    plain = F.relu(net.enc2(x) + net.enc_state(states.flatten(0, 1) / net.state_scale)[:, :, None, None])
    fast = net.encode(grids, route, states)
    assert fast.shape == plain.shape == (15, 48, 4, 4)
    assert torch.allclose(fast, plain, atol=1e-5)
    # the route matters, once per window: a different route changes every frame's features
    other = net.encode(grids, torch.zeros_like(route), states)
    assert (other - fast).abs().flatten(1).amax(1).min() > 1e-4


def test_wrong_input_shape_names_the_expected_one():
    net = ObserveNet(ObserveNetConfig(grid_cells=32, tau_i=5, horizon_frames=2))
    b = batch(t=3, k=2)
    with pytest.raises(ValueError, match=r"expects \(B, 5, 32, 32\)"):
        net(b["past_grids"], b["route"], b["past_states"])


@pytest.mark.parametrize("grid_loss", ["mse", "bce", "focal"])
def test_loss_decreases_on_a_handful_of_windows(grid_loss):
    torch.manual_seed(0)
    module = ObserveNetModule(**SMALL, horizon_s=2.0, grid_loss=grid_loss, lr=3e-3)
    b = batch(b=4, k=4)
    # a moving block: the targets are not the newest frame, so there is something to learn
    for j in range(4):
        b["future_grids"][:, j] = torch.roll(b["past_grids"][:, -1], shifts=j + 1, dims=2)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = module.losses(b)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0], losses[::10]


@pytest.mark.parametrize("grid_loss", ["mse", "bce", "focal"])
@pytest.mark.parametrize("exponent", [0.0, 1.0])
def test_moving_weight_scales_exactly_the_moving_cells_loss(grid_loss, exponent):
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 8, 8, generator=g)  # steps at 0.5, 1.0 and 1.5 s
    target = (torch.rand(2, 3, 8, 8, generator=g) < 0.2).float()
    at_1s, at_1_5s = torch.zeros_like(target), torch.zeros_like(target)
    at_1s[0, 1, 2, 3] = 1.0
    at_1_5s[1, 2, 5, 5] = 1.0
    moving = at_1s + at_1_5s
    plain = ObserveNetModule(**SMALL, horizon_s=1.5, grid_loss=grid_loss, moving_weight=0.0)
    weighted = ObserveNetModule(**SMALL, horizon_s=1.5, grid_loss=grid_loss, moving_weight=9.0,
                                moving_weight_exponent=exponent)

    def share(mask):  # a cell's term in the plain loss: every other cell made exact (logit +-50)
        return plain.grid_loss(logits * mask + 50 * (2 * target - 1) * (1 - mask), target).item()
    with torch.no_grad():
        base = plain.grid_loss(logits, target).item()
        extra = weighted.grid_loss(logits, target, moving).item() - base
    # the loss is a mean over cells: a moving cell at t_k counts 1 + 9 (t_k / 1 s)^exponent times
    assert extra == pytest.approx(9.0 * (share(at_1s) + 1.5 ** exponent * share(at_1_5s)), rel=1e-4)
    assert weighted.grid_loss(logits, target, torch.zeros_like(moving)).item() == pytest.approx(base)
    with pytest.raises(ValueError, match="future_moving"):
        weighted.grid_loss(logits, target)
    plain.grid_loss(logits, target)  # without the weight, no moving layer is needed
    with pytest.raises(ValueError, match="moving_weight"):
        ObserveNetModule(**SMALL, moving_weight=-1.0)
    with pytest.raises(ValueError, match="moving_weight_exponent"):
        ObserveNetModule(**SMALL, moving_weight_exponent=3.0)


def test_non_finite_loss_stops_with_a_clear_message():
    module = ObserveNetModule(**SMALL, horizon_s=2.0)
    b = batch(k=4)
    b["past_states"][0, 0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite training loss.*ckpt_path=last"):
        module.training_step(b, 0)


def _windows(n=8, k=4):
    """n single windows, a list: a map-style dataset for the DataLoader."""
    return [{key: v[0] for key, v in batch(b=1, k=k, seed=i).items()} for i in range(n)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    module = ObserveNetModule(**SMALL, horizon_s=2.0, grid_loss="bce")
    trainer = L.Trainer(max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(d))
    trainer.fit(module, DataLoader(_windows(), batch_size=4))
    path = d / "model.ckpt"
    trainer.save_checkpoint(path)
    return path, module


def test_checkpoint_round_trip_without_hydra(checkpoint):
    path, trained = checkpoint
    loaded = ObserveNetModule.load_from_checkpoint(str(path), map_location="cpu")
    assert loaded.hparams.horizon_s == 2.0 and loaded.k == 4
    b = batch(k=4, seed=3)
    assert_same_outputs(trained, loaded, b["past_grids"], b["route"], b["past_states"])


def test_checkpoint_of_another_horizon_or_grid_fails_with_the_reason(checkpoint, tmp_path):
    path, _ = checkpoint
    with pytest.raises(CheckpointMismatch, match=r"horizon_s=2.0 \(expected 5.0\)"):
        ObserveNetModule.load(path, horizon_s=5.0)
    with pytest.raises(CheckpointMismatch, match=r"grid_size_m=25.6 \(expected 102.4\)"):
        ObserveNetModule.load(path, grid=GridSpec())
    assert ObserveNetModule.load(path, horizon_s=2.0, grid=GridSpec(**{"size_m": 25.6})).k == 4
    bad = tmp_path / "corrupt.ckpt"
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointMismatch, match="corrupt.ckpt cannot be read"):
        ObserveNetModule.load(bad)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ObserveNetModule.load(tmp_path / "missing.ckpt")


def test_predict_from_the_augmented_memory(checkpoint):
    _, module = checkpoint
    memory = AugmentedMemory(tau_i=5, frame_dt_s=0.5)
    route = np.stack([np.linspace(0, 50, 20), np.zeros(20)], 1)
    with pytest.raises(ValueError, match="holds 0 frames"):
        module.predict(memory, route)
    grid = np.zeros((32, 32), np.uint8)
    grid[5, 10] = 1
    for i in range(25):  # 2.5 s at the 10 Hz tick: 5 frames kept
        memory.push(0.1 * i, grid, [1.0 * i, 0.0, 10.0, 0.0])
    grids, states = module.predict(memory, route)
    assert grids.shape == (4, 32, 32) and grids.dtype == np.float32
    assert 0 <= grids.min() and grids.max() <= 1
    assert states.shape == (4, 4)


def test_predict_is_the_network_on_the_memory_in_the_newest_frame(small_module):
    module = small_module
    memory, route = turning_memory()
    grids, states = module.predict(memory, route)
    _, states_w, _ = memory.frames()
    anchor = np.asarray(states_w[-1], np.float64)[[0, 1, 3]]
    with torch.no_grad():
        logits, want_states = module.net(
            torch.from_numpy(memory.frames_in(spec=module.grid).astype(np.float32))[None],
            torch.from_numpy(rasterise_route(route, anchor, module.grid).astype(np.float32))[None],
            torch.from_numpy(to_frame(np.asarray(states_w, np.float64), anchor).astype(np.float32))[None])
    np.testing.assert_allclose(grids, torch.sigmoid(logits[0]).numpy(), atol=1e-6)
    np.testing.assert_allclose(states, want_states[0].numpy(), atol=1e-5)
    assert module.training  # predict leaves a training module as it found it
    # bfloat16 autocast: the same prediction to bfloat16's 3 digits; states come out float32
    grids16, states16 = module.predict(memory, route, precision="bf16")
    assert grids16.dtype == np.float32 and states16.dtype == np.float32
    assert not np.array_equal(grids16, grids)  # the autocast did apply
    np.testing.assert_allclose(grids16, grids, atol=0.005)
    np.testing.assert_allclose(states16, states, atol=0.01)
    with pytest.raises(ValueError, match="precision='fp16'"):
        module.predict(memory, route, precision="fp16")
    # another flow for the motion prior: the network on that flow's extrapolation of the memory
    frames = memory.frames_in(spec=module.grid).astype(np.float32)
    with torch.no_grad():
        logits_dis, _ = module.net(
            torch.from_numpy(frames)[None],
            torch.from_numpy(rasterise_route(route, anchor, module.grid).astype(np.float32))[None],
            torch.from_numpy(to_frame(np.asarray(states_w, np.float64), anchor).astype(np.float32))[None],
            torch.from_numpy(constant_velocity(frames, 4, "dis").astype(np.float32))[None])
    grids_dis, states_dis = module.predict(memory, route, prior_flow="dis")
    np.testing.assert_allclose(grids_dis, torch.sigmoid(logits_dis[0]).numpy(), atol=1e-6)
    assert not np.allclose(grids_dis, grids, atol=1e-3)  # the flows differ on these random grids
    np.testing.assert_array_equal(module.predict(memory, route, prior_flow="farneback")[0], grids)
    with pytest.raises(ValueError, match="prior_flow='lucas_kanade'"):
        module.predict(memory, route, prior_flow="lucas_kanade")


def test_the_prior_flow_feeds_the_network_and_the_baseline_stays_full_farneback():
    torch.manual_seed(0)
    module = ObserveNetModule(**SMALL, horizon_s=2.0, prior_flow="farneback_half").eval()
    b = batch(k=4, seed=5)
    past = torch.zeros(2, 5, 32, 32)
    for i in range(5):  # a 3 x 4 car moving diagonally, (1, 1) cell per frame: the two flows differ
        past[:, i, 4 + i:7 + i, 2 + i:6 + i] = 1
    b["past_grids"] = past
    from observenet.model.metrics import constant_velocity_batch
    half, full = (constant_velocity_batch(past, 4, f) for f in ("farneback_half", "farneback"))
    assert not torch.equal(half, full)
    with torch.no_grad():
        own = module(past, b["route"], b["past_states"])[0]
        assert torch.equal(own, module(past, b["route"], b["past_states"], half)[0])
        assert not torch.equal(own, module(past, b["route"], b["past_states"], full)[0])
    # test_step's const_vel baseline is full-resolution Farneback even when the batch's prior is not
    module.on_test_epoch_start()
    module.log = lambda *a, **k: None
    module.test_step({**b, "motion_prior": half}, 0)
    want = StepAccumulator(4)
    want.update(full, b["future_grids"], b["future_moving"])
    assert module._acc["const_vel"].compute() == want.compute()
    with pytest.raises(ValueError, match="prior_flow='lucas_kanade'"):
        ObserveNetModule(**SMALL, prior_flow="lucas_kanade")


def test_iou_and_dynamic_iou_on_hand_made_grids():
    target = torch.zeros(1, 1, 4, 4)
    target[0, 0, 0, :] = 1  # a static wall: 4 cells
    target[0, 0, 2, 2] = 1  # a moving car: 1 cell
    moving = torch.zeros_like(target)
    moving[0, 0, 2, 2] = 1
    pred = torch.zeros_like(target)
    pred[0, 0, 0, :2] = 1  # half the wall
    pred[0, 0, 2, 1] = 1  # the car one cell off
    acc = StepAccumulator(1)
    acc.update(pred, target, moving)
    m = acc.compute()
    assert m["iou"][0] == pytest.approx(2 / 6)  # tp 2 (wall), fp 1, fn 2 wall + 1 car
    assert m["mse"][0] == pytest.approx(4 / 16)
    # dynamic: the wall's cells are excluded; the car is missed and one free cell is wrong
    assert m["dyn_iou"][0] == 0.0
    acc = StepAccumulator(1)
    acc.update(target, target, moving)
    assert acc.compute()["dyn_iou"][0] == 1.0 and acc.compute()["iou"][0] == 1.0


@pytest.mark.parametrize("flow", ["farneback", "farneback_half", "dis"])
def test_copy_last_and_constant_velocity_baselines(flow):
    g = np.zeros((2, 64, 64), np.uint8)
    g[0, 30:33, 10:16] = 1
    g[1, 30:33, 14:20] = 1  # 4 cells to the right per frame
    g[:, 5, :] = 1  # a static wall
    out = constant_velocity(g, 3, flow)
    for j in range(3):
        rows, cols = np.nonzero(out[j, 20:])
        assert abs(cols.min() - (14 + 4 * (j + 1))) <= 1 and abs(cols.max() - (19 + 4 * (j + 1))) <= 1
        assert out[j, 5].sum() == 64  # the wall stays
    past = torch.from_numpy(g[None].astype(np.float32))
    assert torch.equal(copy_last(past, 3)[0, 2], past[0, -1])
    assert math.isclose(float(out.sum()) / 3, float(g[1].sum()), rel_tol=0.15)
    with pytest.raises(ValueError, match="flow='lucas_kanade'"):
        constant_velocity(g, 3, "lucas_kanade")


@pytest.mark.parametrize("shape", [(5, 2, 128, 128), (10, 1, 128, 128), (3, 2, 64, 32)])
def test_space_to_depth_is_pixel_unshuffle_and_depth_to_space_its_inverse(shape):
    from observenet.model.network import depth_to_space, space_to_depth

    x = torch.rand(shape)
    y = space_to_depth(x, 4)
    assert torch.equal(y, F.pixel_unshuffle(x, 4))
    assert torch.equal(depth_to_space(y, 4), x)
    assert torch.equal(depth_to_space(y, 4), F.pixel_shuffle(y, 4))


def test_reliability_bins_probabilities_per_step_and_domain_and_counts_the_cars_kept():
    from observenet.model.calibration import Reliability

    # one window, 2 steps, 4 x 4 cells: a 2 x 2 moving car, a 1 x 2 wall, the rest free
    target = torch.zeros(1, 2, 4, 4)
    moving = torch.zeros(1, 2, 4, 4)
    target[:, :, :2, :2] = moving[:, :, :2, :2] = 1
    target[:, :, 3, 2:] = 1
    prob = torch.full((1, 2, 4, 4), 0.05)
    prob[:, 0, :2, :2] = 0.65  # step 1: the car at 0.65
    prob[:, 1, :2, :2] = 0.25  # step 2: the car fades to 0.25, below the planner's 0.3
    prob[:, :, 3, 2:] = 0.95
    rel = Reliability(k=2, bins=10, threshold=0.3)
    rel.update(prob, target, moving)
    out = rel.compute()
    dyn, sta = out["dynamic"], out["static"]
    # dynamic domain: the car and the 10 free cells (the wall is the static scene's)
    assert sum(dyn["cells"][0]) == 14 and dyn["cells"][0][0] == 10 and dyn["cells"][0][6] == 4
    assert dyn["freq"][0][6] == 1.0 and dyn["freq"][0][0] == 0.0 and dyn["mean_p"][0][6] == pytest.approx(0.65)
    # ECE: the free cells miss by 0.05 (10 of 14 cells), the car by 0.35 at step 1 and 0.75 at step 2
    assert dyn["ece"][0] == pytest.approx((10 * 0.05 + 4 * 0.35) / 14)
    assert dyn["ece"][1] == pytest.approx((10 * 0.05 + 4 * 0.75) / 14)
    # open: the dynamic cells 3 or more rows from the wall (row 0): two car cells, two free ones
    op = out["open"]
    assert sum(op["cells"][0]) == 4 and op["cells"][0][6] == 2 and op["cells"][0][0] == 2 and op["freq"][0][6] == 1.0
    # static domain: the wall (at 0.95, occupied) and the 10 free cells
    assert sum(sta["cells"][0]) == 12 and sta["freq"][0][9] == 1.0
    assert out["car_mean_p"] == pytest.approx([0.65, 0.25]) and out["car_kept"] == [1.0, 0.0]


def test_a_short_gap_prior_is_computed_from_the_memory_and_never_guessed():
    """model.prior_gap_s: ObserveNetModule.predict takes the prior's flow from the memory's lidar
    frame 0.2 s before the newest (as the closed loop's const_vel does), and the bare forward
    refuses to compute a two-frame prior in its place."""
    from conftest import turning_memory
    from observenet.memory import motion_prior, network_inputs
    from observenet.predictors import ConstantVelocity

    module = ObserveNetModule(grid_size_m=25.6, horizon_s=1.0, prior_gap_s=0.2)
    memory, route = turning_memory(32)
    grids, states, route_grid = network_inputs(memory, route, module.grid)
    with pytest.raises(ValueError, match="prior_gap_s=0.2"):
        module.net(torch.from_numpy(grids)[None], torch.from_numpy(route_grid)[None], torch.from_numpy(states)[None])
    prior = motion_prior(memory, grids, module.k, "farneback", 0.2, module.grid)
    assert memory.recent_in(2, module.grid) is not None
    with torch.no_grad():
        logits, _ = module.net(torch.from_numpy(grids)[None], torch.from_numpy(route_grid)[None],
                               torch.from_numpy(states)[None], torch.from_numpy(prior.astype(np.float32))[None])
    prob, _ = module.predict(memory, route)
    np.testing.assert_allclose(prob, torch.sigmoid(logits[0]).numpy(), atol=1e-6)
    cv = ConstantVelocity(tau_i=5, frame_dt_s=0.5, horizon_s=1.0, grid=module.grid, prior_gap_s=0.2)
    np.testing.assert_array_equal(cv.predict(memory, route).grids, prior)
    with pytest.raises(ValueError, match="shorter than frame_dt_s"):
        ObserveNetModule(grid_size_m=25.6, horizon_s=1.0, prior_gap_s=0.5)
