"""Motion predictor, contact gate, micro-cam buffer and the motion sources of TidalPolicy (§III-C)."""

import subprocess
import sys

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from lerobot_policy_tidal.motion import MicroCamBuffer, MotionPredictor, contact_gate, fuse_state

IMG, STATE, ENV = 32, 4, 7


def features(env_state=True, contact=True):
    f = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
    }
    if contact:
        f["observation.contact"] = PolicyFeature(FeatureType.STATE, (1,))
    if env_state:
        f["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (ENV,))
    return f


def make_policy(source, **kw):
    cfg = TidalConfig(
        device="cpu",
        motion_source=source,
        input_features=features(**kw),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    return TidalPolicy(cfg).eval()


def obs(batch=2, contact=0.0, image=None):
    return {
        "observation.image": torch.rand(batch, 3, IMG, IMG) if image is None else image,
        "observation.state": torch.randn(batch, STATE),
        "observation.contact": torch.full((batch, 1), contact),
        "observation.environment_state": torch.randn(batch, ENV),
        "task": ["t"] * batch,
    }


def test_gate_zeroes_motion_exactly_in_contact_and_passes_it_otherwise():
    m = torch.randn(3, 64)
    c = torch.tensor([[1.0], [0.0], [1.0]])
    gated = contact_gate(m, c)
    assert torch.equal(gated[0], torch.zeros(64)) and torch.equal(gated[2], torch.zeros(64))
    assert torch.equal(gated[1], m[1])
    s = torch.randn(3, STATE)
    fused = fuse_state(s, m, c)
    assert torch.equal(fused[:, :STATE], s) and torch.equal(fused[:, STATE:], gated)
    assert torch.equal(fuse_state(s, None, None), s)


def test_identical_frames_give_zero_difference_input():
    net = MotionPredictor(motion_dim=64, image_size=32)
    seen = []
    net.cnn.register_forward_hook(lambda mod, inp, out: seen.append(inp[0]))
    frame = torch.rand(2, 3, 48, 48)  # resized to 32 by T
    net(frame, frame.clone())
    assert seen[0].shape == (2, 3, 32, 32) and torch.count_nonzero(seen[0]) == 0
    net(frame, torch.rand(2, 3, 48, 48))
    assert torch.count_nonzero(seen[1]) > 0


def _still_target(x: int) -> torch.Tensor:
    frame = torch.zeros(1, 3, IMG, IMG)
    frame[:, 0, 10:14, x : x + 4] = 1.0  # a red square at rest
    return frame


def test_only_the_frame_input_places_a_target_at_rest():
    torch.manual_seed(0)
    left, right = _still_target(4), _still_target(20)
    paper = MotionPredictor(motion_dim=64, image_size=IMG)
    assert torch.equal(paper(left, left), paper(right, right))  # ΔI = 0 in both: nothing to tell them apart
    with_frame = MotionPredictor(motion_dim=64, image_size=IMG, with_frame=True)
    assert not torch.allclose(with_frame(left, left), with_frame(right, right))
    assert with_frame.cnn[0].in_channels == 6 and paper.cnn[0].in_channels == 3


def test_pretraining_pairs_are_clamped_to_their_episode():
    from lerobot_policy_tidal.cli.pretrain_motion import _pair_indices

    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1])
    previous, future = _pair_indices(episode, lag=2, horizon=1)
    assert previous.tolist() == [0, 0, 0, 1, 4, 4, 4]
    assert future.tolist() == [1, 2, 3, 3, 5, 6, 6]


def test_micro_cam_buffer_swaps_and_clears():
    buf = MicroCamBuffer()
    a, b = torch.zeros(1), torch.ones(1)
    assert buf.swap(a) is a  # empty buffer: the current frame itself
    assert buf.swap(b) is a
    buf.clear()
    assert buf.swap(b) is b


@pytest.mark.parametrize("schedule", ["tidal", "open_loop"])
def test_policy_buffer_holds_previous_micro_frame_and_reset_clears_it(schedule):
    policy = make_policy("predicted")
    policy.config.inference_schedule = schedule
    policy = TidalPolicy(policy.config).eval()
    pairs = []
    policy.motion.register_forward_pre_hook(
        lambda mod, args: pairs.append((args[0][0, 0, 0, 0].item(), args[1][0, 0, 0, 0].item()))
    )
    frames = [torch.full((1, 3, IMG, IMG), float(t)) for t in range(17)]
    for t in range(17):
        policy.select_action(obs(1, image=frames[t]))
    # ΔI pairs (previous micro frame, current frame) at every step the head runs.
    if schedule == "tidal":
        assert pairs == [(0, 0), (0, 4), (4, 8), (8, 12), (12, 16)]
    else:  # open loop computes every 16 steps, but the micro-cam still records every N = 4 steps
        assert pairs == [(0, 0), (12, 16)]
    policy.reset()
    policy.select_action(obs(1, image=torch.full((1, 3, IMG, IMG), 50.0)))
    assert pairs[-1] == (50, 50)


