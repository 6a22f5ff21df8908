"""The `transformers` intent backbone on tiny random models saved to disk and loaded by path, as a user
would."""

import json

import pytest
import torch

pytest.importorskip("transformers", reason="the `hf` extra (pip install '.[hf]') provides transformers")

from helpers import save_tiny_model  # noqa: E402
from helpers.weights import assert_same_state_dict, perturb_weights  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from lerobot_policy_tidal import TidalConfig, TidalPolicy  # noqa: E402

IMAGE = 48  # the tiny models' image_size; cameras deliver 32 px, so the adapter must resize
PATCHES = (IMAGE // 8) ** 2  # 36 vision tokens per camera (patch 8)
VLM_IMAGE_TOKENS = PATCHES // 4  # Idefics3 pixel shuffle with scale_factor 2
TASKS = ["follow the point", "pick up the cube", ""]
TEXT_TOKENS = 4  # longest task above in the tiny word-level vocabulary (no BOS/EOS added)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_hf")
    return {
        kind: save_tiny_model(root / kind, kind, image_size=IMAGE)
        for kind in ("vision", "dual", "vlm", "smolvlm")
    }


def make_policy(path, cameras=1, **overrides) -> TidalPolicy:
    feats = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for i in range(cameras)
    }
    feats["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    cfg = TidalConfig(
        device="cpu",
        backbone="transformers",
        backbone_path=str(path),
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        **overrides,
    )
    return TidalPolicy(cfg)


def observation(cameras=1, batch=3):
    obs = {f"observation.images.cam{i}": torch.rand(batch, 3, 32, 32) for i in range(cameras)}
    return {**obs, "observation.state": torch.randn(batch, 2), "task": TASKS[:batch]}


@pytest.mark.parametrize(
    ("kind", "width", "tokens_per_camera", "text_tokens"),
    [
        ("vision", 32, PATCHES, 0),  # SigLIP vision tower: no text side, tasks are ignored
        ("dual", 32, PATCHES, TEXT_TOKENS),  # SigLIP dual encoder: image tokens + text tokens
        (
            "vlm",
            48,
            VLM_IMAGE_TOKENS,
            TEXT_TOKENS,
        ),  # Idefics3 (SmolVLM v1): image prefix + text through the LM
        ("smolvlm", 48, VLM_IMAGE_TOKENS, TEXT_TOKENS),  # SmolVLM (SmolVLM2 checkpoints): the same fusion
    ],
)
@pytest.mark.parametrize("cameras", [1, 2])
def test_tiny_model_from_a_saved_dir_gives_intent_tokens_of_the_configured_shape(
    tiny, kind, width, tokens_per_camera, text_tokens, cameras
):
    policy = make_policy(tiny[kind], cameras=cameras, dim_model=64, n_heads=4)
    assert policy.backbone.kind == kind.replace("smolvlm", "vlm") and policy.backbone.out_dim == width
    obs = observation(cameras)
    images = [obs[k] for k in policy.image_keys]
    tokens = policy.backbone(images, obs["task"])
    assert tokens.shape == (3, cameras * tokens_per_camera + text_tokens, width)
    intent = policy.encode_intent(obs)
    assert intent.shape == (3, cameras * tokens_per_camera + text_tokens, 64)  # projected to dim_model
    assert torch.isfinite(intent).all()
    if text_tokens:  # the task text reaches the tokens: another task, other hidden states
        other = policy.backbone(images, ["a b", "a b", "a b"])
        assert not torch.allclose(tokens[:, -text_tokens:], other[:, -text_tokens:])


def test_frozen_backbone_gets_no_gradients_and_stays_in_eval_mode(tiny):
    policy = make_policy(tiny["vlm"])
    policy.train()
    assert not policy.backbone.model.training and policy.head.training
    hf_params = list(policy.backbone.model.parameters())
    assert hf_params and not any(p.requires_grad for p in hf_params)
    loss = policy.intent_proj(policy.backbone([torch.rand(2, 3, 32, 32)], ["a", "b"])).pow(2).mean()
    loss.backward()
    assert all(p.grad is None for p in hf_params)
    assert policy.backbone.camera_embed.grad is not None and policy.intent_proj.weight.grad is not None


