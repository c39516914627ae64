"""Tiny random-weight Grounding DINO, SAM and Depth Anything checkpoints, saved the way real ones are.

They load through the same ``from_pretrained`` calls as real checkpoints, in well under a second each, so the model
backends can be tested without weights from a hub. Their outputs are arbitrary: assert contracts, not detections.
"""

from __future__ import annotations

import os

import huggingface_hub.constants
import pytest
import torch
from transformers import (
    BertConfig,
    BertTokenizer,
    DepthAnythingConfig,
    DepthAnythingForDepthEstimation,
    Dinov2Config,
    DPTImageProcessorPil,
    GroundingDinoConfig,
    GroundingDinoForObjectDetection,
    GroundingDinoImageProcessorPil,
    GroundingDinoProcessor,
    ResNetConfig,
    SamConfig,
    SamImageProcessorPil,
    SamMaskDecoderConfig,
    SamModel,
    SamProcessor,
    SamPromptEncoderConfig,
    SamVisionConfig,
)

LABEL_WORDS = ("pothole", "puddle", "gravel", "traffic", "cone", "water")
"""The words the tiny Grounding DINO's tokenizer knows; any other word is [UNK]."""

# Grounding DINO splits its prompt at BERT's ids for [CLS], [SEP], "." and "?" (hard-coded in the model), so the tiny
# vocabulary keeps them, padded with unused tokens up to there.
_BERT_IDS = {"[PAD]": 0, "[UNK]": 100, "[CLS]": 101, "[SEP]": 102, "[MASK]": 103, ".": 1012, "?": 1029}
_SEED = 0


def go_offline(monkeypatch: pytest.MonkeyPatch) -> None:
    """HF_HUB_OFFLINE=1 for the code under test. huggingface_hub reads the variable once, when it is imported
    (already done by transformers), so its constant is set as well."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)


def _vocab() -> dict[str, int]:
    words = {word: max(_BERT_IDS.values()) + 1 + index for index, word in enumerate(LABEL_WORDS)}
    ids = {**_BERT_IDS, **words}
    by_id = {index: token for token, index in ids.items()}
    return {by_id.get(index, f"[unused{index}]"): index for index in range(max(ids.values()) + 1)}


def save_tiny_grounding_dino(path: str | os.PathLike[str]) -> str:
    """A Grounding DINO (ResNet backbone, 1-layer BERT) and its processor saved in ``path``; returns ``path``."""
    vocab = _vocab()
    config = GroundingDinoConfig(
        backbone_config=ResNetConfig(
            embedding_size=8, hidden_sizes=[8, 8, 16, 16], depths=[1, 1, 1, 1], layer_type="basic", out_indices=[3, 4]
        ),
        text_config=BertConfig(
            vocab_size=len(vocab),
            hidden_size=16,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=32,
            max_position_embeddings=64,
        ),
        d_model=32,  # the smallest the projections' GroupNorm(32, d_model) allows
        encoder_layers=1,
        decoder_layers=2,  # the box heads of decoder layers 1.. are tied to layer 0's: at least two
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_queries=6,
        num_feature_levels=2,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=32,
    )
    image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 32, "longest_edge": 64})
    processor = GroundingDinoProcessor(image_processor, BertTokenizer(vocab=vocab))
    with torch.random.fork_rng():
        torch.manual_seed(_SEED)
        GroundingDinoForObjectDetection(config).save_pretrained(path)
    processor.save_pretrained(path)
    return str(path)


def save_tiny_sam(path: str | os.PathLike[str]) -> str:
    """A SAM on 64×64 inputs (4×4 image embeddings) and its processor saved in ``path``; returns ``path``."""
    hidden, image_size, patch = 16, 64, 16
    config = SamConfig(
        vision_config=SamVisionConfig(
            hidden_size=hidden,
            output_channels=hidden,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=image_size,
            patch_size=patch,
            window_size=2,
            global_attn_indexes=[1],
            mlp_dim=32,
            num_pos_feats=hidden // 2,  # sine and cosine of these make the decoder's hidden size
        ),
        prompt_encoder_config=SamPromptEncoderConfig(
            hidden_size=hidden, image_size=image_size, patch_size=patch, mask_input_channels=4
        ),
        mask_decoder_config=SamMaskDecoderConfig(
            hidden_size=hidden, mlp_dim=32, num_hidden_layers=1, num_attention_heads=2, iou_head_hidden_dim=16
        ),
    )
    image_processor = SamImageProcessorPil(
        size={"longest_edge": image_size}, pad_size={"height": image_size, "width": image_size}
    )
    with torch.random.fork_rng():
        torch.manual_seed(_SEED)
        SamModel(config).save_pretrained(path)
    SamProcessor(image_processor).save_pretrained(path)
    return str(path)


def save_tiny_depth_anything(path: str | os.PathLike[str], metric: bool) -> str:
    """A Depth Anything (2-layer DINOv2 backbone) and its image processor saved in ``path``; returns ``path``.

    ``metric``: a metric head (sigmoid × max_depth, outdoor's 80 m) rather than a relative one.
    """
    config = DepthAnythingConfig(
        backbone_config=Dinov2Config(
            hidden_size=16,
            num_hidden_layers=2,
            num_attention_heads=2,
            intermediate_size=32,
            image_size=28,
            patch_size=14,
            out_indices=[1, 2],
            reshape_hidden_states=False,
        ),
        patch_size=14,
        reassemble_hidden_size=16,
        reassemble_factors=[2, 1],  # one per backbone output, as neck_hidden_sizes
        neck_hidden_sizes=[8, 16],
        fusion_hidden_size=8,
        head_hidden_size=4,
        depth_estimation_type="metric" if metric else "relative",
        max_depth=80 if metric else 1,
    )
    image_processor = DPTImageProcessorPil(
        size={"height": 28, "width": 28}, keep_aspect_ratio=True, ensure_multiple_of=14
    )
    with torch.random.fork_rng():
        torch.manual_seed(_SEED)
        DepthAnythingForDepthEstimation(config).save_pretrained(path)
    image_processor.save_pretrained(path)
    return str(path)