def test_a_model_executed_with_another_stride_pairs_frames_as_far_apart_as_in_training(
    tmp_path, synthetic_dataset
):
    """Training records the frame lag of its ΔI pairs (N calls); a checkpoint run with a longer execution
    stride (asynchronous chunking's s = 8) keeps pairing each frame with the one N calls earlier, not s."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from test_policy import make_policy_and_data

    cfg, *_ = make_policy_and_data(synthetic_dataset, motion_source="predicted", contact_key=None)
    meta = LeRobotDatasetMetadata("local/synthetic", root=synthetic_dataset)
    policy = TidalPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)  # as lerobot-train builds it
    assert cfg.motion_frame_lag == 4
    policy.save_pretrained(tmp_path / "ckpt")
    config = TidalConfig.from_pretrained(tmp_path / "ckpt")
    config.inference_schedule, config.n_action_steps = "replan", 8
    run = TidalPolicy.from_pretrained(tmp_path / "ckpt", config=config).eval()
    pairs = []
    run.motion.register_forward_pre_hook(
        lambda mod, args: pairs.append((args[0][0, 0, 0, 0].item(), args[1][0, 0, 0, 0].item()))
    )
    for t in range(17):
        run.select_action(
            {
                "observation.image": torch.full((1, 3, 32, 32), float(t)),
                "observation.state": torch.zeros(1, 2),
                "task": ["t"],
            }
        )
    assert pairs == [(0, 0), (4, 8), (12, 16)]  # a chunk every 8 calls, each ΔI over 4


def test_privileged_source_feeds_exactly_the_current_target_state():
    policy = make_policy("privileged")
    inputs = []
    policy.head.state_mlp.register_forward_pre_hook(lambda mod, args: inputs.append(args[0].clone()))
    o = obs(2, contact=0.0)
    policy.select_action(o)
    assert torch.equal(
        inputs[0], torch.cat([o["observation.state"], o["observation.environment_state"][:, :6]], -1)
    )
    o = obs(2, contact=1.0)
    policy.reset()
    policy.select_action(o)
    assert torch.equal(inputs[1][:, STATE:], torch.zeros(2, 6))


def test_privileged_source_refused_without_environment_state():
    with pytest.raises(ValueError, match="motion_source='privileged' reads `observation.environment_state`"):
        make_policy("privileged", env_state=False)


def test_privileged_source_refused_on_an_env_without_environment_state():
    policy = make_policy("privileged")
    o = obs(1)
    del o["observation.environment_state"]
    with pytest.raises(KeyError, match="which this env/batch does not provide"):
        policy.select_action(o)


def test_missing_contact_key_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="contact_key='observation.contact' is not among the input features"):
        make_policy("predicted", contact=False)


def test_motion_none_keeps_state_only():
    policy = make_policy("none")
    assert policy.motion is None and policy.fused_state_dim == STATE
    assert make_policy("predicted").fused_state_dim == STATE + 64


def test_pretraining_beats_the_zero_motion_baseline_on_held_out_episodes(tmp_path, intercept_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from safetensors.torch import load_file

    from lerobot_policy_tidal.cli import pretrain_motion

    out = tmp_path / "motion.safetensors"
    report = pretrain_motion.main(
        [
            "--dataset-root",
            str(intercept_dataset),
            "--out",
            str(out),
            "--steps",
            "100",
            "--batch-size",
            "32",
            "--image-size",
            "32",
            "--val-fraction",
            "0.5",
        ]
    )
    assert report["val_episodes"] == 1 and report["val_frames"] > 100
    assert report["motion_predictor"] < 0.7 * report["zero_motion"], report
    # Each entry's error in the dataset's units (m, m/s), named as in the dataset; in units of the label's std
    # they average to the normalised error above.
    rmse = report["motion_predictor_rmse_by_entry"]
    assert list(rmse) == ["cube_x", "cube_y", "cube_z", "cube_vx", "cube_vy", "cube_vz"]
    std = LeRobotDatasetMetadata("local/motion", root=intercept_dataset).stats[
        "observation.environment_state"
    ]["std"]
    normalised = [(value / max(float(s), 1e-6)) ** 2 for value, s in zip(rmse.values(), std)]
    assert sum(normalised) / len(normalised) == pytest.approx(report["motion_predictor"], rel=1e-3)
    # The same over the held-out episode's frames before the gripper first touches the cube.
    held_out = LeRobotDataset("local/motion", root=intercept_dataset, episodes=[1]).hf_dataset.with_format(
        None
    )
    contact = [float(c[0] if isinstance(c, list) else c) > 0.5 for c in held_out["observation.contact"]]
    assert 0 < contact.index(True) == report["before_contact_frames"] < report["val_frames"]
    assert list(report["motion_predictor_rmse_before_contact"]) == list(rmse)
    weights = load_file(str(out))
    net = MotionPredictor(64, 32)
    net.load_state_dict(weights)  # the file is what TidalConfig.motion_pretrained_path loads
    assert (tmp_path / "motion.json").exists()


def test_frames_before_the_first_contact_are_found_per_episode():
    from lerobot_policy_tidal.cli.pretrain_motion import _before_first_contact

    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1, 2, 2])
    contact = torch.tensor([False, False, True, False, True, False, False, False, False])
    assert _before_first_contact(episode, contact).tolist() == [
        True,
        True,
        False,
        False,
        False,
        False,
        False,
        True,
        True,
    ]


def test_frame_input_weights_load_only_into_a_policy_that_declares_them(tmp_path, intercept_dataset):
    from lerobot_policy_tidal.cli import pretrain_motion

    out = tmp_path / "motion.safetensors"
    pretrain_motion.main(
        [
            "--dataset-root",
            str(intercept_dataset),
            "--out",
            str(out),
            "--steps",
            "5",
            "--batch-size",
            "8",
            "--image-size",
            "32",
            "--input",
            "difference_and_frame",
        ]
    )

    def policy(motion_input):
        return TidalPolicy(
            TidalConfig(
                device="cpu",
                motion_source="predicted",
                motion_image_size=32,
                motion_pretrained_path=str(out),
                motion_input=motion_input,
                input_features=features(),
                output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
            )
        )

    assert policy("difference_and_frame").motion.with_frame
    with pytest.raises(RuntimeError, match="does not match motion_dim/motion_image_size/motion_input"):
        policy("difference")


def test_pretraining_refuses_a_training_split_smaller_than_one_batch(tmp_path, intercept_dataset):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot_policy_tidal.cli.pretrain_motion",
            "--dataset-root",
            str(intercept_dataset),
            "--out",
            str(tmp_path / "m.safetensors"),
            "--batch-size",
            "4096",
            "--image-size",
            "32",
            "--steps",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "fewer than --batch-size=4096" in proc.stderr, proc.stderr[-4000:]
    assert not (tmp_path / "m.safetensors").exists()


@pytest.mark.parametrize(
    ("fraction", "message"),
    [
        (
            "0.99",
            "--val-fraction=0.99 holds out 2 of the 2 episodes of",
        ),  # the session's dataset has 2 episodes
        ("1.5", "--val-fraction=1.5 must be between 0 and 1"),
    ],
)
def test_pretraining_refuses_a_val_fraction_that_leaves_nothing_to_train_on(
    tmp_path, intercept_dataset, fraction, message
):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot_policy_tidal.cli.pretrain_motion",
            "--dataset-root",
            str(intercept_dataset),
            "--out",
            str(tmp_path / "m.safetensors"),
            "--val-fraction",
            fraction,
            "--image-size",
            "32",
            "--steps",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert message in last and "--batch-size" not in last, proc.stderr[-3000:]


def test_policy_loads_pretrained_motion_weights_frozen(tmp_path):
    from safetensors.torch import save_file

    net = MotionPredictor(64, 64)
    save_file(net.state_dict(), str(tmp_path / "m.safetensors"))
    cfg = TidalConfig(
        device="cpu",
        motion_source="predicted",
        motion_pretrained_path=str(tmp_path / "m.safetensors"),
        input_features=features(),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    policy = TidalPolicy(cfg)
    assert torch.equal(policy.motion.proj.weight, net.proj.weight)
    assert not any(p.requires_grad for p in policy.motion.parameters())
    policy.save_pretrained(tmp_path / "ckpt")  # self-contained: the config no longer points at the file
    assert '"motion_pretrained_path": null' in (tmp_path / "ckpt" / "config.json").read_text()
    (tmp_path / "m.safetensors").unlink()
    reloaded = TidalPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(reloaded.motion.proj.weight, net.proj.weight)
    assert not any(p.requires_grad for p in reloaded.motion.parameters())  # still frozen after the round trip
    with pytest.raises(
        FileNotFoundError, match="motion_pretrained_path='/nonexistent.safetensors' does not exist"
    ):
        TidalPolicy(
            TidalConfig(
                device="cpu",
                motion_source="predicted",
                motion_pretrained_path="/nonexistent.safetensors",
                input_features=features(),
                output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
            )
        )


def test_extra_roots_join_the_training_split_only(tmp_path, intercept_dataset, synthetic_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_tidal.cli import pretrain_motion

    args = [
        "--dataset-root",
        str(intercept_dataset),
        "--steps",
        "2",
        "--batch-size",
        "8",
        "--image-size",
        "32",
        "--val-fraction",
        "0.5",
    ]
    alone = pretrain_motion.main([*args, "--out", str(tmp_path / "alone.safetensors")])
    both = pretrain_motion.main(
        [*args, "--out", str(tmp_path / "both.safetensors"), "--extra-root", str(intercept_dataset)]
    )
    extra = LeRobotDatasetMetadata("x", root=intercept_dataset)
    assert both["train_frames"] == alone["train_frames"] + extra.total_frames
    assert both["extra_episodes"] == extra.total_episodes
    assert both["val_frames"] == alone["val_frames"]  # the held-out episodes are --dataset-root's alone
    with pytest.raises(ValueError, match="--extra-root"):  # no environment_state to label it with
        pretrain_motion.main(
            [*args, "--out", str(tmp_path / "bad.safetensors"), "--extra-root", str(synthetic_dataset)]
        )