@pytest.mark.parametrize("kind", ["vision", "dual", "vlm"])
def test_trainable_backbone_trains_every_parameter_that_reaches_the_tokens(tiny, kind):
    policy = make_policy(tiny[kind], backbone_trainable=True)
    policy.train()
    assert policy.backbone.model.training
    trainable = [n for n, p in policy.backbone.model.named_parameters() if p.requires_grad]
    assert trainable
    policy.backbone([torch.rand(2, 3, 32, 32)], ["follow the point", "a b"]).pow(2).mean().backward()
    grads = {n: p.grad for n, p in policy.backbone.model.named_parameters() if p.requires_grad}
    assert all(g is not None for g in grads.values()), [n for n, g in grads.items() if g is None]
    # SigLIP's attention-pooling head only feeds pooler_output, never the per-token states: frozen, not
    # trained.
    unused = policy.backbone.unused_parameters
    assert bool(unused) == (kind != "vlm")
    assert all(f".{name}".count(".head.") or name.startswith("logit_") for name in unused), unused
    policy.eval()
    assert not policy.backbone.model.training


def test_weights_come_from_the_saved_dir(tiny, tmp_path):
    from safetensors.torch import load_file

    saved = load_file(tiny["vision"] / "model.safetensors")
    loaded = make_policy(tiny["vision"]).backbone.model.state_dict()
    for key, value in saved.items():
        assert torch.equal(loaded[key], value), key


def actions(policy, steps=8, seed=7):
    torch.manual_seed(seed)
    policy.reset()
    return torch.stack([policy.select_action(observation(batch=2)) for _ in range(steps)])


def test_checkpoint_is_self_contained_and_reloads_without_backbone_path(tiny, tmp_path):
    """model.safetensors holds the backbone weights and <ckpt>/backbone/ its config, tokenizer and
    processor."""
    import shutil

    assert "from_pretrained" in TidalPolicy.__dict__, (
        "TidalPolicy.from_pretrained must build the policy with config.backbone_checkpoint set (weights from "
        "the checkpoint)"
    )
    backbone_dir = shutil.copytree(tiny["vlm"], tmp_path / "backbone")
    # Perturbed: the zero-initialised action head of a fresh policy gives the same actions for any weights,
    # and perturbed frozen backbone weights differ from backbone_path's, so they can only come from the
    # checkpoint.
    policy = perturb_weights(make_policy(backbone_dir), seed=0).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    assets = {p.name for p in (tmp_path / "ckpt" / "backbone").iterdir()}
    assert {"config.json", "tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"} <= assets
    # weights: model.safetensors only
    assert not any(name.endswith((".safetensors", ".bin")) for name in assets)
    shutil.rmtree(backbone_dir)  # the training machine's model dir is gone
    loaded = TidalPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.backbone.source == str(tmp_path / "ckpt" / "backbone")
    assert_same_state_dict(policy, loaded)
    assert torch.equal(actions(policy), actions(loaded))
    other = perturb_weights(TidalPolicy.from_pretrained(tmp_path / "ckpt"), seed=1)
    assert (
        actions(other) - actions(loaded)
    ).abs().max() > 0.05  # other weights, the same noise: other actions


def test_checkpoint_without_backbone_assets_falls_back_to_backbone_path_config(tiny, tmp_path):
    import shutil

    backbone_dir = shutil.copytree(tiny["vlm"], tmp_path / "backbone")
    policy = perturb_weights(make_policy(backbone_dir), seed=0).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    shutil.rmtree(tmp_path / "ckpt" / "backbone")  # e.g. a checkpoint written before backbone/ existed
    (backbone_dir / "model.safetensors").unlink()  # only config/tokenizer/processor are needed from there
    loaded = TidalPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.backbone.source == str(backbone_dir)
    assert_same_state_dict(policy, loaded)
    assert torch.equal(actions(policy), actions(loaded))
    other = perturb_weights(TidalPolicy.from_pretrained(tmp_path / "ckpt"), seed=1)
    assert (actions(other) - actions(loaded)).abs().max() > 0.05


