"""tomgs_recon.depth: monocular depth-prior backends (Depth Anything V2, ZoeDepth, Metric3D, imported).

The contract: ``DepthBackend.predict(batch_u8 [B, H, W]) -> [B, H, W] float32``; see
:mod:`tomgs_recon.depth.base`. Heavy backends (transformers, torch.hub) load lazily.
"""
from tomgs_recon.depth.base import (BackendInfo, DepthBackend, build_backend, model_choices,  # noqa: F401
                                    resize_map, to_depth, to_disparity)
