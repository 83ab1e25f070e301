"""tomgs_recon: the algorithms of tomgs (functional cores) and the thin stage runners.

Sub-packages: ``enhance`` (16->8 bit), ``depth`` (monocular priors), ``geometry`` (camera, Lie
groups, alignment), ``tracking`` (TIO odometry), ``mapping`` (proxy depth + Gaussian splatting),
``evaluation`` (ATE, image metrics), ``mesh`` (TSDF / Poisson), ``simulate`` (synthetic thermal
sequences) and ``stages`` (one runner per CLI stage). Conventions: see
:mod:`tomgs_recon.geometry.camera`.
"""
import os as _os

# torch's OpenMP workers spin after every op and starve numba's rasterizer threads on small
# machines (5-10x slowdown measured on 2 cores); must be set before torch is first imported.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