def test_bad_backbone_path_fails_at_construction_naming_the_path(tmp_path):
    missing = tmp_path / "no_such_model"
    with pytest.raises(ValueError, match=rf"backbone_path='{missing}' is not an existing directory"):
        make_policy(missing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(
        ValueError, match=r"backbone_path='.*empty' \(local directory\) has no loadable transformers"
    ):
        make_policy(tmp_path / "empty")


def test_text_only_model_is_refused(tmp_path):
    import transformers as tf

    tf.LlamaModel(
        tf.LlamaConfig(
            vocab_size=16,
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            num_key_value_heads=1,
        )
    ).save_pretrained(tmp_path / "llm")
    with pytest.raises(ValueError, match=r"model_type 'llama' \(LlamaModel\) takes no images"):
        make_policy(tmp_path / "llm")


def test_lerobot_train_one_step_push_and_load_from_the_hub_without_backbone_path(
    tiny, synthetic_dataset, tmp_path
):
    """One `lerobot-train` step on the tiny VLM, pushed to the local Hub stand-in; after the backbone dir is
    deleted, the policy loads from the repo id alone and acts exactly like the local checkpoint."""
    import os
    import shutil
    import subprocess
    import sys
    import textwrap

    from helpers import MockHub
    from helpers.cli import BIN

    backbone_dir = shutil.copytree(tiny["vlm"], tmp_path / "smolvlm_like")
    out, repo = tmp_path / "out", "alice/tidal-tiny-vlm"
    with MockHub(tmp_path / "hub") as hub:
        env = {**os.environ, **hub.env(), "HF_HOME": str(tmp_path / "hf_home")}
        train = subprocess.run(
            [
                str(BIN / "lerobot-train"),
                "--policy.type=tidal",
                "--policy.backbone=transformers",
                f"--policy.backbone_path={backbone_dir}",
                "--dataset.repo_id=local/synthetic",
                f"--dataset.root={synthetic_dataset}",
                "--steps=1",
                "--batch_size=4",
                "--num_workers=0",
                "--log_freq=1",
                "--policy.device=cpu",
                "--trackio.enable=false",
                "--policy.push_to_hub=true",
                f"--policy.repo_id={repo}",
                f"--output_dir={out}",
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert train.returncode == 0, train.stderr[-8000:]
        assert "step:1 " in train.stdout + train.stderr
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        config = json.loads((ckpt / "config.json").read_text())
        assert config["backbone"] == "transformers" and config["backbone_path"] == str(backbone_dir)
        files = hub.files(repo)
        assert {
            "model.safetensors",
            "backbone/config.json",
            "backbone/tokenizer.json",
            "backbone/preprocessor_config.json",
        } <= set(files)
        assert not [f for f in files if f.startswith("backbone/") and f.endswith(".safetensors")]
        assert "Hugging Face `transformers` model" in files["README.md"].decode()

        shutil.rmtree(backbone_dir)
        result = tmp_path / "actions.pt"
        script = textwrap.dedent(f"""
            import sys
            import torch
            from safetensors.torch import load_file
            from lerobot_policy_tidal import TidalPolicy

            sys.path.insert(0, "{os.path.dirname(os.path.abspath(__file__))}")
            from helpers.weights import perturb_weights

            obs = {{"observation.image": torch.rand(1, 3, 32, 32), "observation.state": torch.zeros(1, 2),
                    "task": ["follow the point"]}}
            saved = load_file("{ckpt}/model.safetensors")
            runs, same_weights = {{}}, {{}}
            for name, source in (("local", "{ckpt}"), ("hub", "{repo}"), ("perturbed", "{repo}")):
                policy = TidalPolicy.from_pretrained(source)
                assert policy.backbone.kind == "vlm", policy.backbone.kind
                state = policy.state_dict()
                same_weights[name] = sorted(state) == sorted(saved) and all(torch.equal(state[k], saved[k])
                                                                            for k in saved)
                if name == "perturbed":
                    # one training step leaves the head near zero: other weights must act otherwise
                    perturb_weights(policy, seed=0)
                torch.manual_seed(3)
                policy.reset()
                runs[name] = torch.stack([policy.select_action(obs) for _ in range(8)])
            torch.save((runs, same_weights), "{result}")
        """)
        load = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
        )
        assert load.returncode == 0, load.stderr[-8000:]
    runs, same_weights = torch.load(result)
    assert same_weights == {"local": True, "hub": True, "perturbed": True}  # the backbone's included
    assert runs["hub"].shape == (8, 1, 2) and torch.isfinite(runs["hub"]).all()
    assert torch.equal(runs["local"], runs["hub"])
    assert (runs["perturbed"] - runs["hub"]).abs().max() > 0.05


def test_backbone_path_as_a_hub_repo_id(tiny, tmp_path):
    """The same code path with a repo id: the tiny VLM is uploaded to the local Hub stand-in and loaded from
    it."""
    import os
    import subprocess
    import sys
    import textwrap

    from helpers import MockHub

    script = textwrap.dedent(f"""
        from huggingface_hub import HfApi
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot_policy_tidal import TidalConfig, TidalPolicy

        HfApi().create_repo("alice/tiny-vlm", exist_ok=True)
        HfApi().upload_folder(repo_id="alice/tiny-vlm", folder_path="{tiny["vlm"]}")
        feats = {{"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                  "observation.state": PolicyFeature(FeatureType.STATE, (2,))}}
        cfg = TidalConfig(device="cpu", backbone="transformers", backbone_path="alice/tiny-vlm",
                          input_features=feats,
                          output_features={{"action": PolicyFeature(FeatureType.ACTION, (2,))}})
        backbone = TidalPolicy(cfg).backbone
        print("KIND", backbone.kind, backbone.tokenizer is not None)
    """)
    with MockHub(tmp_path / "hub") as hub:
        env = {**os.environ, **hub.env(), "HF_HOME": str(tmp_path / "hf_home")}
        proc = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr[-6000:]
        assert "KIND vlm True" in proc.stdout
        fetched = {
            p.rsplit("/", 1)[-1] for m, p in hub.requests if m == "GET" and "/alice/tiny-vlm/resolve/" in p
        }
    assert {"config.json", "model.safetensors", "tokenizer.json", "preprocessor_config.json"} <= fetched


def _family(name: str):
    import transformers as tf
    from helpers.tiny_hf import _WORDS

    vision = dict(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=IMAGE,
        patch_size=8,
    )
    llm = dict(
        vocab_size=len(_WORDS),
        hidden_size=48,
        intermediate_size=96,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        pad_token_id=0,
    )
    return {
        "vit": lambda: tf.ViTModel(tf.ViTConfig(**vision)),
        "dinov2": lambda: tf.Dinov2Model(tf.Dinov2Config(**vision)),
        "clip": lambda: tf.CLIPModel(
            tf.CLIPConfig(
                vision_config=vision,
                text_config=dict(
                    vocab_size=len(_WORDS),
                    hidden_size=24,
                    intermediate_size=48,
                    num_hidden_layers=2,
                    num_attention_heads=2,
                    pad_token_id=0,
                    bos_token_id=2,
                    eos_token_id=3,
                ),
            )
        ),
        "llava": lambda: tf.LlavaForConditionalGeneration(
            tf.LlavaConfig(
                vision_config={**vision, "model_type": "clip_vision_model"},
                text_config={**llm, "model_type": "llama"},
                image_token_id=_WORDS.index("<image>"),
            )
        ),
        "paligemma": lambda: tf.PaliGemmaForConditionalGeneration(
            tf.PaliGemmaConfig(
                vision_config={**vision, "model_type": "siglip_vision_model"},
                text_config={**llm, "model_type": "gemma", "num_key_value_heads": 1, "head_dim": 12},
                image_token_id=_WORDS.index("<image>"),
                projection_dim=48,
            )
        ),
    }[name]()


@pytest.mark.parametrize(
    ("name", "kind", "tokens"),
    [
        ("vit", "vision", 1 + PATCHES),  # CLS + patches
        ("dinov2", "vision", 1 + PATCHES),
        ("clip", "dual", 1 + PATCHES + TEXT_TOKENS),  # text width 24 != vision 32: projected by text_proj
        ("llava", "vlm", PATCHES + TEXT_TOKENS),  # vision_feature_select_strategy="default" drops CLS
        ("paligemma", "vlm", PATCHES + TEXT_TOKENS),
    ],
)
def test_other_model_families_encode_through_the_same_adapter(tmp_path, name, kind, tokens):
    from helpers.tiny_hf import _tokenizer

    _family(name).save_pretrained(tmp_path / name)
    _tokenizer().save_pretrained(tmp_path / name)
    policy = make_policy(tmp_path / name, backbone_trainable=True)
    assert policy.backbone.kind == kind
    obs = observation(batch=2)
    assert policy.encode_intent(obs).shape == (2, tokens, policy.config.dim_model)
