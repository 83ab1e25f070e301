"""tomgs_recon.enhance: 14/16-bit thermal -> 8-bit conversion (Fieldscale, Shin's method, AGC
baselines), flat-field (NUC) frozen-frame detection and quality figures. Pure array code."""
from tomgs_recon.enhance.frozen import FrozenConfig, detect_frozen
from tomgs_recon.enhance.pipeline import METHODS, EnhanceOptions, enhance_sequence, iter_enhance

__all__ = ["METHODS", "EnhanceOptions", "FrozenConfig", "detect_frozen", "enhance_sequence", "iter_enhance"]
