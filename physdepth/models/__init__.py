"""PhysDepth networks: base encoders, PPM, decoder, pose net and the composed model."""
from physdepth.models.decoder import AttentionBlock, DepthDecoder, depth_range_constants, logits_to_depth
from physdepth.models.encoders import (HierarchicalEncoder, UniDepthNeck, ViTEncoder, build_encoder,
                                       create_timm)
from physdepth.models.output import DepthOutput
from physdepth.models.physdepth import PhysDepth, create_model, model_config
from physdepth.models.pose import PoseNet
from physdepth.models.ppm import PhysicalPriorModule, PPMOutput

__all__ = [
    "AttentionBlock", "DepthDecoder", "DepthOutput", "HierarchicalEncoder", "PPMOutput", "PhysDepth",
    "PhysicalPriorModule", "PoseNet", "UniDepthNeck", "ViTEncoder", "build_encoder", "create_model",
    "create_timm", "depth_range_constants", "logits_to_depth", "model_config",
]
