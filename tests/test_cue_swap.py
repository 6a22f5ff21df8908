"""The cue swap's derived checkpoints: a model given the other cue keeps every weight of its own and reads
its motion slot from the other source."""

import json

import pytest
import torch
from helpers.weights import perturb_weights
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import save_file

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from lerobot_policy_tidal.motion import MotionPredictor
from reproduction.stages import cue_checkpoint

FEATURES = {
    "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    "observation.contact": PolicyFeature(FeatureType.STATE, (1,)),
    "observation.environment_state": PolicyFeature(FeatureType.ENV, (7,)),
}


def observation(env_state: torch.Tensor, frame: torch.Tensor) -> dict:
    return {
        "observation.image": frame,
        "observation.state": torch.zeros(1, 7),
        "observation.contact": torch.zeros(1, 1),
        "observation.environment_state": env_state,
        "motion.previous_frame": torch.zeros(1, 3, 32, 32),
    }


def privileged_model_and_motion(tmp_path) -> tuple[TidalPolicy, MotionPredictor]:
    """A privileged-cue policy saved to tmp_path/privileged and a φ_motion saved to
    tmp_path/motion.safetensors, both with perturbed weights."""
    config = TidalConfig(
        device="cpu",
        input_features=FEATURES,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        motion_source="privileged",
        motion_image_size=32,
        backbone_dim=32,
        dim_model=32,
    )
    privileged = perturb_weights(TidalPolicy(config), seed=0)
    privileged.save_pretrained(tmp_path / "privileged")
    motion = perturb_weights(MotionPredictor(64, 32, 6, with_frame=True), seed=1)
    save_file(motion.state_dict(), tmp_path / "motion.safetensors")
    return privileged, motion


def test_a_swapped_model_keeps_its_weights_and_reads_the_other_cue(tmp_path):
    privileged, motion = privileged_model_and_motion(tmp_path)
    (tmp_path / "motion.json").write_text(
        json.dumps({"args": {"input": "difference_and_frame", "motion_dim": 64, "image_size": 32}})
    )

    decoded = TidalPolicy.from_pretrained(
        cue_checkpoint(
            tmp_path / "privileged", "decoded", tmp_path / "motion.safetensors", tmp_path / "decoded"
        )
    )
    assert decoded.config.motion_source == "predicted" and decoded.config.motion_representation == "decoded"
    own = {k: v for k, v in decoded.state_dict().items() if not k.startswith("motion.")}
    assert own.keys() == privileged.state_dict().keys()
    assert all(torch.equal(v, privileged.state_dict()[k]) for k, v in own.items())
    assert all(torch.equal(decoded.motion.state_dict()[k], v) for k, v in motion.state_dict().items())
    frame, env_state = torch.rand(1, 3, 32, 32), torch.randn(1, 7)
    want = motion.pretrain_head(motion(torch.zeros(1, 3, 32, 32), frame))
    with torch.no_grad():  # the slot is φ_motion's estimate from the frames, whatever the true state
        assert torch.allclose(decoded.fuse_state(observation(env_state, frame))[:, 7:], want)
        assert torch.allclose(decoded.fuse_state(observation(-env_state, frame))[:, 7:], want)

    back = TidalPolicy.from_pretrained(
        cue_checkpoint(tmp_path / "decoded", "privileged", tmp_path / "motion.safetensors", tmp_path / "back")
    )
    assert back.motion is None and back.config.motion_source == "privileged"
    assert back.state_dict().keys() == privileged.state_dict().keys()
    with torch.no_grad():
        assert torch.equal(back.fuse_state(observation(env_state, frame))[:, 7:], env_state[:, :6])


def test_a_checkpoint_without_motion_weights_loads_with_a_pretrained_motion_predictor(tmp_path):
    """`lerobot-eval --policy.path=<privileged-cue checkpoint> --policy.motion_source=predicted
    --policy.motion_pretrained_path=...`: the checkpoint's weights, φ_motion's from the pretraining file."""
    from lerobot.configs.policies import PreTrainedConfig

    privileged, motion = privileged_model_and_motion(tmp_path)

    def load(**overrides) -> TidalPolicy:
        loaded = PreTrainedConfig.from_pretrained(tmp_path / "privileged")
        for name, value in {
            "motion_source": "predicted",
            "motion_representation": "decoded",
            "motion_input": "difference_and_frame",
            **overrides,
        }.items():
            setattr(loaded, name, value)
        return TidalPolicy.from_pretrained(tmp_path / "privileged", config=loaded)

    decoded = load(motion_pretrained_path=str(tmp_path / "motion.safetensors"))
    assert all(torch.equal(decoded.state_dict()[k], v) for k, v in privileged.state_dict().items())
    assert all(torch.equal(decoded.motion.state_dict()[k], v) for k, v in motion.state_dict().items())
    frame = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        want = motion.pretrain_head(motion(torch.zeros(1, 3, 32, 32), frame))
        assert torch.allclose(decoded.fuse_state(observation(torch.randn(1, 7), frame))[:, 7:], want)
    decoded.save_pretrained(tmp_path / "saved")  # self-contained: φ_motion's weights in model.safetensors
    assert (
        TidalPolicy.from_pretrained(tmp_path / "saved").motion.state_dict().keys()
        == motion.state_dict().keys()
    )
    with pytest.raises(RuntimeError, match=r"missing: \['motion\."):  # no φ_motion anywhere: refused
        load()
