"""Tiny, randomly initialized `transformers` models saved with `save_pretrained`, for offline tests.

Each builder writes what a real checkpoint dir holds (config, weights, tokenizer, image processor config),
so the intent backbone loads it through the same `from_pretrained` path a user's SigLIP or SmolVLM takes.
"""

from __future__ import annotations

from pathlib import Path

TINY_KINDS = ("vision", "dual", "vlm", "smolvlm")
_WORDS = [
    "<pad>",
    "<unk>",
    "<s>",
    "</s>",
    "<image>",
    "follow",
    "the",
    "point",
    "pick",
    "up",
    "cube",
    "a",
    "b",
]


def _tokenizer():
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {word: i for i, word in enumerate(_WORDS)}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=backend, pad_token="<pad>", unk_token="<unk>", bos_token="<s>", eos_token="</s>"
    )


def save_tiny_model(path: str | Path, kind: str = "vision", image_size: int = 48, seed: int = 0) -> Path:
    """Write a tiny model of `kind` to `path`.

    vision: SigLIP vision tower; dual: SigLIP (vision + text); vlm: Idefics3 (SmolVLM v1 checkpoints);
    smolvlm: SmolVLM (model_type `smolvlm`, SmolVLM2 checkpoints). VLMs are saved as
    *ForConditionalGeneration.
    """
    import torch
    import transformers as tf

    if kind not in TINY_KINDS:
        raise ValueError(f"kind must be one of {TINY_KINDS}, got {kind!r}")
    path = Path(path)
    torch.manual_seed(seed)
    vision = dict(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=image_size,
        patch_size=8,
    )
    if kind == "vision":
        model = tf.SiglipVisionModel(tf.SiglipVisionConfig(**vision))
    elif kind == "dual":
        text = dict(
            vocab_size=len(_WORDS),
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            max_position_embeddings=64,
            pad_token_id=0,
            bos_token_id=2,
            eos_token_id=3,
        )
        model = tf.SiglipModel(tf.SiglipConfig(vision_config=vision, text_config=text))
    else:  # vlm / smolvlm
        text = dict(
            model_type="llama",
            vocab_size=len(_WORDS),
            hidden_size=48,
            intermediate_size=96,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            max_position_embeddings=256,
            pad_token_id=0,
            bos_token_id=2,
            eos_token_id=3,
        )
        # Saved as the *ForConditionalGeneration class, like a real SmolVLM checkpoint (AutoModel drops
        # lm_head).
        config_cls, model_cls = {
            "vlm": (tf.Idefics3Config, tf.Idefics3ForConditionalGeneration),
            "smolvlm": (tf.SmolVLMConfig, tf.SmolVLMForConditionalGeneration),
        }[kind]
        config = config_cls(
            vision_config=vision,
            text_config=text,
            image_token_id=_WORDS.index("<image>"),
            scale_factor=2,
            pad_token_id=0,
        )
        model = model_cls(config)
    model.save_pretrained(path)
    tf.SiglipImageProcessor(
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        size={"height": image_size, "width": image_size},
    ).save_pretrained(path)
    if kind != "vision":
        _tokenizer().save_pretrained(path)
    return path


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(
        description="Write a random tiny transformers model dir (e.g. to time a backbone)."
    )
    parser.add_argument("kind", choices=TINY_KINDS)
    parser.add_argument("out", help="directory to write (config, weights, image processor, tokenizer)")
    args = parser.parse_args()
    print(save_tiny_model(args.out, args.kind))
