"""Training-time RTC (`rtc_training_max_delay`, LeRobot's RTC mode "trained"): a clean action prefix in
training, clamped to the previous chunk's actions at inference."""

import json
from pathlib import Path

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.rtc.configuration_rtc import RTCConfig, validate_trained_rtc_horizon
from test_policy import make_policy_and_data

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from lerobot_policy_tidal.flow_matching import sample_prefix_mask

CHECKPOINT = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"


def test_a_training_prefix_starts_at_the_first_action_and_has_every_length_up_to_the_maximum():
    torch.manual_seed(0)
    mask = sample_prefix_mask(4000, 16, 5)
    lengths = mask.sum(1)
    assert torch.equal(mask, torch.arange(16)[None] < lengths[:, None])  # contiguous from action 0
    assert set(lengths.tolist()) == set(range(6))  # d ~ U{0..5}
    assert abs(lengths.float().mean().item() - 2.5) < 0.1


def test_the_clean_prefix_enters_the_head_clean_at_flow_time_one_and_leaves_the_loss(synthetic_dataset):
    torch.manual_seed(0)
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, rtc_training_max_delay=8)
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=8))))
    seen = {}

    def perturb(module, args, out):
        seen.update(x=args[0].detach(), tau=args[1].detach())
        if "bump" in seen:
            return out + seen["bump"]

    policy.head.register_forward_hook(perturb)
    torch.manual_seed(1)
    loss, _ = policy.forward(batch)
    tau, x = seen["tau"], seen["x"]
    assert tau.shape == x.shape[:2]  # one flow time per action
    clean = tau == 1.0
    assert clean[:, 0].any() and (~clean[:, -1]).all()  # some prefixes, none reaching the chunk's end
    assert torch.equal(clean, torch.arange(tau.shape[1])[None] < clean.sum(1, keepdim=True))
    # Off the prefix, every action of a chunk shares the chunk's flow time.
    assert all(len(set(row[~c].tolist())) == 1 for row, c in zip(tau, clean) if (~c).any())
    # The head's output on the prefix does not reach the loss; elsewhere it does.
    for where, changes in ((clean, False), (~clean, True)):
        seen["bump"] = where[..., None].float() * 5.0
        torch.manual_seed(1)
        bumped, _ = policy.forward(batch)
        assert (abs(bumped.item() - loss.item()) > 1e-3) is changes, (
            where.sum().item(),
            loss.item(),
            bumped.item(),
        )
    # The clean actions are the chunk's own (unaltered by noise): a second draw of noise leaves them as they
    # were.
    first = x[clean]
    del seen["bump"]
    torch.manual_seed(1)
    policy.forward(batch)
    torch.testing.assert_close(seen["x"][clean], first)


def test_the_head_conditions_each_action_on_its_own_flow_time():
    """A clean prefix at flow time 1 reaches the head token by token: per-action times all equal to the
    chunk's give the chunk's output, and raising the prefix's to 1 changes the prefix's outputs most."""
    from lerobot_policy_tidal.modeling_tidal import FlowActionHead

    torch.manual_seed(0)
    config = TidalConfig(device="cpu")
    head = FlowActionHead(config, action_dim=2, state_dim=3).eval()
    with torch.no_grad():
        for parameter in head.parameters():  # the zero-initialised output layers would hide every condition
            parameter.normal_(0, 0.2)
    chunk, width = config.chunk_size, config.dim_model
    x, state, intent = torch.randn(2, chunk, 2), torch.randn(2, 3), torch.randn(2, 4, width)
    tau = torch.full((2,), 0.3)
    per_action = tau[:, None].expand(2, chunk).clone()
    with torch.no_grad():
        reference = head(x, tau, state, intent)
        torch.testing.assert_close(head(x, per_action, state, intent), reference, rtol=1e-3, atol=1e-3)
        per_action[:, :4] = 1.0
        change = (head(x, per_action, state, intent) - reference).abs().mean(dim=(0, 2))
    assert change[:4].min() > 0.1 * reference.abs().mean() and change[:4].min() > change[4:].max(), change


