"""The composed PhysDepth network (paper Fig. "network"): base MDE model + PPM + pose net."""
from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from physdepth.config import DEFAULT_PRESET, Config, ModelConfig, apply_preset
from physdepth.constants import RCA_G, STRIDE
from physdepth.errors import UserError
from physdepth.models.decoder import AttentionBlock, DepthDecoder, init_depth_head
from physdepth.models.encoders import UniDepthNeck, build_encoder, crop_to, pad_to_multiple
from physdepth.models.output import DepthOutput, attach_physics
from physdepth.models.pose import PoseNet
from physdepth.models.ppm import PhysicalPriorModule, channel_indices
from physdepth.models.weights import load_depth_head_weights
from physdepth.rng import seeded



class PhysDepth(nn.Module):
    """Encoder -> UniDepth neck -> self-attention -> decoder (+ PPM features fused at strides
    8, 16, 32 when ``cfg.use_ppm``), and the pose network.

    ``forward(image)`` runs the depth network only; the pose network (``pose_net``) is used via
    :meth:`pose`. Every parameter of the depth path is used by every ``forward`` and every
    parameter of ``pose_net`` by every ``pose`` call, so DDP needs no ``find_unused_parameters``
    as long as the training step calls both (the trainer does, every step).

    Inputs whose H or W is not a multiple of 32 are padded (replicate, bottom / right) inside
    ``forward`` and all outputs are cropped back to the input size (scale i to ceil(size/2^i)).

    ``rca_form`` and ``rca_g`` (default "exp" and constants.RCA_G) choose how ``d_r`` is
    computed from f(R), mu, lam; :func:`physdepth.models.build.build_model` passes the loss
    config's ``rca_form`` and ``g``. ``rca_outputs=False`` (a run without the RCA term) builds the PPM's features only.

    ``seed`` (training passes ``train.seed``): each submodule (encoder, neck, attention, ppm,
    decoder, pose_net) draws its initial weights from its own stream keyed by (seed, name)
    (:func:`physdepth.rng.seeded`; the decoder's and the PPM's layers from streams of their
    own), so adding or removing the PPM, its RCA heads or any other part changes no other
    part's start: +PPM and the base model at one seed share their base network and pose net
    bit for bit. Weight files (``encoder_weights``, ``ppm_weights``, ``decoder_weights``) still
    replace what was drawn. ``seed=None``: everything is drawn from torch's global RNG in
    construction order, as before.
    """

    def __init__(self, cfg: ModelConfig | None = None, rca_outputs: bool = True,
                 seed: int | None = None, rca_form: str = "exp", rca_g: float = RCA_G) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else ModelConfig()
        self.cfg = cfg
        dec = list(cfg.decoder_channels)
        if len(dec) != 5:
            raise UserError(f"decoder_channels={dec}: need 5 widths (strides 1, 2, 4, 8, 16)")
        with seeded(seed, "encoder"):
            self.encoder = build_encoder(cfg.encoder, cfg.encoder_weights,
                                         skip_channels=(dec[2], dec[3], dec[4]))
        with seeded(seed, "neck"):
            self.neck = UniDepthNeck(self.encoder.channels[-1], cfg.neck_dim)
        with seeded(seed, "attention"):
            self.attention = AttentionBlock(cfg.neck_dim, cfg.attention_heads)
        # The paper's channel-baseline table (RobotCar night) feeds the base model single channels / pairs.
        keep = torch.zeros(1, 3, 1, 1)
        keep[:, channel_indices(cfg.input_channels, "input_channels")] = 1.0
        self.register_buffer("input_mask", keep, persistent=False)
        with seeded(seed, "ppm"):
            self.ppm = PhysicalPriorModule.from_config(cfg, rca_outputs) if cfg.use_ppm else None
        extra = dict(zip(self.ppm.feature_strides, self.ppm.feature_channels)) if self.ppm else {}
        skips = dict(zip(self.encoder.strides[:3], self.encoder.channels[:3]))
        with seeded(seed, "decoder"):
            self.decoder = DepthDecoder(cfg.neck_dim, skips, extra, dec, cfg.num_scales,
                                        cfg.min_depth, cfg.max_depth, cfg.decoder_block)
        for head in self.decoder.heads:
            init_depth_head(head, cfg.init_depth, cfg.min_depth, cfg.max_depth)
        if cfg.decoder_weights:
            load_depth_head_weights(self, cfg.decoder_weights)
        with seeded(seed, "pose_net"):
            self.pose_net = PoseNet(cfg.pose_channels, cfg.pose_variant, cfg.pose_translation_scale,
                                    cfg.pose_init_forward)
        self.rca_form, self.rca_g = rca_form, rca_g

    def forward(self, image: torch.Tensor) -> DepthOutput:
        """image (B,3,H,W) RGB in [0,1], any H, W >= 1 -> DepthOutput (see its docstring)."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise UserError(f"model input: expected RGB images (B,3,H,W), got {tuple(image.shape)}")
        padded, size = pad_to_multiple(image, STRIDE)
        feats = self.encoder(padded if self.cfg.input_channels == "RGB" else padded * self.input_mask)
        bottleneck_size = (padded.shape[-2] // STRIDE, padded.shape[-1] // STRIDE)
        x = self.attention(self.neck(feats[-1], bottleneck_size))
        skips = dict(zip(self.encoder.strides[:3], feats[:3]))
        ppm = self.ppm(padded) if self.ppm is not None else None
        extra = dict(zip(self.ppm.feature_strides, ppm.features)) if ppm is not None else None
        depths, disps = self.decoder(x, skips, extra)
        depths = [crop_to(d, size, 2 ** i) for i, d in enumerate(depths)]
        disps = [crop_to(d, size, 2 ** i) for i, d in enumerate(disps)]
        out = DepthOutput(depth=depths[0], depths=depths, disparities=disps)
        if ppm is not None:
            attach_physics(out, ppm, image, self.ppm.index, self.rca_form, self.rca_g,
                           self.cfg.max_depth)
        return out

    def pose(self, target: torch.Tensor,
             sources: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """target (B,3,H,W), sources (B,S,3,H,W) -> (axisangle (B,S,3), translation (B,S,3)),
        the motion from the target to each source."""
        return self.pose_net(target, sources)


def model_config(preset: str = DEFAULT_PRESET, **overrides: Any) -> ModelConfig:
    """A ModelConfig from a preset name plus field overrides (unknown names -> UserError)."""
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise UserError(f"unknown model option(s) {', '.join(unknown)} "
                        f"(known: {', '.join(sorted(names))})")
    # the preset's fields as a run config gets them (one definition of what a preset sets)
    return dataclasses.replace(apply_preset(Config(), preset).model, **overrides)


def create_model(preset: str = DEFAULT_PRESET, *, seed: int | None = None,
                 **overrides: Any) -> PhysDepth:
    """Build a PhysDepth model from a preset (lite = the default, tiny, vit-tiny, vitb32, vitb16,
    convnext-t, midas) and
    ModelConfig field overrides, e.g. ``create_model("tiny", use_ppm=False)``; no name: the default preset.

    Weights are random unless ``encoder_weights`` / ``ppm_weights`` name LOCAL files or
    ``"timm"`` (timm's pretrained weights from the Hugging Face hub, downloaded once into its
    cache). The ``midas`` preset is the MiDaS-style backbone (ViT-B/16 at 384, the family of
    MiDaS' DPT-hybrid/large encoders); its MiDaS weights must come from a local file.

    ``seed``: each submodule's weights from its own stream of that seed (see :class:`PhysDepth`);
    None (the default): from torch's global RNG.
    """
    return PhysDepth(model_config(preset, **overrides), seed=seed)
