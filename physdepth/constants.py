"""Numbers and names the whole library shares, each defined once."""
from __future__ import annotations

VERSION = "0.1.0"

CONFIG_KEY = "physdepth_config"   # where a weights file, a checkpoint or an ONNX file keeps its config
SELECTION_KEY = "physdepth_selection"  # a checkpoint's record for train.select (the best weights so far)
STRIDE = 32                       # the network's bottleneck stride: inputs are padded to a multiple of it
MAX_DEPTH = 80.0                  # metres: the default depth ceiling (KITTI's Eigen protocol)
RCA_G = 1.3938                    # the SG constant g of I0 = exp(g·λ − 1)
# Devices where torch.optim.Adam has a fused kernel (one pass over each parameter group).
FUSED_ADAM_DEVICES = ("cpu", "cuda")