def test_a_model_trained_with_clean_prefixes_continues_the_mode_its_prefix_starts():
    """One observation, two demonstrated chunks (a curve and its mirror). Without a prefix the one-step flow
    map cannot tell them apart and lands between them; trained with clean prefixes (d ~ U{0..4}) and given the
    first 3 actions of either, it plays that one's tail. Trained without prefixes, the clamped prefix is a
    token the model never saw clean, and the tail stays between the two (the third assertion)."""

    def trained(max_delay: int) -> TidalPolicy:
        torch.manual_seed(0)
        cfg = TidalConfig(
            device="cpu",
            chunk_size=8,
            n_action_steps=2,
            latency_stages=1,
            training_alignment="aligned",
            dim_model=32,
            n_heads=2,
            n_head_layers=2,
            dim_feedforward=64,
            backbone_dim=32,
            backbone_layers=1,
            backbone_heads=2,
            rtc_training_max_delay=max_delay,
            input_features={
                "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 16, 16)),
                "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
            },
            output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        )
        policy = TidalPolicy(cfg)
        optim = torch.optim.AdamW(policy.parameters(), lr=3e-3)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for _ in range(500):
                loss, _ = policy.forward(batch)
                optim.zero_grad()
                loss.backward()
                optim.step()
        finally:
            torch.set_num_threads(threads)
        return policy.eval()

    t = torch.linspace(0, 1, 8)
    curve = torch.stack([torch.sin(3 * t), torch.cos(2 * t) - 0.5], -1)  # (H, 2)
    modes = torch.stack([curve, -curve])  # the two demonstrations
    g = torch.Generator().manual_seed(1)
    image, state = torch.rand(1, 3, 16, 16, generator=g), torch.zeros(1, 2)
    n = 16  # 8 copies of each mode a batch
    batch = {
        "observation.image": image.expand(n, -1, -1, -1),
        "observation.state": state.expand(n, -1),
        "action": modes.repeat(n // 2, 1, 1),
        "action_is_pad": torch.zeros(n, 8, dtype=torch.bool),
        "task": ["a"] * n,
    }

    def tail_error(policy: TidalPolicy, mode: int, delay: int = 3) -> float:
        rtc = RTCConfig(enabled=True, mode="trained", execution_horizon=8)
        policy.config.rtc_config = rtc
        policy.init_rtc_processor()
        obs = {"observation.image": image.expand(32, -1, -1, -1), "observation.state": state.expand(32, -1)}
        torch.manual_seed(5)
        with torch.no_grad():
            chunk = policy.generate_chunk(
                policy.encode_intent(obs), obs, 1, **policy._rtc_kwargs(delay, modes[mode][None], None)
            )
        torch.testing.assert_close(chunk[:, :delay], modes[mode][None, :delay].expand(32, -1, -1))  # clamped
        return (chunk[:, delay:] - modes[mode][None, delay:]).pow(2).mean().item()

    between = modes[:, 3:].pow(2).mean().item()  # the error of the mean of both modes (zero)
    conditioned = trained(max_delay=4)
    errors = [tail_error(conditioned, m) for m in (0, 1)]
    assert max(errors) < 0.1 * between, (errors, between)
    # Trained without prefixes (and declared to have been, so that the mode is accepted), it cannot continue.
    unconditioned = trained(max_delay=0)
    unconditioned.config.rtc_training_max_delay = 4
    assert min(tail_error(unconditioned, m) for m in (0, 1)) > 0.5 * between


def test_trained_mode_needs_a_checkpoint_trained_with_prefixes_at_least_as_long_as_the_delay():
    policy = TidalPolicy.from_pretrained(CHECKPOINT)
    assert policy.config.rtc_training_max_delay == 0
    policy.config.rtc_config = RTCConfig(enabled=True, mode="trained", execution_horizon=8)
    with pytest.raises(ValueError, match=r"rtc_training_max_delay=0.*--policy.rtc_training_max_delay=D"):
        policy.init_rtc_processor()
    policy.config.rtc_training_max_delay = 2
    policy.config.deployment_latency, policy.config.skip_elapsed_actions = (
        "orin",
        True,
    )  # up to 5 steps a call
    with pytest.raises(ValueError, match=r"up to 5 control steps.*--policy.rtc_training_max_delay=5"):
        policy.init_rtc_processor()
    policy.config.skip_elapsed_actions = False
    policy.init_rtc_processor()
    obs = {
        "observation.state": torch.zeros(1, *policy.config.robot_state_feature.shape),
        "observation.contact": torch.zeros(1, 1),
    }
    previous = torch.zeros(1, 16, *policy.config.action_feature.shape)
    with pytest.raises(ValueError, match=r"inference delay is 3 .* rtc_training_max_delay=2"):
        policy.generate_chunk(
            torch.zeros(1, 1, policy.config.dim_model), obs, 1, **policy._rtc_kwargs(3, previous, None)
        )


@pytest.mark.parametrize(
    "max_delay, modes", [(0, {"chunk", "rtc_guided"}), (6, {"chunk", "rtc_guided", "rtc_trained"})]
)
def test_the_chunk_contract_offers_trained_rtc_for_a_checkpoint_trained_with_prefixes(max_delay, modes):
    config = TidalConfig.from_pretrained(CHECKPOINT)
    config.rtc_training_max_delay = max_delay
    spec = TidalPolicy(config).chunk_inference_spec()
    assert {m.value for m in spec.modes} == modes and spec.training_max_delay == max_delay
    if max_delay:
        # LeRobot's admission bound
        validate_trained_rtc_horizon(8, spec.prediction_steps, spec.training_max_delay)


def test_lerobot_eval_runs_trained_rtc_under_async_delay_with_the_prefix_each_call_declares(tmp_path):
    from chunk_timing import LATENCY_PROFILES, held_pattern, parse_call_pattern
    from helpers.cli import run_cli

    held_log = tmp_path / "held.jsonl"
    # The fixture was trained without prefixes: this checks the plumbing (flags, delays, clamping), not the
    # skill.
    run_cli(
        "lerobot-eval",
        f"--policy.path={CHECKPOINT}",
        "--policy.device=cpu",
        "--policy.deployment_latency=orin",
        "--policy.skip_elapsed_actions=true",
        "--policy.rtc_training_max_delay=5",
        "--policy.rtc_config.mode=trained",
        "--policy.rtc_config.execution_horizon=8",
        "--env.type=intercept",
        "--env.task=easy",
        "--env.image_size=32",
        "--env.episode_length=40",
        "--env.protocol=async_delay",
        "--env.latency_profile=orin",
        f"--env.held_log_path={held_log}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    )
    (episode,) = [json.loads(line) for line in held_log.read_text().splitlines()]
    delays = held_pattern(parse_call_pattern("tidal"), LATENCY_PROFILES["orin"])
    assert episode["held"] == [delays[i % len(delays)] for i in range(len(episode["held"]))]


def test_training_time_rtc_matches_lerobots_pi05_on_one_shared_case(synthetic_dataset, monkeypatch):
    """One shared small case through this policy's training-time RTC and LeRobot 0.7's pi0.5 implementation
    (its private helpers, which follow the paper): the same prefix lengths from the same generator, the same
    noised chunk and per-action flow time (pi0.5 runs noise at flow time 1, so its time is 1 - ours and its
    velocity target the negative of ours), the same loss mask, and at inference the same clamped prefix and
    chunk. The public reference code of the training-time RTC paper is not released; pi0.5's is LeRobot's
    port of it."""
    from lerobot.policies.common.flow_matching import FlowConvention, make_flow_matching_inputs
    from lerobot.policies.pi05 import modeling_pi05 as pi05

    from lerobot_policy_tidal.flow_matching import clean_prefix, euler_integrate

    batch, chunk, dims, max_delay = 64, 16, 4, 8
    # Prefix lengths: the same rule, draw for draw.
    torch.manual_seed(3)
    ours = sample_prefix_mask(batch, chunk, max_delay)
    torch.manual_seed(3)
    theirs = pi05._sample_training_rtc_prefix_mask(batch, chunk, max_delay, torch.device("cpu"))
    assert torch.equal(ours, theirs) and set(ours.sum(1).tolist()) == set(range(max_delay + 1))

    # Training inputs: noised chunk, per-action flow time and target in both conventions.
    actions, noise, tau = torch.randn(batch, chunk, dims), torch.randn(batch, chunk, dims), torch.rand(batch)
    x, target, time = make_flow_matching_inputs(
        actions, noise, tau, convention=FlowConvention.NOISE_AT_ZERO, prefix_mask=ours
    )
    x_pi, target_pi, time_pi = make_flow_matching_inputs(
        actions, noise, 1 - tau, convention=FlowConvention.NOISE_AT_ONE, prefix_mask=theirs
    )
    torch.testing.assert_close(x, x_pi)
    torch.testing.assert_close(time, 1 - time_pi)
    torch.testing.assert_close(target, -target_pi)
    torch.testing.assert_close(x[ours], actions[ours])  # the prefix enters clean

    # The loss mask, from this policy's forward on the baseline recipe (aligned chunks, flat weights) over an
    # episode's last frames: its loss is pi0.5's masked mean of the same errors, prefix and padding left out.
    from lerobot_policy_tidal import modeling_tidal

    torch.manual_seed(0)
    _, policy, dataset, pre, _ = make_policy_and_data(
        synthetic_dataset,
        rtc_training_max_delay=max_delay,
        training_alignment="aligned",
        horizon_prefix_weight=1.0,
        flow_time_sampling="uniform",
    )
    last = torch.utils.data.Subset(dataset, range(len(dataset) - 16, len(dataset)))
    data = pre(next(iter(torch.utils.data.DataLoader(last, batch_size=16))))
    seen = {}
    policy.head.register_forward_hook(lambda module, args, out: seen.update(tau=args[1]))
    loss_function = modeling_tidal.flow_matching_loss

    def spy(v, x0, x1, weights, **kwargs):
        seen.update(v=v, x0=x0, x1=x1)
        return loss_function(v, x0, x1, weights, **kwargs)

    monkeypatch.setattr(modeling_tidal, "flow_matching_loss", spy)
    loss, _ = policy.forward(data)
    prefix_mask = seen["tau"] == 1.0
    loss_mask = prefix_mask | data["action_is_pad"][:, :chunk]  # pi0.5: prefix or padded
    assert prefix_mask.any() and data["action_is_pad"][:, :chunk].any()  # both kinds occur in this case
    errors = (seen["v"] - (seen["x1"] - seen["x0"])).pow(2)
    valid = (~loss_mask).unsqueeze(-1).expand_as(errors)
    pi05_loss = ((errors * valid).sum(dim=(0, 1)) / valid.sum(dim=(0, 1)).clamp(min=1)).mean()
    torch.testing.assert_close(loss, pi05_loss, rtol=1e-5, atol=1e-6)

    # Inference: the clamped prefix and the integrated chunk.
    previous, delay = torch.randn(1, 12, dims), 5
    x0 = torch.randn(2, chunk, dims)
    prefix = clean_prefix(previous, delay, max_delay, x0)
    prefix_pi, mask_pi = pi05._prepare_trained_rtc_prefix(x0, previous, delay, max_delay)
    torch.testing.assert_close(prefix["hard_prefix"], prefix_pi)
    assert torch.equal(prefix["hard_prefix_mask"], mask_pi)
    field = torch.nn.Linear(dims, dims)  # a velocity field that reads the flow time per action

    def velocity(x, t):
        return field(x) * (1 + (t if t.dim() == 2 else t[:, None]).unsqueeze(-1))

    with torch.no_grad():
        chunk_ours = euler_integrate(velocity, x0, 4, **prefix)
        chunk_pi = pi05.euler_integrate(
            lambda x, t: -velocity(x, 1 - t),
            x0,
            4,
            convention=FlowConvention.NOISE_AT_ONE,
            hard_prefix=prefix_pi,
            hard_prefix_mask=mask_pi,
        )
    torch.testing.assert_close(chunk_ours, chunk_pi, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(chunk_ours[:, :delay], previous[:, :delay].expand(2, -1, -1))
