"""The PhysDepth losses: photometric, RCA, velocity, smoothness and their weighted sum."""
from physdepth.losses.objective import compute_losses, photometric_term, smoothness_term
from physdepth.losses.photometric import (PhotometricResult, photometric_loss, reprojection_error,
                                          select_channels, ssim)
from physdepth.losses.rca import rca_loss
from physdepth.losses.smoothness import smoothness_loss
from physdepth.losses.velocity import velocity_loss

__all__ = [
    "PhotometricResult", "compute_losses", "photometric_loss",
    "photometric_term", "rca_loss", "reprojection_error", "select_channels",
    "smoothness_loss", "smoothness_term", "ssim", "velocity_loss",
]
